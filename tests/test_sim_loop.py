"""The in-process harness's compiled loop (ycable.harness.sim_loop) against its per-tick Python loop.

The per-tick loop (``Simulation.run(compiled=False)``) steps each FlightStack and the plant as the SITL
processes do and is the reference; the compiled loop must give the same run bit for bit, with every
feature of the harness: disturbances and their seeded draws across block boundaries, the payload
release, progress reports (and live gains applied from them), the follower's hold and its log lines.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from flightstack.peer import I_VEHICLE, InProcessPeerBus, slot_valid
from flightstack.telemetry_view import StackTelemetry
from ground.config import load_gains, load_vehicle
from ground.peer_packet import FRAME_GPS, FRAME_MOCAP, PeerPacket
from ground.scenario import load_scenario
from ycable.harness.sim import Simulation

VEHICLE = load_vehicle()
GAINS = load_gains()
# every disturbance at once (configs/campaigns/combined.toml's levels), the link lossy enough that vehicle 2
# holds now and then; 20 s is past the first block of wind, noise and loss draws (4096 ticks each)
DISTURBED = {
    "wind.speed_m_s": 3.0,
    "wind.from_deg": 45.0,
    "wind.w20_m_s": 8.0,
    "mismatch.payload_mass": 1.5,
    "mismatch.vehicle_mass": 1.05,
    "mismatch.vehicle2.thrust_coeff": 0.95,
    "measurement.corr_s": 0.45,
    "measurement.delay_s": 0.008,
    "measurement.actuation_delay_s": 0.004,
    "measurement.pos_noise_m": 0.005,
    "measurement.vel_noise_m_s": 0.02,
    "measurement.att_noise_rad": 0.002,
    "measurement.pos_bias_sigma_m": 0.005,
    "link.loss": 0.2,
    "link.delay_s": 0.008,
    "seed": 7,
}


def _both(scenario_name: str, disturb: dict | None, duration_s: float, **changes: object) -> list[dict]:
    """The compiled and the per-tick run of one case: result, progress reports, log lines, final state."""
    out = []
    for compiled in (True, False):
        sc = replace(load_scenario(scenario_name, disturb).with_duration(duration_s), **changes)
        sim = Simulation(sc, VEHICLE, GAINS)
        reports: list[float] = []

        def progress(share: float, sim: Simulation = sim, reports: list[float] = reports) -> None:
            reports.append(share)
            if len(reports) == 40:  # a live gain change mid-run (bumpless), between two compiled chunks
                for fs in sim.stacks:
                    fs.apply_gains(GAINS.with_epsilon(2.0))

        handler = _Lines()
        logging.getLogger("flightstack").addHandler(handler)
        try:
            res = sim.run(progress, compiled=compiled)
        finally:
            logging.getLogger("flightstack").removeHandler(handler)
        out.append({"result": res, "reports": reports, "log": handler.lines, "sim": sim})
    return out


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def _assert_same_run(compiled: dict, per_tick: dict) -> None:
    a, b = compiled["result"], per_tick["result"]
    assert a.data.shape == b.data.shape
    np.testing.assert_array_equal(a.data, b.data)  # bit for bit (NaN where both are NaN)
    for key, value in b.summary.items():
        if "wall" not in key and key != "real_time_factor":
            assert a.summary[key] == value or (value != value and a.summary[key] != a.summary[key]), key
    assert compiled["reports"] == per_tick["reports"]
    assert compiled["log"] == per_tick["log"]
    sa, sb = compiled["sim"], per_tick["sim"]
    np.testing.assert_array_equal(sa.plant.y, sb.plant.y)
    for name in ("ticks", "t_s", "min_tension_n", "slack_events", "slack_time_s"):
        assert getattr(sa.plant, name) == getattr(sb.plant, name), name
    assert sa.bus.lost == sb.bus.lost
    for fa, fb in zip(sa.stacks, sb.stacks, strict=True):
        ta, tb = StackTelemetry(fa), StackTelemetry(fb)  # what a ground station reads of each stack
        assert ta.ude_estimates() == tb.ude_estimates()
        assert ta.position_target() == tb.position_target()
        assert ta.attitude_target() == tb.attitude_target()
        assert ta.peer_state() == tb.peer_state()
        assert (fa.tick, fa.nan_rejects, fa.limits) == (fb.tick, fb.nan_rejects, fb.limits)
        np.testing.assert_array_equal(fa.ude_xi_int, fb.ude_xi_int)
        np.testing.assert_array_equal(fa.lso, fb.lso)


def test_the_compiled_loop_flies_the_nominal_scenario4_bit_for_bit() -> None:
    compiled, per_tick = _both("scenario4", None, 6.0)
    _assert_same_run(compiled, per_tick)
    assert len(per_tick["reports"]) > 40 and not per_tick["log"]


def test_the_compiled_loop_flies_every_disturbance_and_the_release_bit_for_bit() -> None:
    compiled, per_tick = _both("scenario4", DISTURBED, 20.0, release_s=17.0)
    _assert_same_run(compiled, per_tick)
    res = per_tick["result"]
    assert res.summary["peer_packets_missing"] > 0 and per_tick["sim"].bus.lost[1] > 0
    assert any("holding position" in line for line in per_tick["log"])  # vehicle 2 held, and it was logged
    assert per_tick["sim"].plant.released


@pytest.mark.parametrize("scenario", ["scenario1", "scenario2"])
def test_the_compiled_loop_flies_the_moving_scenarios_bit_for_bit(scenario: str) -> None:
    compiled, per_tick = _both(scenario, None, 8.0)
    _assert_same_run(compiled, per_tick)


def test_the_compiled_loop_stops_at_the_same_plant_fault_with_the_same_limit_counts() -> None:
    """Rotors at a fifth of the thrust vehicle.toml promises: the limits shape every command until the payload
    reaches the line between the falling vehicles and the plant leaves the model's domain."""
    compiled, per_tick = _both("scenario4", {"mismatch.thrust_coeff": 0.2}, 10.0)
    _assert_same_run(compiled, per_tick)
    summary = per_tick["result"].summary
    assert summary["plant_fault"] is not None and "payload reached the line" in summary["plant_fault"]
    assert summary["limit_ticks"]["thrust"] > 0


