"""Tests of vehicle 1's global reference (29)-(31): step/ramp segments and the coordinated-turn orbit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.trajectory import Trajectory
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CH_Z, ReferenceSpec, Segment
from ground.scenario import load_scenario


def _spec(
    *segments: Segment, orbit_radius_m: float = 0.0, x0: float = 0.0, y0: float = 0.0, yaw0: float = 0.0
) -> ReferenceSpec:
    return ReferenceSpec(
        x_m=x0, y_m=y0, z_m=-1.0, yaw_rad=yaw0, formation_size_m=1.0, orbit_radius_m=orbit_radius_m, segments=segments
    )


def _sample(traj: Trajectory, t: float) -> np.ndarray:
    return traj.sample(t).copy()


STEP = Segment("x", "step", 5.0, 10.0, 3.0)
RAMP_DOWN = Segment("formation_size", "ramp", 39.0, 2.0, -0.025)
RAMP_UP = Segment("formation_size", "ramp", 59.0, 2.0, 0.025)


# ----------------------------------------------------------------------------------------------
# step and ramp segments


def test_step_ends_exactly_at_its_change() -> None:
    """A step of +3 over 10 s starts at the initial value and ends exactly +3 with zero rate and acceleration."""
    traj = Trajectory(_spec(STEP))
    np.testing.assert_array_equal(_sample(traj, 0.0)[CH_X], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(_sample(traj, 5.0)[CH_X], [0.0, 0.0, 0.0])
    for t in (15.0, 15.5, 100.0):
        np.testing.assert_array_equal(_sample(traj, t)[CH_X], [3.0, 0.0, 0.0])


def test_step_midpoint_is_symmetric_minimum_jerk() -> None:
    """The quintic smoothstep is half-way at the midpoint with peak rate 1.875 change / duration."""
    out = _sample(Trajectory(_spec(STEP)), 10.0)[CH_X]
    assert out[0] == pytest.approx(1.5, abs=1e-12)
    assert out[1] == pytest.approx(1.875 * 3.0 / 10.0, abs=1e-12)
    assert out[2] == pytest.approx(0.0, abs=1e-12)


def test_two_opposite_ramps_shrink_formation_by_half_metre() -> None:
    """Ramps of -0.025 and +0.025 m/s centred 20 s apart change L by exactly -0.5 m and leave the rate 0."""
    traj = Trajectory(_spec(RAMP_DOWN, RAMP_UP))
    np.testing.assert_array_equal(_sample(traj, 30.0)[CH_L], [1.0, 0.0, 0.0])
    mid = _sample(traj, 50.0)[CH_L]
    assert mid[1] == -0.025 and mid[2] == 0.0
    assert mid[0] == pytest.approx(1.0 - 0.025 * 10.0, abs=1e-12)
    for t in (61.0, 70.0, 80.0, 500.0):
        out = _sample(traj, t)[CH_L]
        assert out[0] == pytest.approx(0.5, abs=1e-12)
        assert out[1] == 0.0 and out[2] == 0.0


def test_single_ramp_reaches_constant_speed_leg() -> None:
    """A ramp of +0.1 m/s over 10-12 s holds 0.1 m/s after, with the position lagging the corner by 1 s."""
    traj = Trajectory(_spec(Segment("x", "ramp", 10.0, 2.0, 0.1)))
    for t in (12.0, 20.0, 50.0):
        out = _sample(traj, t)[CH_X]
        assert out[1] == pytest.approx(0.1, abs=1e-15) and out[2] == 0.0
        assert out[0] == pytest.approx(0.1 * (t - 11.0), abs=1e-12)


@pytest.mark.parametrize(
    ("segment", "channel"), [(STEP, CH_X), (RAMP_DOWN, CH_L), (Segment("yaw", "step", 2.0, 3.0, -1.2), CH_YAW)]
)
def test_segments_are_c2_continuous_at_boundaries(segment: Segment, channel: int) -> None:
    """Value, rate and acceleration are continuous across the start and the end of a segment."""
    traj = Trajectory(_spec(segment))
    eps = 1e-7
    for edge in (segment.start_s, segment.start_s + segment.duration_s):
        before, after = _sample(traj, edge - eps)[channel], _sample(traj, edge + eps)[channel]
        scale = abs(segment.change) / min(1.0, segment.duration_s) ** 2
        np.testing.assert_allclose(after, before, rtol=0, atol=1e-5 * scale)


@pytest.mark.parametrize(
    "segments",
    [
        (STEP,),
        (RAMP_DOWN, RAMP_UP),
        (Segment("z", "step", 1.0, 4.0, -1.5), Segment("z", "ramp", 2.0, 3.0, 0.2)),
        (Segment("y", "ramp", 0.5, 1.0, 0.4), Segment("y", "step", 1.0, 0.5, 0.3)),
    ],
)
def test_segment_rate_and_acceleration_match_numerical_differentiation(segments: tuple[Segment, ...]) -> None:
    """Reported rate and acceleration equal central differences of value and rate, overlapping segments included."""
    traj = Trajectory(_spec(*segments))
    ch = {"x": CH_X, "y": CH_Y, "z": CH_Z, "formation_size": CH_L}[segments[0].channel]
    t_end = max(s.start_s + s.duration_s for s in segments)
    h = 1e-5
    for t in np.linspace(0.0, t_end + 1.0, 97):
        lo, mid, hi = _sample(traj, t - h)[ch], _sample(traj, t)[ch], _sample(traj, t + h)[ch]
        assert mid[1] == pytest.approx((hi[0] - lo[0]) / (2 * h), abs=1e-6)
        assert mid[2] == pytest.approx((hi[1] - lo[1]) / (2 * h), abs=1e-5)


def test_segments_only_touch_their_channel() -> None:
    """A segment on x leaves y, z, yaw and L at their initial values."""
    traj = Trajectory(_spec(STEP))
    out = _sample(traj, 10.0)
    np.testing.assert_array_equal(out[[CH_Y, CH_Z, CH_YAW, CH_L]], [[0, 0, 0], [-1, 0, 0], [0, 0, 0], [1, 0, 0]])


def test_trajectory_without_segments_is_constant() -> None:
    """Scenario 4's hover reference: every channel at its initial value with zero derivatives."""
    traj = Trajectory(load_scenario("scenario4").reference)
    for t in (0.0, 7.3, 40.0):
        np.testing.assert_array_equal(traj.sample(t)[:, 1:], 0.0)
        np.testing.assert_array_equal(traj.sample(t)[:, 0], [0.0, 0.0, -1.0, 0.0, 1.0])


