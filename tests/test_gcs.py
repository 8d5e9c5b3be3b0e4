"""The ground-station link against real UDP sockets and the real flight stack of an in-process run.

Each test steps a scenario-4 ``Simulation`` by hand with a ``GcsLink`` on vehicle 1 (the order a
flight-stack process uses: measure, ``update_state``, ``service``, ``step``) and talks to it from
one or two ground-station clients: raw UDP sockets with a pymavlink parser, or pymavlink's own
``mavutil`` ``udpin`` connection listening like QGroundControl.
"""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flightstack.telemetry_view import StackTelemetry
from ground.config import load_gains, load_vehicle
from ground.scenario import load_scenario
from mavlink_bridge.gcs import DISARM_FORCE_MAGIC, NAMED_VALUES, GcsLink
from mavlink_bridge.params import ParamTable
from mavlink_bridge.protocol_version import MSG_PROTOCOL_VERSION
from mavlink_bridge.server.component import STATUSTEXT_LEN
from ycable.harness.sim import Simulation

pytestmark = pytest.mark.network  # the GCS link on real UDP sockets

SYSID = 1
GCS_SYSID, GCS_COMPID = 255, mavlink.MAV_COMP_ID_MISSIONPLANNER
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
MAX_PUMP_TICKS = 200
BUMP_TOL = 1e-3  # max motor-command difference against the unchanged twin on the tick after a change


def _f32(x: float) -> float:
    """What a float survives as in a MAVLink float field."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def new_sim() -> Simulation:
    sim = Simulation(load_scenario("scenario4").with_duration(5), load_vehicle(), load_gains())
    for i, fs in enumerate(sim.stacks):
        fs.reset(sim.measure(i))
    return sim


def step(sim: Simulation) -> np.ndarray:
    """One attitude tick of both stacks and the plant; returns both vehicles' motor commands."""
    out = np.empty((2, 4))
    for i, fs in enumerate(sim.stacks):
        out[i] = fs.step(sim.measure(i))
        sim.plant.set_motor_commands(i, out[i])
    sim.plant.step(sim.substeps)
    return out


class Client:
    """A ground station on a raw UDP socket: sends to the link, keeps everything it receives."""

    def __init__(self, link_addr: tuple[str, int], sysid: int = GCS_SYSID, compid: int = GCS_COMPID) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.link_addr = link_addr
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.got: list[mavlink.MAVLink_message] = []

    @property
    def addr(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def send(self, msg: mavlink.MAVLink_message) -> None:
        self.sock.sendto(msg.pack(self.mav), self.link_addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.link_addr)

    def poll(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return
            self.got += [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]

    def of(self, kind: str) -> list[mavlink.MAVLink_message]:
        return [m for m in self.got if m.get_type() == kind]

    def acks(self, command: int) -> list[int]:
        return [m.result for m in self.of("COMMAND_ACK") if m.command == command]

    def clear(self) -> None:
        self.got.clear()

    def command(self, command: int, *params: float, target: int = SYSID) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(mavlink.MAVLink_command_long_message(target, 1, command, 0, *p))


class Rig:
    """A stepped simulation, a GcsLink on vehicle 1 and the clients that poll after every tick."""

    def __init__(self, gcs_addr: tuple[str, int] | None = None, **link_kw: object) -> None:
        self.sim = new_sim()
        self.fs = self.sim.stacks[0]
        self.params = ParamTable(self.fs.gains, self.fs.vehicle_id)
        self.params.bind_form_l(lambda: float(self.fs.formation_size[0]))  # vehicle 1's L_d, read-only
        p = self.sim.plant
        link_kw.setdefault(
            "truth", lambda: {"L": p.formation_size_m, "alpha": p.alpha, "beta": p.beta, "tension": p.tension_n}
        )
        self.link = GcsLink(StackTelemetry(self.fs), self.params, SYSID, gcs_addr=gcs_addr, **link_kw)  # type: ignore[arg-type]
        self.clients: list[Client] = []
        self.pollers: list[Callable[[], None]] = []
        self.motors = np.zeros((2, 4))

    @property
    def t(self) -> float:
        return self.sim.plant.t_s

    def client(self) -> Client:
        """A new ground station that announces itself with a HEARTBEAT, as QGroundControl does."""
        c = Client(self.link.address)
        c.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        self.clients.append(c)
        return c

    def tick(self) -> np.ndarray:
        meas = self.sim.measure(0)
        self.link.update_state(meas)
        self.link.service(meas.t_s)
        self.motors = step(self.sim)
        for c in self.clients:
            c.poll()
        for poll in self.pollers:
            poll()
        return self.motors

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds * self.sim.gains.attitude_hz))):
            self.tick()

    def until(self, done: Callable[[], bool], max_ticks: int = MAX_PUMP_TICKS) -> None:
        for _ in range(max_ticks):
            self.tick()
            if done():
                return
        raise AssertionError("no answer within the tick budget")

    def close(self) -> None:
        self.link.close()
        for c in self.clients:
            c.sock.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


