"""The offboard controller's pure pipeline: TelemetryMonitor -> FlightStack.position_step -> attitude_setpoint.

The issue's key property: bad telemetry (NaN, a jump, a stale stream) never produces a NaN or an
out-of-limit setpoint. ``ycable offboard`` (VehicleController.tick) is mirrored here without sockets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightstack import laws
from flightstack.attitude_setpoint import (
    THRUST_CLIMB_RATE,
    THRUST_PX4,
    AttitudeSetpoint,
    SetpointLimits,
    attitude_setpoint,
)
from flightstack.mission_clock import MissionClock
from flightstack.telemetry_monitor import ATTITUDE, MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED, POSITION, TelemetryMonitor
from flightstack.trajectory import Trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import load_gains
from ground.kinematics import quat_from_euler
from ground.offboard_config import load_offboard
from ground.peer_packet import STATUS_ENGAGED, STATUS_READY, PeerPacket
from ground.reference import CH_X, CH_YAW, CH_Z
from ground.runconfig import load_run_configs
from mavlink_bridge.autopilot import set_attitude_target

CFGS = load_run_configs("scenario1")
OCFG = load_offboard()
VEHICLE = CFGS.vehicle
HZ = 100.0
GAINS = replace(load_gains(), attitude_hz=HZ, position_hz=HZ)  # as ycable offboard: one loop per setpoint
DT = 1.0 / HZ
KZ = GAINS.channels["z"].kp / GAINS.channels["z"].kd
HOVER = OCFG.hover_thrust_for(VEHICLE)
MG = VEHICLE.mass_kg * VEHICLE.gravity_m_s2
# a 1e300 m jump overflows the monitor's distance to inf (rejected, as it should be): numpy warns
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")


def limits(meaning: str) -> SetpointLimits:
    o = OCFG
    return SetpointLimits(o.tilt_max_rad, o.thrust_min, o.thrust_max, HOVER, meaning, o.climb_rate_up_m_s,
                          o.climb_rate_down_m_s)  # fmt: skip


def peer_packet(sender: int) -> PeerPacket:
    p = PeerPacket(vehicle_id=sender, seq=0, t_s=0.0, status=STATUS_READY | STATUS_ENGAGED)
    p.xi[:] = (0.0, 0.0, 0.0 if sender == 1 else -1.0, -1.0)
    p.formation_size[:] = (1.0, 0.0, 0.0)
    return p


class FakePeer:
    """A PeerLink returning a fixed packet (or none, or a corrupt one); records what is published."""

    def __init__(self, packet: PeerPacket) -> None:
        self.good = packet
        self.bad = PeerPacket(vehicle_id=packet.vehicle_id)
        self.bad.copy_from(packet)
        self.bad.xi[1] = math.nan
        self.mode = "ok"
        self.published: list[tuple[int, int]] = []

    def publish(self, packet: PeerPacket) -> None:
        assert packet.is_valid(), "a flight stack published a packet its peer would reject"
        self.published.append((packet.seq, packet.status))

    def receive(self, seq: int) -> PeerPacket | None:
        return {"ok": self.good, "none": None, "nan": self.bad}[self.mode]


def flight_stack(vehicle_id: int) -> tuple[FlightStack, FakePeer, MissionClock | None]:
    peer = FakePeer(peer_packet(3 - vehicle_id))
    mission = MissionClock(Trajectory(CFGS.scenario.reference), CFGS.scenario.duration_s) if vehicle_id == 1 else None
    return FlightStack(vehicle_id, VEHICLE, GAINS, peer, mission), peer, mission


def monitor() -> TelemetryMonitor:
    o = OCFG
    return TelemetryMonitor(dict(o.stream_rates_hz), o.stale_timeout_s, o.rate_window_s, o.min_rate_fraction,
                            o.max_position_jump_m, o.max_bad_samples)  # fmt: skip


def meas_at(pos=(0.0, 0.0, -1.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0), t_s: float = 0.0) -> Measurements:
    m = Measurements(t_s=t_s)
    m.pos_ned_m[:] = pos
    m.vel_ned_m_s[:] = vel
    m.euler_rad[:] = euler
    return m


def setpoint_from(fs: FlightStack, lim: SetpointLimits, out: AttitudeSetpoint) -> AttitudeSetpoint:
    """VehicleController._send_setpoint's non-neutral branch."""
    climb = -(float(fs.xi_d_dot[3]) + KZ * (float(fs.xi_d[3]) - float(fs.xi[3])))
    return attitude_setpoint(float(fs.conv[0]), float(fs.conv[1]), float(fs.conv[2]), float(fs.xi_d[0]), climb,
                             VEHICLE.mass_kg, VEHICLE.gravity_m_s2, lim, out)  # fmt: skip


