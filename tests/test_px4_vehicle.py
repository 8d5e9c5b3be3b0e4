"""Vehicle mode: each quadrotor of the real plant behind a ``Px4Vehicle`` on a real UDP socket.

A ``Rig`` steps the plant at the attitude rate with both vehicles (the Y cable couples them), each
with its own ``Px4Vehicle`` and its own pymavlink client socket (the offboard API side, on an
ephemeral port so parallel runs never collide). Per tick: the clients send, each vehicle services
its socket and computes its motors, the plant sub-steps. Time is simulated throughout.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import VehicleProcess, vehicle_mode_plant
from pymavlink.dialects.v20 import common as mavlink

from ground.config import load_gains, load_vehicle
from ground.kinematics import quat_from_euler
from ground.scenario import load_scenario
from mavlink_bridge.autopilot import decode_param_value
from mavlink_bridge.server.component import MS_PER_S
from sim_plant.plant import Plant
from sim_plant.px4_vehicle import (
    CAPABILITIES,
    CUSTOM_MODE_HOLD,
    CUSTOM_MODE_OFFBOARD,
    CUSTOM_MODE_POSCTL,
    DISARM_FORCE_MAGIC,
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
    Px4Vehicle,
)

pytestmark = pytest.mark.network  # simulated vehicles on real UDP sockets

CLIENT_SYSID, CLIENT_COMPID = 245, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # MAVSDK-like
POS1, POS2 = (0.0, 0.0, -1.0), (0.0, -1.0, -1.0)
PLANT_HZ = 1000.0
STREAM_HZ = 20.0
COM_OF_LOSS_T_S = 1.0
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


class Client:
    """The offboard side of one vehicle: a raw UDP socket with a pymavlink packer and parser."""

    def __init__(self, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind(("127.0.0.1", port))
        self.mav = mavlink.MAVLink(None, srcSystem=CLIENT_SYSID, srcComponent=CLIENT_COMPID)
        self.mav.robust_parsing = True
        self.received: list[mavlink.MAVLink_message] = []
        self.target: tuple[str, int] | None = None
        self.sysid = 0

    @property
    def address(self) -> tuple[str, int]:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.target is not None
        self.sock.sendto(msg.pack(self.mav), self.target)

    def send_raw(self, data: bytes) -> None:
        assert self.target is not None
        self.sock.sendto(data, self.target)

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, command, 0, *p))

    def setpoint(self, q: tuple[float, float, float, float], thrust: float, type_mask: int = 7) -> None:
        self.send(mavlink.MAVLink_set_attitude_target_message(0, self.sysid, 1, type_mask, q, 0.0, 0.0, 0.0, thrust))

    def drain(self) -> list[mavlink.MAVLink_message]:
        new: list[mavlink.MAVLink_message] = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                break
            new += [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
        self.received += new
        return new

    def of_type(self, kind: str) -> list[mavlink.MAVLink_message]:
        self.drain()
        return [m for m in self.received if m.get_type() == kind]

    def acks(self, command: int) -> list[int]:
        return [m.result for m in self.of_type("COMMAND_ACK") if m.command == command]


class Rig:
    """The real plant with both vehicles as PX4 vehicles, stepped by hand at the attitude rate."""

    def __init__(self, make: Callable[..., Px4Vehicle] | None = None, **kwargs: object) -> None:
        vp, gains = load_vehicle(), load_gains()
        self.plant = Plant(vp, POS1, POS2, PLANT_HZ)
        self.dt_s = 1.0 / gains.attitude_hz
        self.substeps = int(round(PLANT_HZ / gains.attitude_hz))
        self.hover_thrust = (vp.mass_kg + 0.5 * vp.payload_mass_kg) * vp.gravity_m_s2 / vp.max_thrust_n
        self.clients = [Client(), Client()]
        if make is None:
            make, kwargs = Px4Vehicle, {"com_of_loss_t_s": COM_OF_LOSS_T_S, **kwargs}
        self.vehicles = [
            make(self.plant, i, i + 1, vp, gains, remote=self.clients[i].address, **kwargs) for i in range(2)
        ]
        for i, c in enumerate(self.clients):
            c.target, c.sysid = self.vehicles[i].address, i + 1
        self.motors = np.zeros((2, 4))
        self.last_send_s = [math.nan, math.nan]  # simulated time of each stream's last setpoint
        self.on_tick: list[Callable[[float], None]] = []

    @property
    def t_s(self) -> float:
        return self.plant.t_s

    def tick(self) -> None:
        t = self.plant.t_s
        for hook in list(self.on_tick):
            hook(t)
        for i, v in enumerate(self.vehicles):
            v.service(t)
            self.motors[i] = v.control(t)
            assert np.all(np.isfinite(self.motors[i]))
            self.plant.set_motor_commands(i, self.motors[i])
        self.plant.step(self.substeps)

    def run(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        for _ in range(int(round(seconds / self.dt_s))):
            self.tick()
            if until is not None and until():
                return True
        return False

    def service_only(self) -> None:
        """Answer what arrived without advancing time (commands at t = const)."""
        for v in self.vehicles:
            v.service(self.plant.t_s)

    def arm_all(self) -> None:
        for c in self.clients:
            c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        self.service_only()
        for c in self.clients:
            assert c.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == [mavlink.MAV_RESULT_ACCEPTED]

    def stream(self, i: int, q: tuple[float, float, float, float], thrust: float) -> Callable[[float], None]:
        """Start a SET_ATTITUDE_TARGET stream at STREAM_HZ of simulated time; returns its hook."""
        nxt = [self.t_s]

        def hook(t: float) -> None:
            if t + 1e-9 >= nxt[0]:
                self.clients[i].setpoint(q, thrust)
                self.last_send_s[i] = t
                nxt[0] += 1.0 / STREAM_HZ

        self.on_tick.append(hook)
        return hook

    def set_mode(self, i: int, main: int, sub: int = 0) -> int:
        c = self.clients[i]
        before = len(c.acks(mavlink.MAV_CMD_DO_SET_MODE))
        c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        self.service_only()
        acks = c.acks(mavlink.MAV_CMD_DO_SET_MODE)
        assert len(acks) == before + 1
        return acks[-1]

    def close(self) -> None:
        for v in self.vehicles:
            v.close()
        for c in self.clients:
            c.sock.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def _offboard(rig: Rig, i: int = 0) -> Callable[[float], None]:
    """Arm both (hold), stream level hover setpoints to vehicle i for 1.2 s and switch it to OFFBOARD."""
    rig.arm_all()
    hook = rig.stream(i, LEVEL_Q, rig.hover_thrust)
    rig.run(1.2)
    assert rig.set_mode(i, PX4_MAIN_MODE_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    return hook


def test_heartbeat_is_px4_with_custom_mode(rig: Rig) -> None:
    rig.service_only()
    for i, c in enumerate(rig.clients):
        hb = c.of_type("HEARTBEAT")
        assert len(hb) == 1
        m = hb[0]
        assert m.get_srcSystem() == i + 1 and m.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
        assert m.type == mavlink.MAV_TYPE_QUADROTOR and m.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert m.custom_mode == CUSTOM_MODE_POSCTL == PX4_MAIN_MODE_POSCTL << 16
    rig.arm_all()
    rig.run(2.0)  # 1 Hz by simulated time: t = 0, 1, 2 s (the last one on the tick at 2.0 s is not run)
    hb = rig.clients[0].of_type("HEARTBEAT")
    assert len(hb) == 2
    assert hb[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb[-1].system_status == mavlink.MAV_STATE_ACTIVE


def test_telemetry_rates_interval_and_autopilot_version(rig: Rig) -> None:
    c = rig.clients[0]
    rig.arm_all()
    rig.run(1.0)
    for kind in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE"):
        assert len(c.of_type(kind)) == 50, kind
    assert len(c.of_type("SYS_STATUS")) == 1
    lp = c.of_type("LOCAL_POSITION_NED")[-1]
    assert lp.z == pytest.approx(POS1[2], abs=0.05)
    aq = c.of_type("ATTITUDE_QUATERNION")[-1]
    assert math.hypot(aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx(1.0, abs=1e-5)

    n_lp, n_att = len(c.of_type("LOCAL_POSITION_NED")), len(c.of_type("ATTITUDE"))
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000)
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, math.nan)
    c.command(mavlink.MAV_CMD_DO_SET_ROI_LOCATION)
    rig.service_only()
    assert c.acks(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == [mavlink.MAV_RESULT_ACCEPTED] * 2
    assert c.acks(mavlink.MAV_CMD_REQUEST_MESSAGE) == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED]
    assert c.acks(mavlink.MAV_CMD_DO_SET_ROI_LOCATION) == [mavlink.MAV_RESULT_UNSUPPORTED]
    av = c.of_type("AUTOPILOT_VERSION")
    assert len(av) == 1
    for bit in (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2, mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET):
        assert av[0].capabilities & bit
    assert av[0].capabilities == CAPABILITIES
    rig.run(1.0)  # 10 Hz from the change on: t = 1.0 (at once), 1.1, ..., 1.9 s
    assert len(c.of_type("LOCAL_POSITION_NED")) - n_lp == 10
    assert len(c.of_type("ATTITUDE")) == n_att


def test_arm_disarm_ack_and_motors(rig: Rig) -> None:
    rig.tick()
    assert np.all(rig.motors == 0.0)  # disarmed: motors off
    rig.arm_all()
    rig.tick()
    assert np.all(rig.motors > 0.3)
    c = rig.clients[0]
    c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)  # in air: refused unless forced (PX4)
    rig.service_only()
    assert c.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == mavlink.MAV_RESULT_DENIED
    assert rig.vehicles[0].armed
    c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, DISARM_FORCE_MAGIC)
    rig.service_only()
    assert c.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == mavlink.MAV_RESULT_ACCEPTED
    rig.tick()
    assert np.all(rig.motors[0] == 0.0) and np.all(rig.motors[1] > 0.3)


def test_command_int_is_answered_like_command_long(rig: Rig) -> None:
    """PX4 takes both command encodings: COMMAND_INT carries params 5-7 as x, y, z."""
    c = rig.clients[0]
    rig.service_only()
    arm = mavlink.MAVLink_command_int_message(c.sysid, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0,
                                              1.0, 0.0, 0.0, 0.0, 0, 0, 0.0)  # fmt: skip
    c.send(arm)
    rig.service_only()
    assert c.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == [mavlink.MAV_RESULT_ACCEPTED]
    assert rig.vehicles[0].armed and not rig.vehicles[1].armed
    # z is param7: NAV_TAKEOFF's altitude (AMSL; the mocap home is at altitude 0): -5 m is refused, 2 m taken
    for z, result in ((-5.0, mavlink.MAV_RESULT_DENIED), (2.0, mavlink.MAV_RESULT_ACCEPTED)):
        takeoff = mavlink.MAVLink_command_int_message(c.sysid, 1, 0, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0,
                                                      0.0, 0.0, 0.0, math.nan, 0, 0, z)  # fmt: skip
        c.send(takeoff)
        rig.service_only()
        assert c.acks(mavlink.MAV_CMD_NAV_TAKEOFF)[-1] == result


def test_takeoff_climbs_both_vehicles_to_the_altitude_and_holds(rig: Rig) -> None:
    """NAV_TAKEOFF as PX4 takes it (param7: altitude AMSL): refused disarmed or with a NaN altitude; armed,
    both vehicles climb from their 1 m to 2.5 m above home with the payload and hold there in AUTO.LOITER."""
    home_alt_m = 0.0  # the mocap estimate's HOME_POSITION altitude, as PX4 without GPS reports it
    c0 = rig.clients[0]
    c0.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_alt_m + 2.5)
    rig.service_only()
    assert c0.acks(mavlink.MAV_CMD_NAV_TAKEOFF) == [mavlink.MAV_RESULT_DENIED]  # disarmed
    rig.arm_all()
    c0.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    rig.service_only()
    assert c0.acks(mavlink.MAV_CMD_NAV_TAKEOFF)[-1] == mavlink.MAV_RESULT_DENIED  # no altitude
    start = [rig.plant.pos_ned(i).copy() for i in range(2)]
    for c in rig.clients:
        c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_alt_m + 2.5)
    rig.service_only()
    assert [c.acks(mavlink.MAV_CMD_NAV_TAKEOFF)[-1] for c in rig.clients] == [mavlink.MAV_RESULT_ACCEPTED] * 2
    rig.run(10.0)
    for i in range(2):
        p = rig.plant.pos_ned(i)
        assert p[2] == pytest.approx(-2.5, abs=0.1)  # home is the ground (z = 0) below the start
        assert np.hypot(*(p[:2] - start[i][:2])) < 0.2  # straight up
        assert rig.vehicles[i].custom_mode == CUSTOM_MODE_HOLD


def test_hold_baseline_both_vehicles(rig: Rig) -> None:
    rig.arm_all()
    assert rig.set_mode(0, PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_MODE_LOITER) == mavlink.MAV_RESULT_ACCEPTED
    start = [rig.plant.pos_ned(i).copy() for i in range(2)]
    rig.run(1.01)  # the next 1 Hz heartbeat, at t = 1 s
    hb = rig.clients[0].of_type("HEARTBEAT")[-1]
    assert hb.custom_mode == CUSTOM_MODE_HOLD == (PX4_MAIN_MODE_AUTO << 16 | PX4_AUTO_SUB_MODE_LOITER << 24)
    rig.run(3.0)
    for i in range(2):
        assert np.linalg.norm(rig.plant.pos_ned(i) - start[i]) < 0.1


def test_offboard_needs_proof_of_life(rig: Rig) -> None:
    rig.arm_all()
    assert rig.set_mode(0, PX4_MAIN_MODE_OFFBOARD) == mavlink.MAV_RESULT_DENIED  # nothing streamed
    # a stream without thrust (type_mask bit 64) is no proof of life
    c = rig.clients[0]
    rig.on_tick.append(lambda t: c.setpoint(LEVEL_Q, 0.0, type_mask=7 | 64) if round(t / rig.dt_s) % 12 == 0 else None)
    rig.run(1.5)
    assert rig.set_mode(0, PX4_MAIN_MODE_OFFBOARD) == mavlink.MAV_RESULT_DENIED
    rig.on_tick.clear()
    rig.stream(0, LEVEL_Q, rig.hover_thrust)
    rig.run(0.6)  # valid, but not yet for more than 1 s
    assert rig.set_mode(0, PX4_MAIN_MODE_OFFBOARD) == mavlink.MAV_RESULT_DENIED
    rig.run(0.6)
    assert rig.set_mode(0, PX4_MAIN_MODE_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED
    assert rig.vehicles[0].custom_mode == CUSTOM_MODE_OFFBOARD
    rig.run(1.0)
    hb = rig.clients[0].of_type("HEARTBEAT")[-1]
    assert hb.custom_mode == CUSTOM_MODE_OFFBOARD == PX4_MAIN_MODE_OFFBOARD << 16
    assert rig.vehicles[1].custom_mode == CUSTOM_MODE_POSCTL  # the other vehicle is untouched


def test_offboard_roll_follows_setpoint(rig: Rig) -> None:
    hook = _offboard(rig)
    rig.on_tick.remove(hook)
    roll_d = math.radians(-4.0)  # towards vehicle 2: the cable slackens rather than hits its limit
    rig.stream(0, quat_from_euler(roll_d, 0.0, 0.0), rig.hover_thrust)
    rig.run(1.0)
    phi, theta, psi = rig.plant.euler(0)
    assert abs(phi - roll_d) < math.radians(1.0)
    assert abs(theta) < math.radians(1.0) and abs(psi) < math.radians(1.0)
    assert rig.plant.vel_ned(0, np.zeros(3))[1] < -0.1  # and it accelerates west as a tilted vehicle does


def test_offboard_loss_switches_to_hold_and_holds(rig: Rig) -> None:
    hook = _offboard(rig)
    rig.run(0.5)
    rig.on_tick.remove(hook)
    v = rig.vehicles[0]
    last_sp = rig.last_send_s[0]
    assert rig.run(2.0, until=lambda: v.custom_mode != CUSTOM_MODE_OFFBOARD)
    switched = rig.t_s - rig.dt_s  # the tick that switched ran at this time
    assert v.custom_mode == CUSTOM_MODE_HOLD
    assert COM_OF_LOSS_T_S < switched - last_sp <= COM_OF_LOSS_T_S + rig.dt_s + 1e-9
    texts = [m.text for m in rig.clients[0].of_type("STATUSTEXT")]
    assert any(t.startswith("offboard lost") for t in texts)
    start = rig.plant.pos_ned(0).copy()
    drift = [0.0]

    def track(t: float) -> None:
        drift[0] = max(drift[0], float(np.linalg.norm(rig.plant.pos_ned(0) - start)))

    rig.on_tick.append(track)
    rig.run(3.0)
    assert drift[0] < 0.1  # braking from the entry velocity included (the cable pull is already estimated)
    assert rig.clients[0].of_type("HEARTBEAT")[-1].custom_mode == CUSTOM_MODE_HOLD


def test_gripper_opens_the_hook_on_the_hook_vehicle_only_and_both_keep_holding(rig: Rig) -> None:
    """DO_GRIPPER: the hook vehicle releases (the cables go limp, no pull on either vehicle), grab is
    refused, the other vehicle has no gripper; both hold their place without the payload's weight."""
    rig.vehicles[0].release_hook = rig.plant.release_payload  # the gripper output wired to the hook
    vp = load_vehicle()
    rig.arm_all()
    rig.run(2.0)  # hold, the cable pull estimated
    c0, c1 = rig.clients
    for c in rig.clients:
        c.drain()  # 2 s of telemetry nearly fill a client socket's receive buffer: read it before asking
    grip = mavlink.MAV_CMD_DO_GRIPPER
    c1.command(grip, 1.0, mavlink.GRIPPER_ACTION_RELEASE)
    c0.command(grip, 1.0, mavlink.GRIPPER_ACTION_GRAB)
    rig.service_only()
    assert c1.acks(grip) == [mavlink.MAV_RESULT_UNSUPPORTED] and c0.acks(grip) == [mavlink.MAV_RESULT_DENIED]
    assert not rig.plant.released
    pull = [float(np.linalg.norm(rig.plant.cable_force_ned(i))) for i in (0, 1)]  # m_p g / 2 tilted inwards
    c0.command(grip, 1.0, mavlink.GRIPPER_ACTION_RELEASE)
    rig.service_only()
    assert c0.acks(grip)[-1] == mavlink.MAV_RESULT_ACCEPTED and rig.plant.released
    start = [rig.plant.pos_ned(i).copy() for i in (0, 1)]
    rig.run(0.3)
    for i in (0, 1):  # the hook is open: no cable force any more (the plant stops modelling the payload)
        assert pull[i] >= 0.5 * vp.payload_mass_kg * vp.gravity_m_s2 and np.all(rig.plant.cable_force_ned(i) == 0.0)
    rig.run(4.0)
    for i in (0, 1):  # the hold's UDE absorbs the lost payload share (m_p g / 2 less to carry)
        assert np.linalg.norm(rig.plant.pos_ned(i) - start[i]) < 0.3
        assert rig.vehicles[i].custom_mode == CUSTOM_MODE_POSCTL
    c0.drain()
    c0.command(grip, 1.0, mavlink.GRIPPER_ACTION_RELEASE)  # the hook stays open: releasing again is harmless
    rig.service_only()
    assert c0.acks(grip)[-1] == mavlink.MAV_RESULT_ACCEPTED