# ----------------------------------------------------------------------------------------------


def test_heartbeat_at_1hz_of_simulated_time_to_a_listening_gcs() -> None:
    """A QGroundControl-like listener (mavutil udpin) gets HEARTBEATs once per simulated second."""
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=GCS_SYSID)
    r = Rig(gcs_addr=gcs.port.getsockname())
    beats: list[tuple[float, object]] = []

    def poll() -> None:
        while (m := gcs.recv_match(blocking=False)) is not None:
            if m.get_type() == "HEARTBEAT":
                beats.append((r.t, m))

    r.pollers.append(poll)
    try:
        r.run(5.0)
        assert len(beats) == 5
        times = np.array([t for t, _ in beats])
        assert np.allclose(np.diff(times), 1.0, atol=1.5 / r.sim.gains.attitude_hz)
        for _, hb in beats:
            assert hb.get_srcSystem() == SYSID and hb.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == mavlink.MAV_STATE_ACTIVE
        # the other streams reach the listener as well
        kinds = set()
        r.pollers[0] = lambda: kinds.update(m.get_type() for m in iter(lambda: gcs.recv_match(blocking=False), None))
        r.run(0.5)
        assert {"ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ATTITUDE_TARGET"} <= kinds
        assert {"POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_FLOAT"} <= kinds
    finally:
        r.close()
        gcs.close()


def test_arm_disarm_rules_and_heartbeat_flags() -> None:
    calls: list[tuple[int, list[float]]] = []

    def on_command(cmd: int, params: list[float]) -> tuple[int, str]:
        calls.append((cmd, params))
        return mavlink.MAV_RESULT_ACCEPTED, ""

    r = Rig(on_command=on_command)
    try:
        c = r.client()
        arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        c.command(arm, 0.0)  # disarm in flight: refused without the magic number, hook not asked
        r.until(lambda: len(c.acks(arm)) == 1)
        assert c.acks(arm) == [mavlink.MAV_RESULT_DENIED] and calls == []
        assert any("Disarm refused" in m.text for m in c.of("STATUSTEXT"))
        c.command(arm, 0.5)  # neither 0 nor 1
        r.until(lambda: len(c.acks(arm)) == 2)
        assert c.acks(arm)[-1] == mavlink.MAV_RESULT_DENIED
        c.command(arm, 0.0, float(DISARM_FORCE_MAGIC))
        r.until(lambda: len(c.acks(arm)) == 3)
        assert c.acks(arm)[-1] == mavlink.MAV_RESULT_ACCEPTED and calls[-1][0] == arm and not r.link.armed
        c.clear()
        r.run(1.0)
        hb = c.of("HEARTBEAT")[-1]
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
    finally:
        r.close()


def test_param_request_list_returns_the_whole_table(rig: Rig) -> None:
    c = rig.client()
    c.send(mavlink.MAVLink_param_request_list_message(SYSID, 1))
    n = len(rig.params)
    rig.until(lambda: len(c.of("PARAM_VALUE")) >= n)
    rig.run(0.1)  # and nothing more arrives
    values = c.of("PARAM_VALUE")
    assert len(values) == n
    assert sorted(v.param_index for v in values) == list(range(n))
    assert all(v.param_count == n and v.param_type == REAL32 for v in values)
    for v in values:
        name = v.param_id.rstrip("\x00")
        assert rig.params.index(name) == v.param_index
        assert v.param_value == _f32(rig.params.get(name))
    # single reads: by id, by index; an unknown id (exactly 16 characters) gets no answer
    c.clear()
    c.send(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"Z_TSTAR", -1))
    c.send(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"", 0))
    c.send(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"ABCDEFGHIJKLMNOP", -1))
    rig.until(lambda: len(c.of("PARAM_VALUE")) >= 2)
    rig.run(0.05)
    got = {v.param_id: (v.param_index, v.param_value) for v in c.of("PARAM_VALUE")}
    assert got == {"Z_TSTAR": (rig.params.index("Z_TSTAR"), _f32(0.04)), "UDE_EPS": (0, 1.0)}