def assert_safe(sp: AttitudeSetpoint, lim: SetpointLimits) -> None:
    q = np.asarray(sp.q, dtype=float)
    assert np.all(np.isfinite(q)), sp
    assert float(np.linalg.norm(q)) == pytest.approx(1.0, abs=1e-9)
    assert math.isfinite(sp.thrust)
    lo, hi = (lim.thrust_min, lim.thrust_max) if lim.meaning == THRUST_PX4 else (0.0, 1.0)
    assert lo <= sp.thrust <= hi, sp
    w, x, y, z = q / np.linalg.norm(q)
    tilt_q = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))
    assert tilt_q <= lim.tilt_max_rad + 1e-9, sp
    tilt = math.acos(max(-1.0, min(1.0, math.cos(sp.roll_rad) * math.cos(sp.pitch_rad))))
    assert tilt <= lim.tilt_max_rad + 1e-9, sp
    set_attitude_target(0, 1, 1, tuple(sp.q), sp.thrust)  # never refuses what attitude_setpoint produced


# --- FlightStack.position_step / reset(keep_tick) -------------------------------------------------
def test_position_step_rejects_non_finite_and_leaves_state() -> None:
    fs, peer, _ = flight_stack(2)
    fs.reset(meas_at())
    assert fs.position_step(meas_at(t_s=0.01))
    snap = {n: np.copy(getattr(fs, n)) for n in ("conv", "u_xi", "ude_xi_int", "xi", "xi_dot", "xi_d", "lso")}
    tick, n_pub = fs.tick, len(peer.published)
    for bad in (meas_at(pos=(math.nan, 0, 0)), meas_at(euler=(0, math.inf, 0)), meas_at(t_s=math.nan)):
        assert not fs.position_step(bad)
    assert fs.nan_rejects == 3 and fs.tick == tick and len(peer.published) == n_pub
    for name, value in snap.items():
        np.testing.assert_array_equal(getattr(fs, name), value, err_msg=name)


def test_position_step_ticks_and_publishes_with_the_harness_status() -> None:
    fs, peer, _ = flight_stack(2)
    fs.reset(meas_at())
    assert peer.published == [(-1, 0)]
    fs.packet.status = STATUS_READY
    for k in range(3):
        assert fs.position_step(meas_at(t_s=k * DT))
    assert fs.tick == 3
    assert peer.published[1:] == [(0, STATUS_READY), (1, STATUS_READY), (2, STATUS_READY)]
    assert fs.ratio == 1 and fs.dt_pos_s == pytest.approx(DT)


def test_reset_keep_tick_restarts_estimators_not_the_sequence() -> None:
    fs, peer, _ = flight_stack(2)
    fs.reset(meas_at())
    for k in range(50):  # fly away from the reset state: UDE integrals, LSO, filters all move
        fs.position_step(meas_at(pos=(0.1 * k, 0.0, -1.0), vel=(1.0, 0.2, 0.0), t_s=k * DT))
    assert np.any(fs.ude_xi_int != 0.0) and fs.lso_ready
    n_pub = len(peer.published)
    m = meas_at(pos=(3.0, -1.0, -2.0), vel=(0.5, 0.0, 0.1), euler=(0.05, -0.05, 0.3), t_s=0.5)
    fs.reset(m, keep_tick=True)
    assert fs.tick == 50 and len(peer.published) == n_pub  # no tick -1 packet: the peer's sequence is unbroken
    np.testing.assert_array_equal(fs.ude_xi_int, 0.0)
    np.testing.assert_array_equal(fs.ude_xi_rate0, fs.xi_dot)
    np.testing.assert_array_equal(fs.f_hat_xi, 0.0)
    np.testing.assert_array_equal(fs.hold_xi, [0.3, 3.0, -1.0, -2.0])
    np.testing.assert_allclose(fs.conv, [MG, 0.05, -0.05])
    assert not fs.lso_ready and not fs.holding
    assert fs.position_step(meas_at(t_s=0.51))
    assert peer.published[-1][0] == 50
    fs.reset(m)  # a full reset starts the sequence again
    assert fs.tick == 0 and peer.published[-1][0] == -1


