"""Tests of :class:`flightstack.vehicle.FlightStack` with an in-process peer bus, in closed loop with the plant."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from flightstack import laws
from flightstack.peer import InProcessPeerBus, PeerLink
from flightstack.trajectory import Trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import Gains, load_gains, load_vehicle
from ground.peer_packet import PeerPacket
from ground.reference import CH_X, CH_Y, CH_YAW, CH_Z
from ground.scenario import load_scenario
from sim_plant.plant import Plant

VEHICLE = load_vehicle()
GAINS = load_gains()
SCENARIO = load_scenario("scenario4")
RATIO = int(round(GAINS.attitude_hz / GAINS.position_hz))
STATE_ATTRS = (
    "ude_xi_int",
    "ude_xi_rate0",
    "ude_eta_int",
    "ude_eta_rate0",
    "cmd_filter",
    "lso",
    "hold_xi",
    "xi",
    "xi_dot",
    "f_hat_xi",
    "f_hat_eta",
    "u_t",
    "u_c",
    "u_xi",
    "conv",
    "eta_ref",
    "motors",
    "formation_size",
)


def _snapshot(fs: FlightStack) -> dict[str, object]:
    snap: dict[str, object] = {name: np.copy(getattr(fs, name)) for name in STATE_ATTRS}
    snap["scalars"] = (fs.holding, fs.lso_ready, fs.peer_missing)
    return snap


def _assert_same_state(fs: FlightStack, snap: dict[str, object]) -> None:
    for name in STATE_ATTRS:
        np.testing.assert_array_equal(getattr(fs, name), snap[name], err_msg=name)
    assert (fs.holding, fs.lso_ready, fs.peer_missing) == snap["scalars"]


class Rig:
    """Plant + two flight stacks + in-process bus, stepped as ycable.harness.sim.Simulation does."""

    def __init__(
        self,
        gains: Gains = GAINS,
        ude_enabled: bool = True,
        wrap_links: Callable[[list[PeerLink]], list[PeerLink]] | None = None,
    ) -> None:
        self.plant = Plant(VEHICLE, SCENARIO.pos1_ned_m, SCENARIO.pos2_ned_m, SCENARIO.plant_rate_hz)
        self.substeps = int(round(SCENARIO.plant_rate_hz / gains.attitude_hz))
        self.bus = InProcessPeerBus()
        links: list[PeerLink] = [self.bus.link(1), self.bus.link(2)]
        if wrap_links is not None:
            links = wrap_links(links)
        self.stacks = [
            FlightStack(1, VEHICLE, gains, links[0], Trajectory(SCENARIO.reference), ude_enabled),
            FlightStack(2, VEHICLE, gains, links[1], None, ude_enabled),
        ]
        self.meas = [Measurements(), Measurements()]
        for i, fs in enumerate(self.stacks):
            fs.reset(self.measure(i))

    def measure(self, i: int) -> Measurements:
        m = self.meas[i]
        m.t_s = self.plant.t_s
        self.plant.read_vehicle(i, m.pos_ned_m, m.vel_ned_m_s, m.euler_rad, m.omega_b_rad_s)
        return m

    def tick(self, order: tuple[int, ...] = (0, 1), override: dict[int, Measurements] | None = None) -> np.ndarray:
        """One attitude tick; returns a copy of both vehicles' motor commands."""
        out = np.empty((2, 4))
        for i in order:
            meas = override[i] if override and i in override else self.measure(i)
            out[i] = self.stacks[i].step(meas)
            self.plant.set_motor_commands(i, out[i])
        self.plant.step(self.substeps)
        return out

    def run(self, n: int, order: tuple[int, ...] = (0, 1)) -> np.ndarray:
        return np.array([self.tick(order) for _ in range(n)])


def _copy_meas(m: Measurements) -> Measurements:
    return Measurements(m.t_s, m.pos_ned_m.copy(), m.vel_ned_m_s.copy(), m.euler_rad.copy(), m.omega_b_rad_s.copy())