def test_good_param_set_applies_bumpless(rig: Rig) -> None:
    """UDE_EPS 1 -> 2 mid-flight: PARAM_VALUE with 2, the stack's gains change, no jump in the motors."""
    twin = new_sim()
    c = rig.client()
    for _ in range(int(rig.sim.gains.attitude_hz)):  # 1 s, identical so far
        assert np.array_equal(rig.tick(), step(twin))
    # the UDEs carry the cable load: changing T without rescaling their integrals would jump the
    # motors by ~9e-3 here; the bumpless change moves them by ~2e-5
    assert np.any(np.abs(rig.fs.f_hat_xi) > 1e-2)
    gains_before = rig.fs.gains
    c.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 2.0, REAL32))
    motors = rig.tick()  # the set is applied in this tick's service, before the stack steps
    diff = np.abs(motors - step(twin)).max()
    assert rig.fs.gains is not gains_before and rig.fs.gains.epsilon == 2.0
    assert rig.fs.t_xi == pytest.approx(2.0 * np.asarray(twin.stacks[0].t_xi))
    assert diff < BUMP_TOL
    values = c.of("PARAM_VALUE")
    assert [(v.param_id, v.param_value) for v in values] == [("UDE_EPS", 2.0)]
    assert rig.link.stats()["param_sets_accepted"] == 1 and not c.of("STATUSTEXT")
    for _ in range(int(rig.sim.gains.attitude_hz)):  # the change does act: the runs part
        rig.tick()
        step(twin)
    assert np.abs(rig.fs.f_hat_xi - twin.stacks[0].f_hat_xi).max() > 1e-4


@pytest.mark.parametrize(
    ("name", "value", "why"),
    [
        (b"X_ALPHA", 0.0, "Stability Condition 1"),
        (b"X_KP", -1.0, "out of range"),
        (b"X_KP", math.nan, "finite"),
        (b"RATE_ATT_HZ", 100.0, "read-only"),
    ],
)
def test_refused_param_set_answers_the_old_value_and_says_why(rig: Rig, name: bytes, value: float, why: str) -> None:
    c = rig.client()
    rig.run(0.1)
    old = rig.params.get(name.decode())
    gains_before = rig.fs.gains
    c.send(mavlink.MAVLink_param_set_message(SYSID, 1, name, value, REAL32))
    rig.until(lambda: bool(c.of("PARAM_VALUE")))
    rig.run(0.02)
    (pv,) = c.of("PARAM_VALUE")
    assert pv.param_id == name.decode() and pv.param_value == _f32(old)
    texts = c.of("STATUSTEXT")
    assert texts and all(t.severity == mavlink.MAV_SEVERITY_WARNING for t in texts)
    full = "".join(t.text for t in texts)
    assert name.decode() in full and why in full
    assert rig.fs.gains is gains_before and rig.params.get(name.decode()) == old
    assert rig.link.stats()["param_sets_refused"] == 1


def test_set_message_interval_changes_the_attitude_rate(rig: Rig) -> None:
    c = rig.client()
    interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    rig.run(0.1)

    def rate_over(seconds: float) -> float:
        c.clear()
        rig.run(seconds)
        return len(c.of("ATTITUDE")) / seconds

    assert rate_over(2.0) == pytest.approx(50.0, abs=1.0)
    for us, hz in ((100_000.0, 10.0), (-1.0, 0.0), (0.0, 50.0), (4_000.0, 250.0)):
        c.command(interval, mavlink.MAVLINK_MSG_ID_ATTITUDE, us)
        rig.until(lambda: bool(c.acks(interval)))
        assert c.acks(interval) == [mavlink.MAV_RESULT_ACCEPTED]
        assert rate_over(2.0) == pytest.approx(hz, abs=1.0)
    c.clear()
    c.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE)
    for bad in ((mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0), (9999.0, 1e5), (math.nan, 1e5), (30.5, 1e5)):
        c.command(interval, *bad)  # too fast, not a stream, NaN, not an integer
    rig.until(lambda: len(c.acks(interval)) == 4)
    assert c.acks(interval) == [mavlink.MAV_RESULT_DENIED] * 4
    assert [m.interval_us for m in c.of("MESSAGE_INTERVAL")] == [4000]


