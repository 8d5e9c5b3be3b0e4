"""Vehicle mode: each quadrotor of the real plant behind a ``Px4Vehicle`` on a real UDP socket.

A ``Rig`` steps the plant at the attitude rate with both vehicles (the Y cable couples them), each
with its own ``Px4Vehicle`` and its own pymavlink client socket (the offboard API side, on an
ephemeral port so parallel runs never collide). Per tick: the clients send, each vehicle services
its socket and computes its motors, the plant sub-steps. Time is simulated throughout.
"""

from __future__ import annotations

import math
import socket
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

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
    quat_from_euler,
)
from ycable.config import load_gains, load_vehicle

CLIENT_SYSID, CLIENT_COMPID = 245, mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # MAVSDK-like
POS1, POS2 = (0.0, 0.0, -1.0), (0.0, -1.0, -1.0)
PLANT_HZ = 1000.0
STREAM_HZ = 20.0
COM_OF_LOSS_T_S = 1.0
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)


class Client:
    """The offboard side of one vehicle: a raw UDP socket with a pymavlink packer and parser."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind(("127.0.0.1", 0))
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

    def __init__(self) -> None:
        vp, gains = load_vehicle(), load_gains()
        self.plant = Plant(vp, POS1, POS2, PLANT_HZ)
        self.dt_s = 1.0 / gains.attitude_hz
        self.substeps = int(round(PLANT_HZ / gains.attitude_hz))
        self.hover_thrust = (vp.mass_kg + 0.5 * vp.payload_mass_kg) * vp.gravity_m_s2 / vp.max_thrust_n
        self.clients = [Client(), Client()]
        self.vehicles = [
            Px4Vehicle(self.plant, i, i + 1, vp, gains, remote=self.clients[i].address, com_of_loss_t_s=COM_OF_LOSS_T_S)
            for i in range(2)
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
    c.command(mavlink.MAV_CMD_NAV_TAKEOFF)
    rig.service_only()
    assert c.acks(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == [mavlink.MAV_RESULT_ACCEPTED] * 2
    assert c.acks(mavlink.MAV_CMD_REQUEST_MESSAGE) == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED]
    assert c.acks(mavlink.MAV_CMD_NAV_TAKEOFF) == [mavlink.MAV_RESULT_UNSUPPORTED]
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