def test_reset_refuses_a_non_finite_measurement() -> None:
    fs, _, _ = flight_stack(2)
    with pytest.raises(ValueError):
        fs.reset(meas_at(vel=(math.nan, 0.0, 0.0)), keep_tick=True)


@pytest.mark.parametrize("meaning", [THRUST_PX4, THRUST_CLIMB_RATE])
def test_vehicle1_engaging_at_its_anchor_hovers(meaning: str) -> None:
    fs, peer, mission = flight_stack(1)
    assert mission is not None
    peer.mode = "none"
    pos = np.array([2.0, -3.0, -1.5])
    mission.anchor(pos)
    fs.reset(meas_at(pos=pos))
    assert fs.position_step(meas_at(pos=pos, t_s=0.0))
    np.testing.assert_allclose(fs.xi_d[CH_X + 1 : CH_Z + 2], pos, atol=1e-12)
    sp = setpoint_from(fs, limits(meaning), AttitudeSetpoint())
    assert not sp.fallback and not sp.tilt_limited and not sp.thrust_limited
    assert sp.thrust == pytest.approx(HOVER if meaning == THRUST_PX4 else 0.5, abs=1e-9)
    np.testing.assert_allclose(sp.q, [1.0, 0.0, 0.0, 0.0], atol=1e-9)
    # the mission starts: the reference's yaw and L_d are the scenario's, unshifted
    mission.start(0.0)
    ref = Trajectory(CFGS.scenario.reference).sample(15.0)
    assert fs.position_step(meas_at(pos=pos, t_s=15.0))
    assert fs.xi_d[0] == pytest.approx(ref[CH_YAW, 0])
    assert fs.xi_d[3] == pytest.approx(pos[2] + ref[CH_Z, 0] - Trajectory(CFGS.scenario.reference).sample(0.0)[CH_Z, 0])


def test_vehicle2_without_its_peer_holds_position() -> None:
    fs, peer, _ = flight_stack(2)
    fs.reset(meas_at(pos=(1.0, 1.0, -2.0)))
    peer.mode = "nan"  # an invalid packet is no packet
    assert fs.position_step(meas_at(pos=(1.0, 1.0, -2.0)))
    assert fs.holding and fs.peer_missing == 1
    np.testing.assert_array_equal(fs.xi_d, [0.0, 1.0, 1.0, -2.0])
    sp = setpoint_from(fs, limits(THRUST_PX4), AttitudeSetpoint())
    assert sp.thrust == pytest.approx(HOVER) and not sp.fallback


# --- the key property ---------------------------------------------------------------------------
@dataclass
class Truth:
    pos: np.ndarray
    vel: np.ndarray
    euler: np.ndarray
    rates: np.ndarray


SMALL = st.floats(-0.3, 0.3)
EXTREME = st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 1e12, -1e12])
GOOD = st.tuples(st.just("good"), st.tuples(SMALL, SMALL, SMALL), st.tuples(*[st.floats(-4.0, 4.0)] * 3),
                 st.tuples(st.floats(-0.7, 0.7), st.floats(-0.7, 0.7), st.floats(-4.0, 4.0)),
                 st.tuples(*[st.floats(-3.0, 3.0)] * 3))  # fmt: skip
