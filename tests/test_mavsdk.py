"""MAVSDK (the PyPI ctypes binding, no mavsdk_server) flies the vehicle-mode plant as it would fly PX4.

``ycable plant scenario1 --vehicle-mode`` runs as a real process on free ports. MAVSDK listens on
vehicle 1's API_REMOTE port (``udpin``, like ``udpin://0.0.0.0:14540`` against PX4 SITL), discovers the
autopilot, reads its telemetry, arms it and flies it with offboard attitude setpoints; vehicle 2 is armed
with a raw COMMAND_LONG so the physics leaves the stand. Then the setpoint stream stops and PX4's
offboard-loss failsafe (COM_OF_LOSS_T) must put the vehicle into Hold; last, Offboard.stop() must too.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.offboard import Attitude, Offboard, OffboardError, OffboardResult
from mavsdk.plugins.telemetry import FlightMode, Telemetry
from processes import VehicleProcess, vehicle_mode_plant
from pymavlink.dialects.v20 import common as mavlink

from ground.config import load_vehicle
from ground.scenario import load_scenario

pytestmark = pytest.mark.processes  # the plant as a real process, MAVSDK on UDP

REPO = Path(__file__).resolve().parents[1]
COM_OF_LOSS_T_S = 1.0
HEARTBEAT_PERIOD_S = 1.0  # PX4 streams HEARTBEAT (the flight mode MAVSDK shows) at 1 Hz
API_REMOTE0, API_REMOTE1, API_LOCAL0, API_LOCAL1 = 5, 6, 7, 8  # indices in SitlConfig.all_ports() order


@pytest.fixture
def vehicle_process(tmp_path: Path) -> Iterator[VehicleProcess]:
    """The vehicle-mode plant process on free ports; SIGINT (then kill) by its own pid, whatever happens."""
    with vehicle_mode_plant(tmp_path, COM_OF_LOSS_T_S) as vp:
        yield vp


@pytest.fixture
def mavsdk_instance() -> Iterator[Mavsdk]:
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        yield m
    finally:
        m.destroy()


def wait_for(cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.01) -> float | None:
    """Seconds until ``cond()`` held (polled), or None after ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if cond():
            return time.monotonic() - t0
        time.sleep(poll_s)
    return None