def test_request_message_versions_and_streams(rig: Rig) -> None:
    c = rig.client()
    req = mavlink.MAV_CMD_REQUEST_MESSAGE
    rig.run(0.1)
    c.command(req, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    c.send(mavlink.MAVLink_command_int_message(SYSID, 1, 0, req, 0, 0, MSG_PROTOCOL_VERSION, 0, 0, 0, 0, 0, 0))
    c.command(req, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
    c.command(req, mavlink.MAVLINK_MSG_ID_HOME_POSITION)  # we have no home: denied
    rig.until(lambda: len(c.acks(req)) == 4)
    assert c.acks(req) == [mavlink.MAV_RESULT_ACCEPTED] * 3 + [mavlink.MAV_RESULT_DENIED]
    (av,) = c.of("AUTOPILOT_VERSION")
    assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and av.uid == SYSID
    (pv,) = c.of("PROTOCOL_VERSION")
    assert (pv.version, pv.min_version, pv.max_version) == (200, 100, 200)
    assert c.of("SYS_STATUS")
    # the legacy requests
    c.clear()
    c.command(mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1.0)
    c.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0)
    rig.until(lambda: len(c.of("COMMAND_ACK")) == 2)
    assert c.of("PROTOCOL_VERSION") and c.of("AUTOPILOT_VERSION")


def test_unknown_and_misaddressed_commands(rig: Rig) -> None:
    c = rig.client()
    rig.run(0.1)
    c.command(mavlink.MAV_CMD_USER_1, 1.0)
    c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -2.0)  # no on_command hook: nobody can fly it
    c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, target=SYSID + 1)
    rig.until(lambda: len(c.of("COMMAND_ACK")) >= 2)
    rig.run(0.05)
    assert c.acks(mavlink.MAV_CMD_USER_1) == [mavlink.MAV_RESULT_UNSUPPORTED]
    assert c.acks(mavlink.MAV_CMD_NAV_TAKEOFF) == [mavlink.MAV_RESULT_UNSUPPORTED]
    assert not c.acks(mavlink.MAV_CMD_REQUEST_MESSAGE)  # for another vehicle: not ours to answer
    ack = c.of("COMMAND_ACK")[0]
    assert (ack.target_system, ack.target_component) == (GCS_SYSID, GCS_COMPID)
    assert rig.link.stats()["not_for_us"] == 1


def test_flight_commands_go_to_the_hook() -> None:
    calls: list[tuple[int, list[float]]] = []

    def on_command(cmd: int, params: list[float]) -> tuple[int, str]:
        calls.append((cmd, params))
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return mavlink.MAV_RESULT_DENIED, "Land refused: payload attached"
        if cmd == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            raise RuntimeError("hook bug")
        return mavlink.MAV_RESULT_ACCEPTED, ""

    r = Rig(on_command=on_command)
    try:
        c = r.client()
        c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, -2.0)
        c.send(mavlink.MAVLink_command_int_message(SYSID, 1, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_CMD_NAV_LAND,
                                                   0, 0, 0, 0, 0, 0, 12, 34, 0.5))  # fmt: skip
        c.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4.0)
        c.command(mavlink.MAV_CMD_NAV_LOITER_UNLIM)
        r.until(lambda: len(c.of("COMMAND_ACK")) == 4)
        accepted, denied, failed = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED
        assert [a.result for a in c.of("COMMAND_ACK")] == [accepted, denied, accepted, failed]
        assert calls[0] == (mavlink.MAV_CMD_NAV_TAKEOFF, [0.0] * 6 + [-2.0])
        assert calls[1] == (mavlink.MAV_CMD_NAV_LAND, [0.0] * 4 + [12.0, 34.0, 0.5])
        assert any(t.text == "Land refused: payload attached" for t in c.of("STATUSTEXT"))
        assert r.link.stats()["hook_errors"] == 1
        c.clear()
        r.run(1.0)
        assert c.of("HEARTBEAT")[-1].custom_mode == 4
    finally:
        r.close()