def test_bad_setpoints_rejected_motors_finite(rig: Rig) -> None:
    hook = _offboard(rig)
    rig.on_tick.remove(hook)
    c, v = rig.clients[0], rig.vehicles[0]
    accepted = v.stats["accepted_setpoints"]
    bad: list[tuple[tuple[float, float, float, float], float]] = [
        ((math.nan, 0.0, 0.0, 0.0), rig.hover_thrust),
        (LEVEL_Q, math.nan),
        ((math.inf, 0.0, 0.0, 0.0), rig.hover_thrust),
        ((0.0, 0.0, 0.0, 0.0), rig.hover_thrust),
    ]
    n = [0]

    def send_bad(t: float) -> None:
        q, thrust = bad[n[0] % len(bad)]
        c.setpoint(q, thrust)
        c.send_raw(b"\xfd\x09garbage" if n[0] % 2 else b"\x00" * 7)
        n[0] += 1

    rig.on_tick.append(send_bad)
    # only bad input from now on: motors stay finite (Rig.tick asserts it) and it counts as no setpoint
    assert rig.run(2.0, until=lambda: v.custom_mode != CUSTOM_MODE_OFFBOARD)
    assert v.custom_mode == CUSTOM_MODE_HOLD
    assert v.stats["accepted_setpoints"] == accepted
    assert v.stats["rejected_setpoints"] >= n[0] - 1
    assert v.stats["bad_data"] + v.stats["parse_errors"] > 0
    assert v.stats["nan_rejects"] == 0
    rig.run(1.0)
    assert np.all(np.isfinite(rig.plant.pos_ned(0)))
    assert np.all(np.isfinite(v.sp_euler)) and math.isfinite(v.sp_thrust)