def arm_raw(ports: list[int], index: int, timeout_s: float = 5.0) -> None:
    """Arm vehicle ``index`` with a raw COMMAND_LONG from its API_REMOTE port (retried until ACCEPTED)."""
    mav = mavlink.MAVLink(None, srcSystem=246, srcComponent=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", ports[API_REMOTE0 + index]))
        s.settimeout(0.1)
        cmd = mavlink.MAVLink_command_long_message(index + 1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0,
                                                   0, 0, 0, 0, 0, 0)  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s.sendto(cmd.pack(mav), ("127.0.0.1", ports[API_LOCAL0 + index]))
            t_send = time.monotonic()
            while time.monotonic() - t_send < 0.5:
                try:
                    data = s.recv(65535)
                except TimeoutError:
                    continue
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                        assert m.result == mavlink.MAV_RESULT_ACCEPTED, m
                        return
    raise AssertionError(f"vehicle {index + 1}: no ACK to the arm command")


def trim_roll_deg() -> float:
    """Vehicle 1's hover roll in scenario1: its upper cable pulls it west, towards the knot between the vehicles.

    Each upper cable carries half the payload weight vertically and, at its angle, a horizontal share; without
    the roll that balances it (what PX4's position controller would find) a "level" vehicle drifts west into
    vehicle 2 in a few seconds of offboard flight.
    """
    params, sc = load_vehicle(), load_scenario("scenario1")
    half_gap = 0.5 * math.dist(sc.pos1_ned_m, sc.pos2_ned_m)
    pull = (
        0.5 * params.payload_mass_kg * params.gravity_m_s2 * half_gap / math.sqrt(params.upper_cable_m**2 - half_gap**2)
    )
    return math.degrees(math.atan2(pull, (params.mass_kg + 0.5 * params.payload_mass_kg) * params.gravity_m_s2))


class TelemetryLog:
    """Callbacks (on MAVSDK's thread): the last attitude time stamp (vehicle time) and status texts."""

    def __init__(self, tel: Telemetry) -> None:
        self.lock = threading.Lock()
        self.att_ts_us = 0
        self.texts: list[tuple[float, str]] = []  # (vehicle time of the last attitude before it, text)
        tel.subscribe_attitude_euler(self._on_attitude)
        tel.subscribe_status_text(self._on_text)

    def _on_attitude(self, e: object, _ud: object) -> None:
        with self.lock:
            self.att_ts_us = int(e.timestamp_us)  # type: ignore[attr-defined]

    def _on_text(self, st: object, _ud: object) -> None:
        with self.lock:
            self.texts.append((self.att_ts_us * 1e-6, str(st.text)))  # type: ignore[attr-defined]

    def vehicle_time_s(self) -> float:
        with self.lock:
            return self.att_ts_us * 1e-6

    def text_time_s(self, prefix: str) -> float | None:
        with self.lock:
            return next((t for t, text in self.texts if text.startswith(prefix)), None)


def test_mavsdk_telemetry_arm_offboard_attitude_and_hold(
    vehicle_process: VehicleProcess, mavsdk_instance: Mavsdk
) -> None:
    vp, m = vehicle_process, mavsdk_instance
    t_test = time.monotonic()
    params = load_vehicle()
    hover = (params.mass_kg + 0.5 * params.payload_mass_kg) * params.gravity_m_s2 / params.max_thrust_n
    trim = trim_roll_deg()

    # --- discovery and telemetry (the vehicle is on the stand: hover state, disarmed, POSCTL) ---
    assert m.add_any_connection(f"udpin://127.0.0.1:{vp.ports[API_REMOTE0]}") == ConnectionResult.SUCCESS
    system = m.first_autopilot(10.0)
    assert system is not None, vp.log()
    assert system.has_autopilot()
    tel, action = Telemetry(system), Action(system)
    log = TelemetryLog(tel)

    def diag() -> str:
        return f"status texts {log.texts}; flight mode {FlightMode(tel.flight_mode()).name}; plant log:\n{vp.log()}"

    def health_ok() -> bool:
        h = tel.health()
        return bool(h.is_local_position_ok and h.is_armable and h.is_gyrometer_calibration_ok)

    assert wait_for(health_ok, 4.0) is not None, f"{tel.health()} {diag()}"  # SYS_STATUS at 1 Hz
    assert wait_for(lambda: log.vehicle_time_s() > 0.0, 2.0) is not None
    pv = tel.position_velocity_ned()
    assert pv.position.north_m == pytest.approx(0.0, abs=1e-3)  # scenario1: vehicle 1 at (0, 0, -1)
    assert pv.position.east_m == pytest.approx(0.0, abs=1e-3)
    assert pv.position.down_m == pytest.approx(-1.0, abs=1e-3)
    assert abs(pv.velocity.north_m_s) + abs(pv.velocity.east_m_s) + abs(pv.velocity.down_m_s) < 1e-3
    e = tel.attitude_euler()
    assert abs(e.roll_deg) < 0.1 and abs(e.pitch_deg) < 0.1 and abs(e.yaw_deg) < 0.1
    q = tel.attitude_quaternion()
    assert math.hypot(q.w, q.x, q.y, q.z) == pytest.approx(1.0, abs=1e-5)
    assert FlightMode(tel.flight_mode()) == FlightMode.POSCTL
    assert not tel.armed()

    # --- arm both (physics starts when both are) ---
    action.arm()
    arm_raw(vp.ports, 1)
    assert wait_for(tel.armed, HEARTBEAT_PERIOD_S + 1.0) is not None, diag()

    # --- offboard attitude: PX4 wants > 1 s of > 2 Hz setpoints first; MAVSDK streams at 20 Hz ---
    offboard = Offboard(system)
    offboard.set_attitude(Attitude(trim, 0.0, 0.0, hover))
    with pytest.raises(OffboardError) as denied:
        offboard.start()  # at once: no proof of life yet
    assert denied.value.result == OffboardResult.COMMAND_DENIED
    assert wait_for(lambda: log.text_time_s("Switching to Offboard is currently not available") is not None, 1.0)
    time.sleep(1.3)
    assert offboard.start() == OffboardResult.SUCCESS
    assert offboard.is_active()
    assert (
        wait_for(lambda: FlightMode(tel.flight_mode()) == FlightMode.OFFBOARD, HEARTBEAT_PERIOD_S + 1.0) is not None
    ), diag()

    def fly(roll_deg: float, thrust: float, seconds: float) -> None:
        offboard.set_attitude(Attitude(trim + roll_deg, 0.0, 0.0, thrust))
        time.sleep(seconds)

    # thrust above hover: it climbs (NED: down velocity < 0); below hover: the climb brakes
    pv = tel.position_velocity_ned()
    down0 = pv.position.down_m
    fly(0.0, hover + 0.05, 0.6)
    e, pv = tel.attitude_euler(), tel.position_velocity_ned()
    assert e.roll_deg == pytest.approx(trim, abs=1.0) and abs(e.pitch_deg) < 1.0 and abs(e.yaw_deg) < 1.0
    assert pv.velocity.down_m_s < -0.3
    assert pv.position.down_m < down0 - 0.1
    vd_climb = pv.velocity.down_m_s
    fly(0.0, hover - 0.05, 0.45)
    pv = tel.position_velocity_ned()
    assert pv.velocity.down_m_s > vd_climb + 0.3
    # roll 4 deg west of the trim (towards vehicle 2: the cable slackens), then 4 deg east of it
    east0, ve0 = pv.position.east_m, pv.velocity.east_m_s
    fly(-4.0, hover, 0.6)
    e, pv = tel.attitude_euler(), tel.position_velocity_ned()
    assert e.roll_deg == pytest.approx(trim - 4.0, abs=1.0) and abs(e.pitch_deg) < 1.0 and abs(e.yaw_deg) < 1.0
    assert pv.velocity.east_m_s < ve0 - 0.15
    assert pv.position.east_m < east0 - 0.03
    ve_west = pv.velocity.east_m_s
    fly(4.0, hover, 0.6)
    e, pv = tel.attitude_euler(), tel.position_velocity_ned()
    assert e.roll_deg == pytest.approx(trim + 4.0, abs=1.0)
    assert pv.velocity.east_m_s > ve_west + 0.15
    assert FlightMode(tel.flight_mode()) == FlightMode.OFFBOARD
    fly(0.0, hover, 0.2)

    # --- the stream stops (the plugin goes, its 20 Hz sender with it): COM_OF_LOSS_T failsafe -> Hold ---
    t_stop_v = log.vehicle_time_s()
    t_stop = time.monotonic()
    offboard.destroy()
    hold_s = wait_for(
        lambda: FlightMode(tel.flight_mode()) == FlightMode.HOLD, COM_OF_LOSS_T_S + HEARTBEAT_PERIOD_S + 1
    )
    assert hold_s is not None, diag()
    assert hold_s <= COM_OF_LOSS_T_S + HEARTBEAT_PERIOD_S + 0.3
    t_lost_v = log.text_time_s("offboard lost")
    assert t_lost_v is not None
    # vehicle time from the stop to the failsafe: COM_OF_LOSS_T after the last setpoint (<= 50 ms before the stop)
    assert COM_OF_LOSS_T_S - 0.1 <= t_lost_v - t_stop_v <= COM_OF_LOSS_T_S + 0.1
    assert tel.armed()

    # --- Offboard.stop(): MAVSDK switches to Hold itself ---
    offboard = Offboard(system)
    offboard.set_attitude(Attitude(trim, 0.0, 0.0, hover))
    time.sleep(1.2)
    assert offboard.start() == OffboardResult.SUCCESS
    assert (
        wait_for(lambda: FlightMode(tel.flight_mode()) == FlightMode.OFFBOARD, HEARTBEAT_PERIOD_S + 1.0) is not None
    ), diag()
    assert offboard.stop() == OffboardResult.SUCCESS
    assert not offboard.is_active()
    assert wait_for(lambda: FlightMode(tel.flight_mode()) == FlightMode.HOLD, HEARTBEAT_PERIOD_S + 1.0) is not None, (
        diag()
    )
    pv = tel.position_velocity_ned()
    assert all(math.isfinite(v) for v in (pv.position.north_m, pv.position.east_m, pv.position.down_m))
    print(
        f"\nMAVSDK: offboard loss -> Hold: vehicle time {t_lost_v - t_stop_v:.3f} s after the stream stopped "
        f"(COM_OF_LOSS_T {COM_OF_LOSS_T_S} s), HOLD in MAVSDK's flight mode {hold_s:.3f} s wall after the stop "
        f"(stopped at {t_stop - t_test:.1f} s); test wall time {time.monotonic() - t_test:.1f} s"
    )
    assert vp.proc.poll() is None, diag()