def test_gripper_release_once() -> None:
    releases: list[float] = []
    r = Rig()
    r.link.on_release = lambda: (releases.append(r.t), r.sim.plant.release_payload())
    try:
        c = r.client()
        grip = mavlink.MAV_CMD_DO_GRIPPER
        r.run(0.2)
        c.command(grip, 1.0, 0.0)
        r.until(lambda: len(c.acks(grip)) == 1)
        assert c.acks(grip) == [mavlink.MAV_RESULT_ACCEPTED] and len(releases) == 1 and r.sim.plant.released
        assert any(t.text == "Payload released" for t in c.of("STATUSTEXT"))
        c.command(grip, 1.0, 0.0)  # again: already released
        c.command(grip, 1.0, 1.0)  # grab: not in flight
        c.command(grip, 7.0, 0.0)  # no such gripper
        r.until(lambda: len(c.acks(grip)) == 4)
        assert c.acks(grip)[1:] == [mavlink.MAV_RESULT_DENIED] * 3 and len(releases) == 1
        r.run(0.5)
        assert np.all(np.isfinite(r.motors))
    finally:
        r.close()
    r2 = Rig()  # no release hook: denied
    try:
        c = r2.client()
        c.command(mavlink.MAV_CMD_DO_GRIPPER, 0.0, 0.0)
        r2.until(lambda: bool(c.acks(mavlink.MAV_CMD_DO_GRIPPER)))
        assert c.acks(mavlink.MAV_CMD_DO_GRIPPER) == [mavlink.MAV_RESULT_DENIED]
    finally:
        r2.close()


def test_two_ground_stations_each_get_their_answers(rig: Rig) -> None:
    a, b = rig.client(), rig.client()
    n = len(rig.params)
    a.send(mavlink.MAVLink_param_request_list_message(SYSID, 1))
    b.send(mavlink.MAVLink_param_request_list_message(0, 0))  # broadcast
    rig.until(lambda: len(a.of("PARAM_VALUE")) >= n and len(b.of("PARAM_VALUE")) >= n)
    rig.run(0.05)
    for c in (a, b):
        assert sorted(v.param_index for v in c.of("PARAM_VALUE")) == list(range(n))
        assert c.of("HEARTBEAT") and c.of("ATTITUDE")  # telemetry reaches every known station
    assert sorted(rig.link.known_gcs()) == sorted([a.addr, b.addr])
    a.clear()
    b.clear()
    a.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"Y_KD", 2.5, REAL32))
    a.command(mavlink.MAV_CMD_REQUEST_MESSAGE, MSG_PROTOCOL_VERSION)
    rig.until(lambda: bool(a.of("COMMAND_ACK")) and bool(b.of("PARAM_VALUE")))
    rig.run(0.05)
    for c in (a, b):  # the new value reaches both, so both caches stay right
        assert [(v.param_id, v.param_value) for v in c.of("PARAM_VALUE")] == [("Y_KD", 2.5)]
    assert rig.fs.gains.channels["y"].kd == 2.5
    assert a.of("PROTOCOL_VERSION") and not b.of("PROTOCOL_VERSION") and not b.of("COMMAND_ACK")