def test_nan_rates_and_masked_or_infinite_thrust(rig: Rig) -> None:
    """Beyond NaN q/thrust: NaN body rates are ignored (PX4 follows q here), -inf thrust and a NaN thrust
    with the attitude masked out are rejected; none of it reaches a motor or the setpoint."""
    hook = _offboard(rig)
    rig.on_tick.remove(hook)
    c, v = rig.clients[0], rig.vehicles[0]
    rejected, accepted = v.stats["rejected_setpoints"], v.stats["accepted_setpoints"]
    nan = math.nan
    ignore_attitude = 7 | 128

    def send(t: float) -> None:
        c.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, 0, LEVEL_Q, nan, nan, nan, rig.hover_thrust))
        c.setpoint(LEVEL_Q, -math.inf)
        c.setpoint((nan, nan, nan, nan), nan, type_mask=ignore_attitude)

    rig.on_tick.append(send)
    rig.run(1.0)  # Rig.tick asserts finite motors every tick
    n = round(1.0 / rig.dt_s)
    assert v.stats["accepted_setpoints"] - accepted == n  # the NaN-rate ones: rates are never followed
    assert v.stats["rejected_setpoints"] - rejected == 2 * n
    assert v.custom_mode == CUSTOM_MODE_OFFBOARD
    assert np.all(np.isfinite(v.sp_euler)) and v.sp_thrust == pytest.approx(rig.hover_thrust)
    assert v.stats["nan_rejects"] == 0


