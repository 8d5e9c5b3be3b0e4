"""Tests of :mod:`flightstack.attitude_setpoint`: tilt cone, thrust mappings, fallback on non-finite input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack.attitude_setpoint import (
    CLIMB_RATE_HOLD,
    THRUST_CLIMB_RATE,
    THRUST_PX4,
    AttitudeSetpoint,
    SetpointLimits,
    attitude_setpoint,
    climb_rate_thrust,
    collective_thrust,
)
from flightstack.laws import limit_tilt
from ground.kinematics import euler_from_quat, quat_from_euler

MASS, G = 1.0, 9.8
TILT = math.radians(35.0)
PX4 = SetpointLimits(TILT, 0.12, 0.9, 0.4)
CLIMB = SetpointLimits(TILT, 0.12, 0.9, 0.4, THRUST_CLIMB_RATE, 2.5, 1.5)
ANGLE = st.floats(-1.5, 1.5)


def tilt_of(phi: float, theta: float) -> float:
    return math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta))))


def thrust_axis(phi: float, theta: float) -> tuple[float, float, float]:
    return math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(phi) * math.cos(theta)


def tilt_of_quaternion(q: np.ndarray) -> float:
    """Angle between body z and NED z: R[2, 2] = 1 - 2 (x^2 + y^2)."""
    w, x, y, z = (float(v) for v in q / np.linalg.norm(q))
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))


# --- limit_tilt ---------------------------------------------------------------------------------
@given(phi=ANGLE, theta=ANGLE, tilt_max=st.floats(0.05, 1.5))
@settings(max_examples=300, deadline=None)
def test_limit_tilt_inside_unchanged_outside_on_the_cone(phi: float, theta: float, tilt_max: float) -> None:
    phi_l, theta_l, limited = limit_tilt(phi, theta, tilt_max)
    if math.cos(phi) * math.cos(theta) >= math.cos(tilt_max):
        assert (phi_l, theta_l, limited) == (phi, theta, False)
        return
    assert limited
    assert tilt_of(phi_l, theta_l) == pytest.approx(tilt_max, abs=1e-9)
    hx, hy, _ = thrust_axis(phi, theta)
    lx, ly, lv = thrust_axis(phi_l, theta_l)
    assert lv > 0  # upright after limiting
    # the horizontal direction of the thrust axis is kept: parallel, same sense
    assert hx * ly - hy * lx == pytest.approx(0.0, abs=1e-9)
    assert hx * lx + hy * ly > 0
    assert math.hypot(lx, ly) == pytest.approx(math.sin(tilt_max), abs=1e-9)


def test_limit_tilt_examples() -> None:
    # pure pitch beyond the cone: pitch exactly tilt_max, no roll
    phi, theta, lim = limit_tilt(0.0, math.radians(50), TILT)
    assert lim and phi == pytest.approx(0.0, abs=1e-12) and theta == pytest.approx(TILT)
    phi, theta, lim = limit_tilt(math.radians(-50), 0.0, TILT)
    assert lim and phi == pytest.approx(-TILT) and theta == pytest.approx(0.0, abs=1e-12)
    # 30 deg in both: each inside 35 deg, together 41.4 deg: limited, still symmetric in direction
    phi, theta, lim = limit_tilt(math.radians(30), math.radians(30), TILT)
    assert lim and tilt_of(phi, theta) == pytest.approx(TILT)
    # exactly on the cone: unchanged
    assert limit_tilt(0.0, TILT, TILT) == (0.0, TILT, False)


def test_limit_tilt_upside_down_goes_level() -> None:
    assert limit_tilt(math.pi, 0.0, TILT) == (0.0, 0.0, True)
    assert limit_tilt(0.0, math.pi, TILT) == (0.0, 0.0, True)


# --- thrust -------------------------------------------------------------------------------------
def test_collective_thrust_exact_at_hover_linear_and_clamped() -> None:
    assert collective_thrust(MASS * G, MASS, G, PX4) == (0.4, False)
    assert collective_thrust(1.5 * MASS * G, MASS, G, PX4)[0] == pytest.approx(0.6)
    assert collective_thrust(0.5 * MASS * G, MASS, G, PX4)[0] == pytest.approx(0.2)
    a = collective_thrust(1.1 * MASS * G, MASS, G, PX4)[0]
    b = collective_thrust(1.2 * MASS * G, MASS, G, PX4)[0]
    c = collective_thrust(1.3 * MASS * G, MASS, G, PX4)[0]
    assert b - a == pytest.approx(c - b)
    assert collective_thrust(0.0, MASS, G, PX4) == (0.12, True)
    assert collective_thrust(-5.0, MASS, G, PX4) == (0.12, True)
    assert collective_thrust(10 * MASS * G, MASS, G, PX4) == (0.9, True)
    assert collective_thrust(1e300, MASS, G, PX4) == (0.9, True)


@pytest.mark.parametrize(
    ("rate", "thrust", "limited"),
    [
        (0.0, 0.5, False),
        (2.5, 1.0, False),
        (1.25, 0.75, False),
        (-1.5, 0.0, False),
        (-0.75, 0.25, False),
        (5.0, 1.0, True),
        (-3.0, 0.0, True),
        (-1e300, 0.0, True),
    ],
)
def test_climb_rate_thrust(rate: float, thrust: float, limited: bool) -> None:
    out, lim = climb_rate_thrust(rate, CLIMB)
    assert out == pytest.approx(thrust, abs=1e-12)
    assert lim == limited


# --- attitude_setpoint --------------------------------------------------------------------------
def test_hover_is_level_at_hover_thrust() -> None:
    sp = attitude_setpoint(MASS * G, 0.0, 0.0, 0.0, 0.0, MASS, G, PX4, AttitudeSetpoint())
    np.testing.assert_allclose(sp.q, [1.0, 0.0, 0.0, 0.0])
    assert sp.thrust == 0.4
    assert not (sp.fallback or sp.tilt_limited or sp.thrust_limited)
    sp = attitude_setpoint(MASS * G, 0.0, 0.0, 0.0, 0.0, MASS, G, CLIMB, AttitudeSetpoint())
    assert sp.thrust == CLIMB_RATE_HOLD


def test_quaternion_matches_the_limited_angles_and_wrapped_yaw() -> None:
    sp = attitude_setpoint(MASS * G, 0.2, -0.1, 1.0 + 2 * math.pi, 0.0, MASS, G, PX4, AttitudeSetpoint())
    assert sp.yaw_rad == pytest.approx(1.0)
    np.testing.assert_allclose(sp.q, quat_from_euler(0.2, -0.1, 1.0), atol=1e-12)
    np.testing.assert_allclose(euler_from_quat(*sp.q), (0.2, -0.1, 1.0), atol=1e-12)
    sp = attitude_setpoint(MASS * G, 0.0, 0.9, -0.5, 0.0, MASS, G, PX4, AttitudeSetpoint())
    assert sp.tilt_limited
    assert tilt_of_quaternion(sp.q) == pytest.approx(TILT, abs=1e-9)
    assert sp.pitch_rad == pytest.approx(TILT) and sp.yaw_rad == -0.5


def test_climb_rate_meaning_ignores_force_uses_climb() -> None:
    sp = attitude_setpoint(100.0, 0.0, 0.0, 0.0, 2.5, MASS, G, CLIMB, AttitudeSetpoint())
    assert sp.thrust == 1.0 and not sp.thrust_limited
    sp = attitude_setpoint(100.0, 0.0, 0.0, 0.0, -1.5, MASS, G, CLIMB, AttitudeSetpoint())
    assert sp.thrust == 0.0


@pytest.mark.parametrize("lim", [PX4, CLIMB], ids=["px4", "climb_rate"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("which", ["force", "phi", "theta", "psi"])
def test_non_finite_input_gives_the_fallback(lim: SetpointLimits, bad: float, which: str) -> None:
    out = AttitudeSetpoint()
    attitude_setpoint(MASS * G * 1.3, 0.3, 0.2, 0.7, 1.0, MASS, G, lim, out)  # a finite one first
    args = {"force": MASS * G, "phi": 0.3, "theta": 0.2, "psi": 0.7}
    args[which] = bad
    sp = attitude_setpoint(args["force"], args["phi"], args["theta"], args["psi"], 1.0, MASS, G, lim, out)
    assert sp.fallback and not sp.tilt_limited and not sp.thrust_limited
    assert sp.roll_rad == 0.0 and sp.pitch_rad == 0.0
    assert sp.yaw_rad == pytest.approx(0.7)  # the reference's yaw, or the last finite one
    np.testing.assert_allclose(sp.q, quat_from_euler(0.0, 0.0, 0.7), atol=1e-12)
    assert sp.thrust == (lim.hover_thrust if lim.meaning == THRUST_PX4 else CLIMB_RATE_HOLD)
    # a good input afterwards clears the flag
    sp = attitude_setpoint(MASS * G, 0.0, 0.0, 0.0, 0.0, MASS, G, lim, out)
    assert not sp.fallback


def test_non_finite_climb_rate_only_matters_in_the_climb_rate_meaning() -> None:
    sp = attitude_setpoint(MASS * G, 0.0, 0.0, 0.0, math.nan, MASS, G, PX4, AttitudeSetpoint())
    assert not sp.fallback and sp.thrust == 0.4
    sp = attitude_setpoint(MASS * G, 0.0, 0.0, 0.0, math.nan, MASS, G, CLIMB, AttitudeSetpoint())
    assert sp.fallback and sp.thrust == CLIMB_RATE_HOLD


def test_fallback_from_a_fresh_output_is_level_yaw_zero() -> None:
    sp = attitude_setpoint(math.nan, math.nan, math.nan, math.nan, math.nan, MASS, G, PX4, AttitudeSetpoint())
    assert sp.fallback and sp.yaw_rad == 0.0
    np.testing.assert_allclose(sp.q, [1.0, 0.0, 0.0, 0.0])


FINITE_OR_NOT = st.one_of(
    st.floats(-1e6, 1e6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0]),
)


@given(force=FINITE_OR_NOT, phi=FINITE_OR_NOT, theta=FINITE_OR_NOT, psi=FINITE_OR_NOT, climb=FINITE_OR_NOT,
       climb_meaning=st.booleans())  # fmt: skip
@settings(max_examples=400, deadline=None)
def test_any_input_gives_a_safe_setpoint(force, phi, theta, psi, climb, climb_meaning) -> None:
    lim = CLIMB if climb_meaning else PX4
    sp = attitude_setpoint(force, phi, theta, psi, climb, MASS, G, lim, AttitudeSetpoint())
    assert all(math.isfinite(v) for v in sp.q)
    assert float(np.linalg.norm(sp.q)) == pytest.approx(1.0, abs=1e-9)
    lo, hi = (0.0, 1.0) if climb_meaning else (lim.thrust_min, lim.thrust_max)
    assert lo <= sp.thrust <= hi
    assert tilt_of_quaternion(sp.q) <= lim.tilt_max_rad + 1e-9
    assert tilt_of(sp.roll_rad, sp.pitch_rad) <= lim.tilt_max_rad + 1e-9
    assert -math.pi <= sp.yaw_rad <= math.pi or sp.fallback


@pytest.mark.parametrize(
    "args",
    [
        (0.0, 0.12, 0.9, 0.4),
        (math.pi / 2, 0.12, 0.9, 0.4),
        (TILT, 0.5, 0.9, 0.4),  # hover below the floor
        (TILT, 0.12, 0.3, 0.4),  # hover above the ceiling
        (TILT, 0.12, 1.2, 0.4),
        (TILT, -0.1, 0.9, 0.4),
        (TILT, 0.12, 0.9, 0.4, "pwm"),
        (TILT, 0.12, 0.9, 0.4, THRUST_CLIMB_RATE, 0.0, 1.5),
        (TILT, 0.12, 0.9, 0.4, THRUST_CLIMB_RATE, 2.5, -1.0),
    ],
)
def test_setpoint_limits_validation(args: tuple) -> None:
    with pytest.raises(ValueError):
        SetpointLimits(*args)