EVENT = st.one_of(
    GOOD,
    GOOD,
    st.tuples(st.just("odometry"), st.tuples(SMALL, SMALL, SMALL), st.tuples(*[st.floats(-4.0, 4.0)] * 3)),
    st.tuples(st.just("corrupt"), st.sampled_from(["pos", "vel", "q", "rates"]), st.integers(0, 3), EXTREME),
    st.tuples(st.just("jump"), st.floats(1.5, 1e9), st.integers(1, 8)),
    st.tuples(st.just("bad_quaternion"), st.floats(0.0, 0.85)),
    st.tuples(st.just("gap"), st.floats(0.02, 3.0)),
    st.tuples(st.just("position_only"), st.integers(1, 40)),
    st.tuples(st.just("peer"), st.sampled_from(["ok", "none", "nan"])),
    st.tuples(st.just("engage")),
    st.tuples(st.just("start_mission")),
)


class Pipeline:
    """VehicleController.tick without sockets: telemetry in, supervisor-free, setpoint out every tick."""

    def __init__(self, vehicle_id: int, meaning: str) -> None:
        self.fs, self.peer, self.mission = flight_stack(vehicle_id)
        self.tel = monitor()
        self.lim = limits(meaning)
        self.meas = Measurements()
        self.sp = AttitudeSetpoint()
        self.have_meas = False
        self.started = False
        self.now = 0.0
        self.truth = Truth(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.zeros(3), np.zeros(3))
        self.setpoints = 0

    def send(self, pos, vel, q, rates) -> None:
        self.tel.on_position(self.now, self.now, pos, vel)
        self.tel.on_attitude(self.now, q, rates)

    def good(self, dpos, vel, euler, rates) -> None:
        self.truth.pos += dpos
        self.truth.vel[:], self.truth.euler[:], self.truth.rates[:] = vel, euler, rates
        self.send(tuple(self.truth.pos), tuple(self.truth.vel), quat_from_euler(*self.truth.euler), tuple(rates))

    def tick(self) -> None:
        ok, _ = self.tel.health(self.now)
        if ok:
            self.tel.fill(self.meas, self.now)
            self.have_meas = True
        for arr in (self.meas.pos_ned_m, self.meas.vel_ned_m_s, self.meas.euler_rad, self.meas.omega_b_rad_s):
            assert np.all(np.isfinite(arr)), "the monitor let a non-finite value through"
        if self.have_meas:
            if not self.started:
                if self.mission is not None:
                    self.mission.anchor(self.meas.pos_ned_m)
                self.fs.reset(self.meas)
                self.started = True
            self.fs.position_step(self.meas)
            sp = setpoint_from(self.fs, self.lim, self.sp)
        else:  # proof of life: level, hover (as _send_setpoint's neutral branch)
            sp = attitude_setpoint(MG, 0.0, 0.0, 0.0, 0.0, VEHICLE.mass_kg, VEHICLE.gravity_m_s2, self.lim, self.sp)
        assert_safe(sp, self.lim)
        self.setpoints += 1
        self.now += DT

    def run(self, event: tuple) -> None:
        kind = event[0]
        if kind == "good":
            self.good(*event[1:])
            self.tick()
        elif kind == "odometry":
            self.truth.pos += event[1]
            yaw = float(self.truth.euler[2])
            q = quat_from_euler(0.0, 0.0, yaw)
            frame, child = MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD
            self.tel.on_odometry(self.now, self.now, frame, child, tuple(self.truth.pos), q, event[2], (0.0, 0.0, 0.0))
            self.tick()
        elif kind == "corrupt":
            _, field_name, index, value = event
            pos, vel = list(self.truth.pos), list(self.truth.vel)
            q, rates = list(quat_from_euler(*self.truth.euler)), list(self.truth.rates)
            target = {"pos": pos, "vel": vel, "q": q, "rates": rates}[field_name]
            target[index % len(target)] = value
            self.send(tuple(pos), tuple(vel), tuple(q), tuple(rates))
            self.tick()
        elif kind == "jump":
            _, size, repeat = event
            self.truth.pos += (size, -0.5 * size, 0.25 * size)  # an estimator reset: the new place persists
            for _ in range(repeat):
                self.good(np.zeros(3), self.truth.vel.copy(), self.truth.euler.copy(), self.truth.rates.copy())
                self.tick()
        elif kind == "bad_quaternion":
            q = tuple(event[1] * c for c in quat_from_euler(*self.truth.euler))
            self.tel.on_position(self.now, self.now, tuple(self.truth.pos), tuple(self.truth.vel))
            self.tel.on_attitude(self.now, q, tuple(self.truth.rates))
            self.tick()
        elif kind == "gap":  # nothing arrives: the controller keeps ticking
            for _ in range(max(1, int(event[1] / DT)) if event[1] < 0.5 else 3):
                self.tick()
            self.now += event[1]
            self.tick()
        elif kind == "position_only":
            for _ in range(event[1]):
                self.tel.on_position(self.now, self.now, tuple(self.truth.pos), tuple(self.truth.vel))
                self.tick()
        elif kind == "peer":
            self.peer.mode = event[1]
        elif kind == "engage":
            if self.have_meas:
                if self.mission is not None:
                    self.mission.anchor(self.meas.pos_ned_m)
                self.fs.reset(self.meas, keep_tick=True)
        elif kind == "start_mission":
            if self.mission is not None:
                self.mission.start(self.now)
        else:  # pragma: no cover
            raise AssertionError(kind)