def test_sys_status_sensor_health_and_prearm_like_px4(rig: Rig) -> None:
    """MAVSDK's Telemetry.health reads SYS_STATUS: gyro/accel/mag, local position (vision), armable."""
    rig.service_only()
    m = rig.clients[0].of_type("SYS_STATUS")[-1]
    for bit in (
        mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO,
        mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
        mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG,
        mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION,
        mavlink.MAV_SYS_STATUS_PREARM_CHECK,
    ):
        assert m.onboard_control_sensors_present & bit and m.onboard_control_sensors_enabled & bit, bit
        assert m.onboard_control_sensors_health & bit, bit
    assert not m.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_GPS  # no global position
    assert not m.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER


# --- the vehicle-mode process (ycable plant --vehicle-mode) over real UDP --------------------------------------
REPO = Path(__file__).resolve().parents[1]
PROC_COM_OF_LOSS_T_S = 0.7  # not the default 1 s: --com-of-loss-t must reach the vehicles
API_REMOTE0, API_LOCAL0 = 5, 7  # indices in SitlConfig.all_ports() order; vehicle 2 at +1
HEARTBEAT_PERIOD_S = 1.0
TIMESTAMPED = ("ATTITUDE", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")  # carry time_boot_ms (vehicle time)
FAST_ATTITUDE_US = 4000  # ATTITUDE at the attitude rate (250 Hz): every vehicle tick is time-stamped


@pytest.fixture
def vehicle_process(tmp_path: Path) -> Iterator[VehicleProcess]:
    """The vehicle-mode plant process on free ports; SIGINT (then kill) by its own pid, whatever happens."""
    with vehicle_mode_plant(tmp_path, PROC_COM_OF_LOSS_T_S) as vp:
        yield vp


def _trim_roll() -> float:
    """Vehicle 1's hover roll in scenario1 [rad]: it balances its upper cable's pull towards the knot (west).

    Level, the pull (the horizontal share of half the payload weight, cable at 45 deg) drifts vehicle 1 into
    vehicle 2 within a few seconds of offboard flight.
    """
    vp, sc = load_vehicle(), load_scenario("scenario1")
    half_gap = 0.5 * math.dist(sc.pos1_ned_m, sc.pos2_ned_m)
    pull = 0.5 * vp.payload_mass_kg * vp.gravity_m_s2 * half_gap / math.sqrt(vp.upper_cable_m**2 - half_gap**2)
    return math.atan2(pull, (vp.mass_kg + 0.5 * vp.payload_mass_kg) * vp.gravity_m_s2)


def _vehicle_time(msgs: list[mavlink.MAVLink_message], i: int, step: int) -> float | None:
    """time_boot_ms [s] of the nearest time-stamped message after (step 1) or before (step -1) index ``i``."""
    j = i + step
    while 0 <= j < len(msgs):
        if msgs[j].get_type() in TIMESTAMPED:
            return msgs[j].time_boot_ms / MS_PER_S
        j += step
    return None


def _index(msgs: list[mavlink.MAVLink_message], pred: Callable[[mavlink.MAVLink_message], bool], start: int = 0) -> int:
    return next((i for i in range(start, len(msgs)) if pred(msgs[i])), -1)


class Streamer:
    """SET_ATTITUDE_TARGET at STREAM_HZ of wall time, stamped with the latest vehicle time seen before each send."""

    def __init__(self, c: Client, q: tuple[float, float, float, float], thrust: float) -> None:
        self.c, self.q, self.thrust = c, q, thrust
        self.first_s = math.nan
        self.last_s = math.nan
        self.bad: list[tuple[tuple[float, float, float, float], float]] = []  # sent along with each valid one
        self.n_bad = 0

    def __call__(self) -> None:
        t = _vehicle_time(self.c.received, len(self.c.received), -1)
        assert t is not None
        self.c.setpoint(self.q, self.thrust)
        for q, thrust in self.bad:
            self.c.setpoint(q, thrust)
            self.n_bad += 1
        if math.isnan(self.first_s):
            self.first_s = t
        self.last_s = t

    def vehicle_time(self) -> float:
        t = _vehicle_time(self.c.received, len(self.c.received), -1)
        return math.nan if t is None else t


def _pump(
    clients: list[Client], seconds: float, stream: Streamer | None = None, until: Callable[[], bool] | None = None
) -> bool:
    """Drain the clients (and stream) for ``seconds`` of wall time or until ``until()``; returns whether it held."""
    t_end = time.monotonic() + seconds
    next_sp = time.monotonic()
    while True:
        now = time.monotonic()
        for c in clients:
            c.drain()
        if stream is not None and now >= next_sp:
            stream()
            next_sp = max(next_sp + 1.0 / STREAM_HZ, now)
        if until is not None and until():
            return True
        if now >= t_end:
            return False
        time.sleep(0.001)


def _command_ack(clients: list[Client], c: Client, stream: Streamer | None, command: int, *params: float) -> int:
    """Send a COMMAND_LONG and wait (streaming on) for its ACK; returns its index in ``c.received``."""
    start = len(c.received)
    c.command(command, *params)
    is_ack = lambda m: m.get_type() == "COMMAND_ACK" and m.command == command  # noqa: E731
    assert _pump(clients, 2.0, stream, until=lambda: _index(c.received, is_ack, start) >= 0), f"no ACK to {command}"
    return _index(c.received, is_ack, start)


@pytest.mark.processes
def test_process_offboard_proof_of_life_nan_setpoints_and_loss_failsafe(vehicle_process: VehicleProcess) -> None:
    """pymavlink against the real process: OFFBOARD denied < 1 s of stream, accepted after; NaN setpoints
    rejected and counted while a valid stream keeps OFFBOARD; stream stopped -> AUTO.LOITER COM_OF_LOSS_T
    after the last setpoint (vehicle time), first in the STATUSTEXT, then in the next 1 Hz HEARTBEAT."""
    vp = vehicle_process
    t_wall0 = time.monotonic()
    params = load_vehicle()
    hover = (params.mass_kg + 0.5 * params.payload_mass_kg) * params.gravity_m_s2 / params.max_thrust_n
    trim = _trim_roll()
    c1, c2 = Client(vp.ports[API_REMOTE0]), Client(vp.ports[API_REMOTE0 + 1])
    clients = [c1, c2]
    try:
        for i, c in enumerate(clients):
            c.target, c.sysid = ("127.0.0.1", vp.ports[API_LOCAL0 + i]), i + 1
        assert _pump(clients, 10.0, until=lambda: all(c.of_type("HEARTBEAT") for c in clients)), vp.log()
        k = _command_ack(clients, c1, None, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                         FAST_ATTITUDE_US)  # fmt: skip
        assert c1.received[k].result == mavlink.MAV_RESULT_ACCEPTED
        for c in clients:
            k = _command_ack(clients, c, None, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            assert c.received[k].result == mavlink.MAV_RESULT_ACCEPTED

        # --- proof of life: DENIED after 0.3 s of stream, ACCEPTED after > 1 s ---
        stream = Streamer(c1, quat_from_euler(trim, 0.0, 0.0), hover)
        _pump(clients, 0.3, stream)
        k = _command_ack(clients, c1, stream, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                         PX4_MAIN_MODE_OFFBOARD)  # fmt: skip
        assert c1.received[k].result == mavlink.MAV_RESULT_DENIED
        t_denied = _vehicle_time(c1.received, k, 1) or stream.vehicle_time()
        assert t_denied - stream.first_s < 1.0
        assert any(
            m.text.startswith("Switching to Offboard is currently not available") for m in c1.of_type("STATUSTEXT")
        )
        assert _pump(clients, 2.0, stream, until=lambda: stream.vehicle_time() - stream.first_s > 1.2)
        k = _command_ack(clients, c1, stream, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                         PX4_MAIN_MODE_OFFBOARD)  # fmt: skip
        assert c1.received[k].result == mavlink.MAV_RESULT_ACCEPTED
        t_offboard = _vehicle_time(c1.received, k, 1) or stream.vehicle_time()
        assert t_offboard - stream.first_s > 1.0
        k = _command_ack(clients, c1, stream, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        assert c1.received[k].result == mavlink.MAV_RESULT_ACCEPTED
        hb = [m for m in c1.received[k - 3 :] if m.get_type() == "HEARTBEAT"]  # the reply precedes its ACK
        assert hb and hb[-1].custom_mode == CUSTOM_MODE_OFFBOARD

        # --- NaN setpoints along with the valid stream: rejected, counted, harmless ---
        nan = math.nan
        stream.bad = [((nan, 0.0, 0.0, 0.0), hover), (LEVEL_Q, nan), ((nan, nan, nan, nan), nan), (LEVEL_Q, math.inf)]
        start = len(c1.received)
        _pump(clients, 1.2, stream)
        stream.bad = []
        n_bad = stream.n_bad
        assert n_bad >= 4 * 15
        window = c1.received[start:]
        hbs = [m for m in window if m.get_type() == "HEARTBEAT"]
        assert hbs and all(m.custom_mode == CUSTOM_MODE_OFFBOARD for m in hbs)  # the valid stream keeps OFFBOARD
        att = [m for m in window if m.get_type() == "ATTITUDE"]
        assert len(att) > 200
        assert all(abs(m.roll - trim) < math.radians(1.0) and abs(m.pitch) < math.radians(1.0) for m in att)
        # SYS_STATUS errors_comm counts the rejected setpoints (no other bad input was sent)
        is_counted = lambda: any(m.errors_comm == n_bad for m in c1.of_type("SYS_STATUS")[-2:])  # noqa: E731
        assert _pump(clients, 2.5, stream, until=is_counted), [m.errors_comm for m in c1.of_type("SYS_STATUS")]

        # --- the stream stops: COM_OF_LOSS_T after the last setpoint -> AUTO.LOITER ---
        last_sp = stream.last_s
        start = len(c1.received)
        is_lost = lambda m: m.get_type() == "STATUSTEXT" and m.text.startswith("offboard lost")  # noqa: E731
        assert _pump(clients, PROC_COM_OF_LOSS_T_S + 2.0, until=lambda: _index(c1.received, is_lost, start) >= 0)
        k = _index(c1.received, is_lost, start)
        t_lost = _vehicle_time(c1.received, k, 1)
        if t_lost is None:  # the switching tick's ATTITUDE not drained yet
            assert _pump(clients, 0.5, until=lambda: _vehicle_time(c1.received, k, 1) is not None)
            t_lost = _vehicle_time(c1.received, k, 1)
        assert t_lost is not None
        loss_s = t_lost - last_sp  # >= the true gap: last_sp is a lower bound of the vehicle time it arrived
        assert PROC_COM_OF_LOSS_T_S < loss_s <= PROC_COM_OF_LOSS_T_S + 0.1, loss_s
        assert all(m.custom_mode == CUSTOM_MODE_OFFBOARD for m in c1.received[start:k] if m.get_type() == "HEARTBEAT")
        is_hb = lambda m: m.get_type() == "HEARTBEAT"  # noqa: E731
        assert _pump(clients, HEARTBEAT_PERIOD_S + 0.5, until=lambda: _index(c1.received, is_hb, k) >= 0)
        h = _index(c1.received, is_hb, k)
        assert c1.received[h].custom_mode == CUSTOM_MODE_HOLD
        assert _pump(clients, 0.5, until=lambda: _vehicle_time(c1.received, h, 1) is not None)
        hb_s = _vehicle_time(c1.received, h, 1)
        assert hb_s is not None and hb_s - last_sp <= PROC_COM_OF_LOSS_T_S + HEARTBEAT_PERIOD_S + 0.1
        _pump(clients, 1.0)  # holding
        lp = c1.of_type("LOCAL_POSITION_NED")[-1]
        assert all(math.isfinite(v) for v in (lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz))
        assert c1.of_type("HEARTBEAT")[-1].custom_mode == CUSTOM_MODE_HOLD
    finally:
        for c in clients:
            c.sock.close()

    # --- Ctrl-C ends the run cleanly; the vehicle's own counts agree ---
    vp.proc.send_signal(signal.SIGINT)
    assert vp.proc.wait(timeout=10) == 0, vp.log()
    stats = json.loads((vp.out / "plant_stats.json").read_text())
    v1 = stats["vehicles"][0]
    assert stats["plant_fault"] is None
    assert v1["mode"] == "AUTO.LOITER" and v1["armed"] and v1["offboard_losses"] == 1
    assert v1["rejected_setpoints"] == n_bad and v1["nan_rejects"] == 0 and v1["handler_errors"] == 0
    rows = np.load(vp.out / "plant_rows.npy")
    assert len(rows) > 100 and np.all(np.isfinite(rows))
    print(
        f"\nprocess: offboard accepted after {t_offboard - stream.first_s:.3f} s of stream (denied at "
        f"{t_denied - stream.first_s:.3f} s); {n_bad} NaN/inf setpoints rejected; loss -> AUTO.LOITER {loss_s:.3f} s "
        f"after the last setpoint (COM_OF_LOSS_T {PROC_COM_OF_LOSS_T_S} s), in the HEARTBEAT {hb_s - last_sp:.3f} s "
        f"after; wall {time.monotonic() - t_wall0:.1f} s"
    )


def _read_params(rig: Rig, names: list[str | int]) -> dict[str, mavlink.MAVLink_param_value_message]:
    c = rig.clients[0]
    for name in names:
        by_id = isinstance(name, str)
        c.send(
            mavlink.MAVLink_param_request_read_message(1, 1, (name if by_id else "").encode(), -1 if by_id else name)
        )
    rig.service_only()
    return {str(m.param_id): m for m in c.of_type("PARAM_VALUE")}


def test_the_autopilot_parameters_an_offboard_controller_checks_are_answered_as_px4_encodes_them(rig: Rig) -> None:
    got = _read_params(rig, ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER", "NO_SUCH_PARAM", 1])
    assert set(got) == {"COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER"}  # index 1 is COM_OBL_RC_ACT again
    assert got["COM_OF_LOSS_T"].param_value == pytest.approx(COM_OF_LOSS_T_S)
    action = got["COM_OBL_RC_ACT"]
    assert action.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", action.param_value))[0] == 5  # Hold, bytewise as PX4 sends it
    assert decode_param_value(action.param_value, action.param_type, bytewise=True) == 5.0
    v = load_vehicle()
    assert got["MPC_THR_HOVER"].param_value == pytest.approx(v.mass_kg * v.gravity_m_s2 / v.max_thrust_n, rel=1e-6)


def test_home_is_on_the_ground_below_the_start(rig: Rig) -> None:
    """PX4 sets home where it armed, on the ground: an offboard controller measures its height above it."""
    c = rig.clients[0]
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
    rig.service_only()
    (home,) = c.of_type("HOME_POSITION")
    assert (home.x, home.y, home.z) == pytest.approx((POS1[0], POS1[1], 0.0))
    assert c.acks(mavlink.MAV_CMD_REQUEST_MESSAGE) == [mavlink.MAV_RESULT_ACCEPTED]