def _synthetic(m: Measurements, vehicle_index: int, n: int, dt: float) -> Measurements:
    """A made-up, fast-changing state of each vehicle at attitude tick n (no plant: inputs independent of outputs)."""
    t = n * dt
    s = 1.0 + vehicle_index
    m.t_s = t
    m.pos_ned_m[:] = [0.2 * math.sin(2 * s * t), -vehicle_index + 0.3 * t, -1.0 - 0.1 * math.sin(3 * s * t)]
    m.vel_ned_m_s[:] = [0.4 * s * math.cos(2 * s * t), 0.3, -0.3 * s * math.cos(3 * s * t)]
    m.euler_rad[:] = [0.02 * math.sin(5 * s * t), -0.03 * math.cos(4 * t), 0.3 * math.sin(s * t)]
    m.omega_b_rad_s[:] = [0.1 * math.cos(5 * t), 0.12 * math.sin(4 * s * t), 0.3 * s * math.cos(s * t)]
    return m


# ----------------------------------------------------------------------------------------------
# (a) delivery rule


@pytest.mark.parametrize("order", [(0, 1), (1, 0)])
def test_each_vehicle_uses_peer_packet_of_previous_position_tick(order: tuple[int, int]) -> None:
    """At position tick k vehicle 2's local reference (34) uses vehicle 1's xi of tick k-1, and (46) vehicle 2's."""
    bus = InProcessPeerBus()
    v1 = FlightStack(1, VEHICLE, GAINS, bus.link(1), Trajectory(SCENARIO.reference))
    v2 = FlightStack(2, VEHICLE, GAINS, bus.link(2))
    stacks = (v1, v2)
    meas = [Measurements(), Measurements()]
    dt = 1.0 / GAINS.attitude_hz
    for i, fs in enumerate(stacks):
        fs.reset(_synthetic(meas[i], i, 0, dt))
    prev = {i: (stacks[i].xi.copy(), stacks[i].xi_dot.copy()) for i in range(2)}  # the tick -1 packets
    u_c_expected = np.zeros(4)
    for n in range(12 * RATIO):
        for i in order:
            stacks[i].step(_synthetic(meas[i], i, n, dt))
        if n % RATIO:
            continue
        assert not v2.holding and v1.peer_missing == 0 and v2.peer_missing == 0
        xi1_prev, xi1_dot_prev = prev[0]
        if n > 0:  # tick 0 uses the reset packet (tick -1), which is the same state
            assert not np.array_equal(xi1_prev, v1.xi), "the synthetic state must change from tick to tick"
        np.testing.assert_array_equal(v2.xi_d, xi1_prev + v2.offset[0])
        np.testing.assert_array_equal(v2.xi_d_dot, xi1_dot_prev + v2.offset[1])
        xi2_prev, xi2_dot_prev = prev[1]
        laws.cooperative_term(
            xi2_prev, xi2_dot_prev, v1.xi, v1.xi_dot, v1.offset, -1.0, v1.alpha, v1.beta, u_c_expected
        )
        np.testing.assert_array_equal(v1.u_c, u_c_expected)
        prev = {i: (stacks[i].xi.copy(), stacks[i].xi_dot.copy()) for i in range(2)}


def test_stepping_order_does_not_change_motor_commands() -> None:
    """Stepping v1 then v2 or v2 then v1 gives bit-identical motor commands over 50 ticks (closed loop)."""
    forward = Rig().run(50, order=(0, 1))
    backward = Rig().run(50, order=(1, 0))
    assert np.all(np.isfinite(forward))
    np.testing.assert_array_equal(forward, backward)


def test_stepping_order_does_not_change_motor_commands_synthetic() -> None:
    """Order independence with fast-changing synthetic measurements, where a k vs k-1 mix-up would show."""

    def run(order: tuple[int, int]) -> np.ndarray:
        bus = InProcessPeerBus()
        stacks = (
            FlightStack(1, VEHICLE, GAINS, bus.link(1), Trajectory(SCENARIO.reference)),
            FlightStack(2, VEHICLE, GAINS, bus.link(2)),
        )
        meas = [Measurements(), Measurements()]
        dt = 1.0 / GAINS.attitude_hz
        for i, fs in enumerate(stacks):
            fs.reset(_synthetic(meas[i], i, 0, dt))
        out = np.empty((50, 2, 4))
        for n in range(50):
            for i in order:
                out[n, i] = stacks[i].step(_synthetic(meas[i], i, n, dt))
        return out

    np.testing.assert_array_equal(run((0, 1)), run((1, 0)))


# ----------------------------------------------------------------------------------------------
# (b) non-finite measurements


