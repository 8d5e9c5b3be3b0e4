"""Tests of :class:`flightstack.mission_clock.MissionClock`: anchoring, live start, end of mission."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.mission_clock import MissionClock
from flightstack.trajectory import Trajectory
from ground.reference import CH_L, CH_X, CH_YAW, CH_Z
from ground.scenario import load_scenario

SCENARIO = load_scenario("scenario1")
DURATION_S = SCENARIO.duration_s  # 80 s


def clock() -> tuple[MissionClock, Trajectory]:
    # a separate Trajectory for the expected values: both reuse their own output buffers
    return MissionClock(Trajectory(SCENARIO.reference), DURATION_S), Trajectory(SCENARIO.reference)


def ref(traj: Trajectory, t: float) -> np.ndarray:
    return traj.sample(t).copy()


def test_unanchored_and_unstarted_holds_the_start() -> None:
    mc, traj = clock()
    assert not mc.started
    for t in (0.0, 5.0, 15.0, 1e4):
        assert mc.mission_time(t) == 0.0
        np.testing.assert_array_equal(mc.sample(t), ref(traj, 0.0))
    assert not mc.finished(1e4)


def test_anchor_shifts_position_only() -> None:
    mc, traj = clock()
    pos = np.array([3.0, -4.0, -2.5])
    mc.anchor(pos)
    start = ref(traj, 0.0)
    np.testing.assert_allclose(mc.offset_ned_m, pos - start[CH_X : CH_Z + 1, 0])
    out = mc.sample(0.0)
    np.testing.assert_allclose(out[CH_X : CH_Z + 1, 0], pos, atol=1e-12)  # the reference starts where the vehicle is
    np.testing.assert_array_equal(out[CH_X : CH_Z + 1, 1:], start[CH_X : CH_Z + 1, 1:])  # rates untouched
    np.testing.assert_array_equal(out[CH_YAW], start[CH_YAW])
    np.testing.assert_array_equal(out[CH_L], start[CH_L])


def test_started_sample_is_reference_plus_offset() -> None:
    mc, traj = clock()
    pos = np.array([0.5, 0.25, -1.2])
    mc.anchor(pos)
    offset = pos - ref(traj, 0.0)[CH_X : CH_Z + 1, 0]
    mc.start(100.0)
    assert mc.started and mc.t0_s == 100.0
    for tau in (0.0, 11.0, 15.0, 45.0, 70.0):
        expected = ref(traj, tau)
        expected[CH_X : CH_Z + 1, 0] += offset
        np.testing.assert_allclose(mc.sample(100.0 + tau), expected, atol=1e-12)
    # scenario1 climbs 3 m over 10-20 s: relative to the anchor, whatever the anchor
    assert mc.sample(125.0)[CH_Z, 0] == pytest.approx(pos[2] - 3.0)
    assert mc.sample(90.0)[CH_Z, 0] == pytest.approx(pos[2])  # before t0: mission time 0


def test_mission_time_held_at_zero_before_start_and_clamped() -> None:
    mc, _ = clock()
    assert mc.mission_time(50.0) == 0.0
    mc.start(20.0)
    assert mc.mission_time(20.0) == 0.0
    assert mc.mission_time(10.0) == 0.0  # never negative
    assert mc.mission_time(32.5) == pytest.approx(12.5)


def test_anchor_ignored_after_start() -> None:
    mc, _ = clock()
    mc.anchor(np.array([1.0, 1.0, -1.0]))
    mc.start(0.0)
    before = mc.offset_ned_m.copy()
    mc.anchor(np.array([50.0, 50.0, -50.0]))
    np.testing.assert_array_equal(mc.offset_ned_m, before)


def test_reanchoring_before_start_replaces_the_offset() -> None:
    mc, traj = clock()
    mc.anchor(np.array([1.0, 1.0, -1.0]))
    mc.anchor(np.array([2.0, 0.0, -3.0]))
    np.testing.assert_allclose(mc.sample(0.0)[CH_X : CH_Z + 1, 0], [2.0, 0.0, -3.0])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_start_ignores_non_finite_time(bad: float) -> None:
    mc, _ = clock()
    mc.start(bad)
    assert not mc.started and mc.mission_time(10.0) == 0.0


def test_start_only_once() -> None:
    mc, _ = clock()
    mc.start(5.0)
    mc.start(50.0)
    assert mc.t0_s == 5.0


def test_finished_after_duration() -> None:
    mc, _ = clock()
    assert not mc.finished(DURATION_S + 1.0)  # not started: never finished
    mc.start(10.0)
    assert not mc.finished(10.0)
    assert not mc.finished(10.0 + DURATION_S - 1e-6)
    assert mc.finished(10.0 + DURATION_S)
    assert mc.finished(10.0 + DURATION_S + 100.0)
