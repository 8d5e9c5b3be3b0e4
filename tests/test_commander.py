"""Vehicle 1's commander: commanded hold, take-off, land and formation changes stay C2-smooth and limited."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.commander import Commander, CommandLimits, Mode, Quintic
from flightstack.trajectory import Trajectory
from ground.reference import CH_L, CH_X, CH_YAW, CH_Z
from ground.scenario import load_scenario

DT = 0.004


def run(cmd: Commander, t0: float, t1: float) -> np.ndarray:
    ts = np.arange(t0, t1, DT)
    return np.array([cmd.sample(t).copy() for t in ts])


def test_quintic_meets_its_boundary_conditions() -> None:
    q = Quintic(1.0, 2.0, 0.3, -0.1, 5.0, 4.0)
    assert q.eval(1.0) == pytest.approx((2.0, 0.3, -0.1))
    assert q.eval(5.0) == pytest.approx((5.0, 0.0, 0.0), abs=1e-9)
    p, v, a = q.eval(3.0)
    h = 1e-5
    assert v == pytest.approx((q.eval(3.0 + h)[0] - q.eval(3.0 - h)[0]) / (2 * h), rel=1e-6)
    assert a == pytest.approx((q.eval(3.0 + h)[1] - q.eval(3.0 - h)[1]) / (2 * h), rel=1e-6)


def test_formation_size_command_respects_rate_and_acceleration_limits() -> None:
    lim = CommandLimits()
    cmd = Commander(Trajectory(load_scenario("scenario4").reference), lim)
    run(cmd, 0.0, 1.0)
    ok, _ = cmd.set_formation_size(1.0, 0.6)
    assert ok
    hist = run(cmd, 1.0, 30.0)
    assert hist[-1, CH_L, 0] == pytest.approx(0.6)
    assert np.max(np.abs(hist[:, CH_L, 1])) <= lim.size_rate_m_s * 1.001
    assert np.max(np.abs(hist[:, CH_L, 2])) <= lim.size_acc_m_s2 * 1.001
    assert np.max(np.abs(np.diff(hist[:, CH_L, 0]))) < lim.size_rate_m_s * DT * 1.01  # no jump


def test_a_new_size_mid_move_starts_from_the_current_rate() -> None:
    cmd = Commander(Trajectory(load_scenario("scenario4").reference))
    run(cmd, 0.0, 0.5)
    cmd.set_formation_size(0.5, 0.6)
    a = run(cmd, 0.5, 3.0)
    cmd.set_formation_size(3.0, 1.2)
    b = run(cmd, 3.0, 5.0)
    assert abs(b[0, CH_L, 1] - a[-1, CH_L, 1]) < 1e-3  # continuous rate across the new command
    assert abs(b[0, CH_L, 0] - a[-1, CH_L, 0]) < 1e-3


@pytest.mark.parametrize("size", [0.1, 2.0, math.nan])
def test_bad_formation_sizes_are_refused(size: float) -> None:
    cmd = Commander(Trajectory(load_scenario("scenario4").reference))
    ok, reason = cmd.set_formation_size(0.0, size)
    assert not ok and "formation size" in reason


def test_hold_freezes_the_mission_smoothly() -> None:
    """Scenario 1 cruises at 0.1 m/s along x; hold stops it within a second, with no step in x."""
    cmd = Commander(Trajectory(load_scenario("scenario1").reference))
    before = run(cmd, 0.0, 30.0)
    cmd.hold(30.0)
    after = run(cmd, 30.0, 40.0)
    assert cmd.mode is Mode.HOLD
    assert abs(after[0, CH_X, 0] - before[-1, CH_X, 0]) < 1e-3
    assert after[-1, CH_X, 1] == 0.0
    assert np.ptp(after[200:, CH_X, 0]) < 1e-9


def test_takeoff_and_land_move_z_within_the_climb_limits() -> None:
    lim = CommandLimits()
    cmd = Commander(Trajectory(load_scenario("scenario4").reference), lim)
    run(cmd, 0.0, 1.0)
    assert cmd.takeoff(1.0, 3.0)[0]
    up = run(cmd, 1.0, 20.0)
    assert up[-1, CH_Z, 0] == pytest.approx(-3.0)
    assert np.max(np.abs(up[:, CH_Z, 1])) <= lim.climb_rate_m_s * 1.001
    assert cmd.land(20.0)[0] and cmd.mode is Mode.LAND
    down = run(cmd, 20.0, 40.0)
    assert down[-1, CH_Z, 0] == pytest.approx(lim.ground_z_m)
    assert not cmd.takeoff(40.0, -1.0)[0]


def test_formation_yaw_takes_the_short_way_round() -> None:
    cmd = Commander(Trajectory(load_scenario("scenario4").reference))
    run(cmd, 0.0, 1.0)
    assert cmd.set_formation_yaw(1.0, 2 * math.pi - 0.2)[0]
    hist = run(cmd, 1.0, 10.0)
    assert hist[-1, CH_YAW, 0] == pytest.approx(-0.2)