@pytest.mark.parametrize("field", ["t_s", "pos_ned_m", "vel_ned_m_s", "euler_rad", "omega_b_rad_s"])
@pytest.mark.parametrize("vehicle_index", [0, 1])
@pytest.mark.parametrize("warmup", [20, 21])  # the bad sample on a position tick and between position ticks
def test_nan_measurement_is_rejected_without_touching_state(field: str, vehicle_index: int, warmup: int) -> None:
    """A NaN in any field: last motors held, nan_rejects + 1, state unchanged; later good samples fly on."""
    rig = Rig()
    rig.run(warmup)
    fs = rig.stacks[vehicle_index]
    snap = _snapshot(fs)
    rejects = fs.nan_rejects
    bad = _copy_meas(rig.measure(vehicle_index))
    if field == "t_s":
        bad.t_s = math.nan
    else:
        getattr(bad, field)[1] = math.nan
    motors = rig.tick(override={vehicle_index: bad})
    np.testing.assert_array_equal(motors[vehicle_index], snap["motors"])
    assert fs.nan_rejects == rejects + 1
    _assert_same_state(fs, snap)
    for _ in range(30):
        motors = rig.tick()
        assert np.all(np.isfinite(motors)) and np.all((motors >= 0) & (motors <= 1))
    assert fs.nan_rejects == rejects + 1
    for name in ("ude_xi_int", "ude_eta_int", "f_hat_xi", "f_hat_eta", "u_xi", "conv", "cmd_filter"):
        assert np.all(np.isfinite(getattr(fs, name))), name


def test_reset_refuses_non_finite_measurement() -> None:
    """reset() cannot start from a NaN state."""
    bus = InProcessPeerBus()
    fs = FlightStack(2, VEHICLE, GAINS, bus.link(2))
    m = Measurements()
    m.pos_ned_m[0] = math.nan
    with pytest.raises(ValueError):
        fs.reset(m)


# ----------------------------------------------------------------------------------------------
# (c) corrupted peer packets


class CorruptingLink:
    """Wraps vehicle 1's end of the bus; when armed its packets arrive with NaN in xi (a corrupted transport)."""

    def __init__(self, inner: PeerLink) -> None:
        self.inner = inner
        self.armed = False
        self.buf = PeerPacket()

    def publish(self, packet: PeerPacket) -> None:
        if not self.armed:
            self.inner.publish(packet)
            return
        self.buf.copy_from(packet)
        self.buf.xi[1] = math.nan
        self.inner.publish(self.buf)

    def receive(self, seq: int) -> PeerPacket | None:
        return self.inner.receive(seq)


def test_corrupted_peer_packet_is_never_used_and_vehicle2_holds() -> None:
    """NaN in vehicle 1's xi: vehicle 2 holds its position (holding), stays finite, and resumes afterwards."""
    corrupting: list[CorruptingLink] = []

    def wrap(links: list[PeerLink]) -> list[PeerLink]:
        corrupting.append(CorruptingLink(links[0]))
        return [corrupting[0], links[1]]

    rig = Rig(wrap_links=wrap)
    v2 = rig.stacks[1]
    rig.run(4 * RATIO)
    assert not v2.holding and v2.peer_missing == 0
    corrupting[0].armed = True
    hold_at = None
    for n in range(20 * RATIO):
        motors = rig.tick()
        assert np.all(np.isfinite(motors)) and np.all((motors >= 0) & (motors <= 1))
        for name in ("u_t", "u_c", "xi_d", "xi_d_dot", "offset", "lso", "ude_xi_int", "f_hat_xi", "u_xi", "conv"):
            assert np.all(np.isfinite(getattr(v2, name))), name
        if n >= RATIO:  # vehicle 2 has seen a corrupted packet of the previous position tick
            assert v2.holding
            if hold_at is None:
                hold_at = v2.hold_xi.copy()
            np.testing.assert_array_equal(v2.hold_xi, hold_at)
            np.testing.assert_array_equal(v2.xi_d, hold_at)
    assert v2.peer_missing == 20 - 1  # every position tick after the first corrupted publication
    corrupting[0].armed = False
    rig.run(3 * RATIO)
    assert not v2.holding
    assert np.all(np.isfinite(rig.tick()))