def test_scenario1_reference_end_state() -> None:
    """Scenario 1 ends at z = -4 m flying x at 0.1 m/s with L_d = 0.5 m."""
    traj = Trajectory(load_scenario("scenario1").reference)
    out = traj.sample(80.0)
    assert out[CH_Z, 0] == pytest.approx(-4.0, abs=1e-12)
    assert out[CH_X, 1] == pytest.approx(0.1, abs=1e-12)
    assert out[CH_L, 0] == pytest.approx(0.5, abs=1e-12)


# ----------------------------------------------------------------------------------------------
# orbit: coordinated turn


@pytest.mark.parametrize("yaw0", [0.0, 0.3, -2.0])
@pytest.mark.parametrize(("radius", "yaw_rate"), [(5.0, 0.1), (2.0, 0.4), (-3.0, -0.2)])
def test_orbit_stays_on_circle_and_flies_along_heading(radius: float, yaw0: float, yaw_rate: float) -> None:
    """Yaw ramp: x, y stay |R| from (x0 - R sin d0, y0 + R cos d0); velocity points along the heading (cos d, sin d)."""
    x0, y0 = 1.5, -2.0
    traj = Trajectory(_spec(Segment("yaw", "ramp", 3.0, 3.0, yaw_rate), orbit_radius_m=radius, x0=x0, y0=y0, yaw0=yaw0))
    centre = np.array([x0 - radius * math.sin(yaw0), y0 + radius * math.cos(yaw0)])
    moving = 0
    for t in np.linspace(0.0, 80.0, 321):
        out = _sample(traj, t)
        pos = np.array([out[CH_X, 0], out[CH_Y, 0]])
        assert np.linalg.norm(pos - centre) == pytest.approx(abs(radius), abs=1e-9)
        vel = np.array([out[CH_X, 1], out[CH_Y, 1]])
        speed = np.linalg.norm(vel)
        if speed > 1e-6:
            moving += 1
            d = out[CH_YAW, 0]
            np.testing.assert_allclose(vel / speed, [math.cos(d), math.sin(d)], atol=1e-9)
            assert speed == pytest.approx(abs(radius * out[CH_YAW, 1]), rel=1e-9)
    assert moving > 250


def test_orbit_starts_at_initial_position_and_derivatives_are_consistent() -> None:
    """At t = 0 the orbit is at (x0, y0); x, y rate/acceleration equal central differences during the turn."""
    traj = Trajectory(_spec(Segment("yaw", "ramp", 1.0, 2.0, 0.3), orbit_radius_m=4.0, x0=1.0, y0=2.0, yaw0=0.5))
    np.testing.assert_allclose(_sample(traj, 0.0)[[CH_X, CH_Y], 0], [1.0, 2.0], atol=1e-15)
    h = 1e-5
    for t in np.linspace(0.5, 6.0, 23):
        lo, mid, hi = _sample(traj, t - h), _sample(traj, t), _sample(traj, t + h)
        for ch in (CH_X, CH_Y):
            assert mid[ch, 1] == pytest.approx((hi[ch, 0] - lo[ch, 0]) / (2 * h), abs=1e-6)
            assert mid[ch, 2] == pytest.approx((hi[ch, 1] - lo[ch, 1]) / (2 * h), abs=1e-5)


def test_scenario2_orbit_centre_after_lateral_leg() -> None:
    """Scenario 2: after the 5 m leg along y the circle of radius 5 m is centred on (0, 10)."""
    traj = Trajectory(load_scenario("scenario2").reference)
    for t in np.linspace(35.0, 100.0, 27):
        out = traj.sample(t)
        assert math.hypot(out[CH_X, 0] - 0.0, out[CH_Y, 0] - 10.0) == pytest.approx(5.0, abs=1e-9)