@given(
    vehicle_id=st.sampled_from([1, 2]),
    meaning=st.sampled_from([THRUST_PX4, THRUST_CLIMB_RATE]),
    events=st.lists(EVENT, min_size=1, max_size=60),
)
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_bad_telemetry_never_gives_a_nan_or_out_of_limit_setpoint(vehicle_id: int, meaning: str, events) -> None:
    pipe = Pipeline(vehicle_id, meaning)
    for _ in range(5):  # a healthy start, so the flight stack is running when the trouble begins
        pipe.good(np.zeros(3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        pipe.tick()
    for event in events:
        pipe.run(event)
    assert pipe.setpoints >= 5


def test_property_covers_the_fallback_and_the_limits() -> None:
    """The pipeline above does reach the interesting branches (not only clean hover setpoints)."""
    pipe = Pipeline(2, THRUST_PX4)
    for _ in range(5):
        pipe.good(np.zeros(3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        pipe.tick()
    # the estimator reset is the new baseline after max_bad samples, and flown once the glitch verdict
    # (latched for stale_timeout_s) has expired
    pipe.run(("jump", 1e300, 8 + int(pipe.tel.stale_timeout_s / DT)))
    assert pipe.tel.pos_ned_m[0] == pytest.approx(1e300)
    assert pipe.sp.tilt_limited or pipe.sp.thrust_limited or pipe.sp.fallback
    pipe2 = Pipeline(2, THRUST_PX4)
    pipe2.good(np.zeros(3), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    pipe2.tick()
    pipe2.run(("good", (0.0, 0.0, 0.0), (4.0, -4.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)))
    # 4 m/s against a hold: the law's tilt cone is active (command_conversion's, before the setpoint's own)
    assert pipe2.fs.conv_flags & laws.CONV_TILT_LIMITED
    assert ATTITUDE in pipe2.tel.requested_hz and POSITION in pipe2.tel.requested_hz


def test_a_channel_the_autopilot_closes_has_no_ude() -> None:
    """ArduPilot's climb-rate thrust: the vertical loop is the autopilot's, so the z UDE must not estimate
    (it would integrate the gap between our z command and what was flown) while x and y keep theirs."""
    masked, _, _ = flight_stack(2)
    plain, _, _ = flight_stack(2)
    masked.close_by_autopilot(3)
    meas = Measurements()
    meas.pos_ned_m[:] = (0.0, -1.0, -1.0)
    for fs in (masked, plain):
        fs.reset(meas)
    for k in range(200):  # the vehicle sinks and drifts east although nothing commands it
        meas.t_s = (k + 1) * DT
        meas.vel_ned_m_s[:] = (0.0, 0.05 * k * DT, 0.1 * k * DT)
        for fs in (masked, plain):
            assert fs.position_step(meas)
    assert masked.f_hat_xi[3] == 0.0 and abs(plain.f_hat_xi[3]) > 0.05
    assert masked.f_hat_xi[2] == pytest.approx(plain.f_hat_xi[2]) and abs(plain.f_hat_xi[2]) > 0.02
    np.testing.assert_allclose(masked.u_xi[3], masked.u_t[3] + masked.u_c[3])