def test_vehicle1_ignores_corrupted_packet_from_vehicle2() -> None:
    """NaN in vehicle 2's xi: vehicle 1 drops the cooperative term (u_c = 0) and stays finite."""
    corrupting: list[CorruptingLink] = []

    def wrap(links: list[PeerLink]) -> list[PeerLink]:
        corrupting.append(CorruptingLink(links[1]))
        return [links[0], corrupting[0]]

    rig = Rig(wrap_links=wrap)
    v1 = rig.stacks[0]
    rig.run(4 * RATIO)
    corrupting[0].armed = True
    for n in range(10 * RATIO):
        motors = rig.tick()
        assert np.all(np.isfinite(motors))
        if n >= RATIO:
            np.testing.assert_array_equal(v1.u_c, 0.0)
        assert np.all(np.isfinite(v1.ude_xi_int)) and np.all(np.isfinite(v1.f_hat_xi))
    assert v1.peer_missing == 10 - 1


@pytest.mark.parametrize("field", ["xi", "xi_dot", "u_t", "formation_size"])
def test_peer_packet_validity(field: str) -> None:
    """PeerPacket.is_valid rejects NaN/inf in any array, a NaN time and an unknown sender."""
    p = PeerPacket(vehicle_id=1, seq=3, t_s=0.1)
    assert p.is_valid()
    getattr(p, field)[0] = math.inf
    assert not p.is_valid()
    assert not PeerPacket(vehicle_id=1, t_s=math.nan).is_valid()
    assert not PeerPacket(vehicle_id=3).is_valid()


def test_bus_keeps_last_two_packets_by_sequence() -> None:
    """The bus returns the peer's packet of exactly the asked tick, for the last two ticks only."""
    bus = InProcessPeerBus()
    link1, link2 = bus.link(1), bus.link(2)
    p = PeerPacket(vehicle_id=1)
    for seq in range(-1, 4):
        p.seq = seq
        p.xi[1] = float(seq)
        link1.publish(p)
    assert link2.receive(1) is None
    assert link2.receive(2).xi[1] == 2.0 and link2.receive(3).xi[1] == 3.0
    assert link2.receive(4) is None
    assert link1.receive(3) is None  # vehicle 2 has published nothing


# ----------------------------------------------------------------------------------------------
# (d) who gets the trajectory


def test_vehicle2_refuses_trajectory_and_vehicle1_requires_one() -> None:
    """Figure 4: only vehicle 1 has the global reference; bad vehicle ids are refused."""
    bus = InProcessPeerBus()
    traj = Trajectory(SCENARIO.reference)
    with pytest.raises(ValueError):
        FlightStack(2, VEHICLE, GAINS, bus.link(2), traj)
    with pytest.raises(ValueError):
        FlightStack(1, VEHICLE, GAINS, bus.link(1), None)
    with pytest.raises(ValueError):
        FlightStack(3, VEHICLE, GAINS, bus.link(1), traj)


# ----------------------------------------------------------------------------------------------
# (e) UDE off


def test_ude_off_keeps_estimates_exactly_zero() -> None:
    """With the UDE disabled f_hat_xi and f_hat_eta are exactly 0 every tick; with it on they are not."""
    rig = Rig(ude_enabled=False)
    for _ in range(100):
        assert np.all(np.isfinite(rig.tick()))
        for fs in rig.stacks:
            assert np.all(fs.f_hat_xi == 0.0) and np.all(fs.f_hat_eta == 0.0)
    on = Rig(ude_enabled=True)
    on.run(100)
    assert np.any(on.stacks[0].f_hat_xi != 0.0)


# ----------------------------------------------------------------------------------------------
# (f) live gain change