def test_the_compiled_validity_rule_is_is_valid() -> None:
    """The compiled loop checks a peer packet with flightstack.peer.slot_valid, the SITL and offboard paths
    with PeerPacket.is_valid: on random packets, most of them broken in one way (a NaN or inf anywhere, an
    unknown sender or frame kind, a negative accuracy, a GPS origin off the globe), both say the same."""
    rng = np.random.default_rng(14)
    bus = InProcessPeerBus()
    outcomes = set()
    for n in range(3000):
        p = PeerPacket(vehicle_id=int(rng.choice([1, 2, 2, 0, 3])), seq=n, t_s=float(rng.uniform(0, 100)))
        for arr in (p.xi, p.xi_dot, p.u_t, p.formation_size):
            arr[:] = rng.normal(size=arr.size)
        p.frame_kind = int(rng.choice([0, FRAME_MOCAP, FRAME_GPS, FRAME_GPS, 7]))
        p.frame_origin[:] = (rng.uniform(-120, 120), rng.uniform(-200, 200), rng.uniform(0, 500))
        p.frame_accuracy_m[:] = rng.uniform(-0.1, 2.0, size=2)
        if rng.random() < 0.3:  # one non-finite number somewhere
            arrays = [p.xi, p.xi_dot, p.u_t, p.formation_size, p.frame_origin, p.frame_accuracy_m]
            target = arrays[int(rng.integers(len(arrays)))]
            target[int(rng.integers(target.size))] = rng.choice([np.nan, np.inf, -np.inf])
        elif rng.random() < 0.05:
            p.t_s = float(rng.choice([np.nan, np.inf]))
        bus._publish(p)  # the bus's own path into its slot arrays (an unknown sender is not stored)
        if p.vehicle_id not in (1, 2):
            continue
        j = p.seq % bus.slots_f.shape[1]
        compiled = bool(slot_valid(bus.slots_f[p.vehicle_id - 1, j], bus.slots_i[p.vehicle_id - 1, j]))
        assert compiled == p.is_valid(), p
        outcomes.add(compiled)
        slot_i = bus.slots_i[p.vehicle_id - 1, j].copy()
        slot_i[I_VEHICLE] = 0  # a slot claiming an unknown sender: never valid
        assert not slot_valid(bus.slots_f[p.vehicle_id - 1, j], slot_i)
    assert outcomes == {True, False}