def test_garbage_is_counted_and_nothing_crashes(rig: Rig) -> None:
    c = rig.client()
    rig.run(0.1)
    good = mavlink.MAVLink_param_request_read_message(SYSID, 1, b"X_KP", -1).pack(c.mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(good)
    unknown[7:10] = (0xABCDE).to_bytes(3, "little")  # a message id nobody defines
    rng = np.random.default_rng(7)
    for data in (b"\x00" * 20, rng.bytes(300), good[:9], bytes(bad_crc), bytes(unknown), b"\xfd", rng.bytes(60000)):
        c.raw(data)
    c.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"X_KP", math.inf, REAL32))
    c.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"X_KP", 4.0, mavlink.MAV_PARAM_TYPE_INT32))
    c.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"NO_SUCH_PARAM_16", 1.0, REAL32))  # 16 chars, no NUL
    c.send(mavlink.MAVLink_param_request_read_message(SYSID, 1, b"", 9999))
    c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, math.nan)
    c.command(mavlink.MAV_CMD_DO_GRIPPER, math.nan, math.nan)
    c.send(mavlink.MAVLink_timesync_message(5, 6))  # an answer nobody asked for
    c.send(mavlink.MAVLink_gps_raw_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0))  # valid but not for us to act on
    rig.run(0.2)
    s = rig.link.stats()
    # unknown ids skip the CRC check in pymavlink, so random bytes also yield "unknown messages"
    assert s["garbage_datagrams"] >= 5 and s["bad_data"] >= 3 and s["unknown_messages"] >= 1
    assert s["truncated_datagrams"] >= 1 and s["ignored_messages"] >= 3
    assert s["param_sets_refused"] == 3 and s["handler_errors"] == 0 and s["parse_errors"] == 0
    assert c.acks(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == [mavlink.MAV_RESULT_DENIED]
    assert c.acks(mavlink.MAV_CMD_DO_GRIPPER) == [mavlink.MAV_RESULT_DENIED]
    assert rig.params.get("X_KP") == 3.0 and rig.fs.gains.channels["x"].kp == 3.0
    assert "'NO_SUCH_PARAM_16': unknown parameter" in "".join(m.text for m in c.of("STATUSTEXT"))
    meas = rig.sim.measure(0)
    meas.pos_ned_m[0] = math.nan  # a bad measurement is not shown (the stack rejects it as well)
    rig.link.update_state(meas)
    assert rig.link.stats()["bad_state"] == 1
    # the link still answers, the vehicle still flies
    c.clear()
    c.raw(good)
    rig.until(lambda: bool(c.of("PARAM_VALUE")))
    assert c.of("PARAM_VALUE")[0].param_id == "X_KP"
    assert np.all(np.isfinite(rig.motors)) and abs(rig.sim.plant.formation_size_m - 1.0) < 0.05
    rig.link.service(math.nan)  # a bad clock is ignored, not raised


def test_named_value_floats_arrive_finite_with_documented_names(rig: Rig) -> None:
    c = rig.client()
    rig.run(2.0)
    nv = c.of("NAMED_VALUE_FLOAT")
    names = {m.name for m in nv}
    assert names == set(NAMED_VALUES)
    assert all(len(n) <= 10 for n in names)
    assert all(math.isfinite(m.value) for m in nv)
    per_name = len(nv) / len(NAMED_VALUES) / 2.0
    assert per_name == pytest.approx(10.0, abs=1.0)
    last = {m.name: m.value for m in nv}
    assert last["L"] == pytest.approx(rig.sim.plant.formation_size_m, abs=5e-3)
    assert last["L_D"] == pytest.approx(1.0) and last["TENSION"] > 0.0
    assert last["UDE_Y"] == pytest.approx(rig.fs.f_hat_xi[2], abs=0.05)
    assert last["HOLDING"] == 0.0


def test_named_values_without_truth_skip_the_measured_ones() -> None:
    r = Rig(truth=None)
    try:
        c = r.client()
        r.run(0.5)
        assert {m.name for m in c.of("NAMED_VALUE_FLOAT")} == set(NAMED_VALUES) - {"L", "ALPHA", "BETA", "TENSION"}
    finally:
        r.close()


def test_timesync_and_statustext(rig: Rig) -> None:
    c = rig.client()
    rig.run(0.5)
    c.send(mavlink.MAVLink_timesync_message(0, 123456789))
    rig.until(lambda: bool(c.of("TIMESYNC")))
    (ts,) = c.of("TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 == pytest.approx(rig.t * 1e9, abs=0.02e9)
    c.clear()
    rig.link.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Peer lost: vehicle 2 silent for 0.5 s")
    long = "Slack cable: tension " + "x" * 80 + " end"
    rig.link.statustext(mavlink.MAV_SEVERITY_WARNING, long)
    rig.tick()
    texts = c.of("STATUSTEXT")
    assert (texts[0].severity, texts[0].id) == (mavlink.MAV_SEVERITY_CRITICAL, 0)
    assert texts[0].text == "Peer lost: vehicle 2 silent for 0.5 s"
    chunks = texts[1:]
    assert len(chunks) == math.ceil(len(long) / STATUSTEXT_LEN) and len({m.id for m in chunks}) == 1
    assert chunks[0].id != 0 and [m.chunk_seq for m in chunks] == list(range(len(chunks)))
    assert "".join(m.text for m in chunks) == long