@pytest.mark.parametrize("epsilon", [0.5, 5.0])
def test_apply_gains_new_epsilon_is_bumpless(epsilon: float) -> None:
    """A live epsilon change keeps f_hat, and T f_hat then moves by the same increment as without the change."""
    warmup = 60 * RATIO  # the next tick is a position tick
    same, changed = Rig(), Rig()
    same.run(warmup)
    last = changed.run(warmup)[-1]
    new_gains = GAINS.with_epsilon(epsilon)
    before = [(fs.f_hat_xi.copy(), fs.f_hat_eta.copy(), fs.t_xi.copy(), fs.t_eta.copy()) for fs in changed.stacks]
    for fs in changed.stacks:
        fs.apply_gains(new_gains)
    for fs, (f_xi, f_eta, t_xi, _) in zip(changed.stacks, before, strict=True):
        np.testing.assert_allclose(fs.f_hat_xi, f_xi, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fs.f_hat_eta, f_eta, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fs.t_xi, epsilon / GAINS.epsilon * t_xi)
    m_same, m_changed = same.tick(), changed.tick()
    np.testing.assert_allclose(m_changed, m_same, rtol=0, atol=1e-3)
    np.testing.assert_allclose(m_changed, last, rtol=0, atol=1e-2)
    # (54): T f_hat = xi' - xi'(0) - int(u_t + u_c): its one-tick increment does not depend on T
    for fs_same, fs_chg, (f_xi, f_eta, t_xi, t_eta) in zip(same.stacks, changed.stacks, before, strict=True):
        np.testing.assert_allclose(fs_chg.t_xi * (fs_chg.f_hat_xi - f_xi), t_xi * (fs_same.f_hat_xi - f_xi), atol=1e-12)
        np.testing.assert_allclose(
            fs_chg.t_eta * (fs_chg.f_hat_eta - f_eta), t_eta * (fs_same.f_hat_eta - f_eta), atol=1e-12
        )


def test_apply_gains_without_rescaling_would_jump() -> None:
    """Control for the bumpless test: keeping the old UDE integrals with the new T moves the motors by > 1e-3."""
    warmup = 60 * RATIO
    same, naive = Rig(), Rig()
    same.run(warmup)
    naive.run(warmup)
    for fs in naive.stacks:
        xi_int, eta_int = fs.ude_xi_int.copy(), fs.ude_eta_int.copy()
        fs.apply_gains(GAINS.with_epsilon(0.5))
        fs.ude_xi_int[:], fs.ude_eta_int[:] = xi_int, eta_int  # what a non-bumpless change would do
    assert np.max(np.abs(naive.tick() - same.tick())) > 1e-3


@pytest.mark.parametrize("hz", [49.0, 93.0, 98.0, 99.0, 103.0])
def test_every_rate_the_config_accepts_constructs_and_takes_live_gains(hz: float) -> None:
    """Issue 13: ``apply_gains`` compared ``1 / (1 / hz)`` with ``hz`` by ``!=``; for these rates the round trip
    is not exact in binary floating point, so a rate the config check accepts failed at construction."""
    from dataclasses import replace

    gains = replace(GAINS, attitude_hz=hz, position_hz=hz)
    fs = FlightStack(1, VEHICLE, gains, InProcessPeerBus().link(1), Trajectory(SCENARIO.reference))
    fs.apply_gains(replace(gains, epsilon=2.0 * gains.epsilon))  # live: same rates, new epsilon
    with pytest.raises(ValueError, match="loop rates cannot change"):
        fs.apply_gains(replace(gains, attitude_hz=2 * hz, position_hz=2 * hz))


def test_the_stack_counts_the_ticks_its_limits_shape_the_command() -> None:
    """Issue 13: no clamp was counted. A vehicle 4 m from its reference asks for more tilt than the limit;
    the attitude loop then asks for more torque than the rotors give: both are counted, per tick; the
    nominal scenarios count none (tests/test_scenarios.py)."""
    bus = InProcessPeerBus()
    fs = FlightStack(1, VEHICLE, GAINS, bus.link(1), Trajectory(SCENARIO.reference))
    ref0 = Trajectory(SCENARIO.reference).sample(0.0)
    meas = Measurements()
    meas.pos_ned_m[:] = (ref0[CH_X, 0] + 4.0, ref0[CH_Y, 0], ref0[CH_Z, 0])  # 4 m north of the reference
    meas.euler_rad[2] = ref0[CH_YAW, 0]
    for k in range(RATIO):
        meas.t_s = k / GAINS.attitude_hz
        fs.step(meas)
    lim = fs.limits.as_dict()
    assert lim["tilt"] == 1  # one position tick, limited
    assert lim["roll_pitch"] + lim["collective"] >= 1  # a 35 deg attitude step saturates the rotors at once
    assert math.acos(math.cos(fs.conv[1]) * math.cos(fs.conv[2])) == pytest.approx(GAINS.max_tilt_rad, abs=1e-9)
    both = fs.limits.add(fs.limits).as_dict()
    assert both == {k: 2 * v for k, v in lim.items()}
