"""Unit tests of the compiled control laws in :mod:`flightstack.laws` against the paper's equations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from flightstack import laws
from ground.airframe import allocation_matrix
from ground.config import load_vehicle

PSI, X, Y, Z = 0, 1, 2, 3


# ----------------------------------------------------------------------------------------------
# smooth test profiles L(t), yaw(t) with their exact derivatives


def _size(t: float) -> tuple[float, float, float]:
    return 1.0 + 0.3 * math.sin(0.7 * t), 0.21 * math.cos(0.7 * t), -0.147 * math.sin(0.7 * t)


def _yaw(t: float) -> tuple[float, float, float]:
    return (
        0.5 + 0.4 * t + 0.2 * math.cos(1.3 * t),
        0.4 - 0.26 * math.sin(1.3 * t),
        -0.338 * math.cos(1.3 * t),
    )


def _offset(t: float) -> np.ndarray:
    out = np.zeros((3, 4))
    laws.formation_offset(*_size(t), *_yaw(t), out)
    return out


def _paper_eq33(L: float, dL: float, ddL: float, d: float, dd: float, ddd: float) -> tuple[float, float]:
    """(33) exactly as printed, with its two separate L' d' terms."""
    s, c = math.sin(d), math.cos(d)
    ddx = -L * dd**2 * s + L * ddd * c + dL * dd * c + ddL * s + dL * dd * c
    ddy = L * dd**2 * c + L * ddd * s + dL * dd * s - ddL * c + dL * dd * s
    return ddx, ddy


TIMES = [0.0, 0.37, 1.9, 4.2, 7.75]


# ----------------------------------------------------------------------------------------------
# wrap_pi


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),
        (math.pi - 1e-9, math.pi - 1e-9),
        (math.pi, -math.pi),
        (3 * math.pi / 2, -math.pi / 2),
        (-7.0, -7.0 + 2 * math.pi),
    ],
)
def test_wrap_pi_maps_into_half_open_interval(angle: float, expected: float) -> None:
    """wrap_pi returns the equivalent angle in [-pi, pi)."""
    assert laws.wrap_pi(angle) == pytest.approx(expected, abs=1e-12)


# ----------------------------------------------------------------------------------------------
# formation offset (31)-(33)


@pytest.mark.parametrize("t", TIMES)
def test_formation_offset_value_is_eq31(t: float) -> None:
    """Row 0 is (31): [0, L sin d, -L cos d, 0]."""
    L, d = _size(t)[0], _yaw(t)[0]
    np.testing.assert_allclose(_offset(t)[0], [0.0, L * math.sin(d), -L * math.cos(d), 0.0], rtol=0, atol=1e-14)


@pytest.mark.parametrize("t", TIMES)
def test_formation_offset_rate_matches_central_difference(t: float) -> None:
    """Row 1 (32) equals the central difference of row 0 along smooth L(t), d(t)."""
    h = 1e-5
    numeric = (_offset(t + h)[0] - _offset(t - h)[0]) / (2 * h)
    np.testing.assert_allclose(_offset(t)[1], numeric, rtol=0, atol=1e-8)


@pytest.mark.parametrize("t", TIMES)
def test_formation_offset_acceleration_matches_central_differences(t: float) -> None:
    """Row 2 (33) equals the second central difference of row 0 and the first of row 1."""
    h = 1e-4
    second = (_offset(t + h)[0] - 2 * _offset(t)[0] + _offset(t - h)[0]) / h**2
    np.testing.assert_allclose(_offset(t)[2], second, rtol=0, atol=1e-6)
    first_of_rate = (_offset(t + h)[1] - _offset(t - h)[1]) / (2 * h)
    np.testing.assert_allclose(_offset(t)[2], first_of_rate, rtol=0, atol=1e-7)


@pytest.mark.parametrize("t", TIMES)
def test_paper_eq33_is_second_derivative_of_offset_and_matches_law(t: float) -> None:
    """(33) as printed equals d^2/dt^2 [L sin d, -L cos d], and formation_offset implements it."""
    h = 1e-4

    def pos(tt: float) -> np.ndarray:
        L, d = _size(tt)[0], _yaw(tt)[0]
        return np.array([L * math.sin(d), -L * math.cos(d)])

    numeric = (pos(t + h) - 2 * pos(t) + pos(t - h)) / h**2
    paper = np.array(_paper_eq33(*_size(t), *_yaw(t)))
    np.testing.assert_allclose(paper, numeric, rtol=0, atol=1e-6)
    np.testing.assert_allclose(_offset(t)[2, [X, Y]], paper, rtol=0, atol=1e-13)


def test_formation_offset_keeps_yaw_and_height_channels_zero() -> None:
    """Delta^psi and Delta^z and their derivatives are zero in all three rows."""
    out = np.full((3, 4), 7.0)
    laws.formation_offset(1.3, 0.2, -0.1, 2.0, 0.5, 0.3, out)
    np.testing.assert_array_equal(out[:, [PSI, Z]], 0.0)


# ----------------------------------------------------------------------------------------------
# tracking term (42)


def test_tracking_term_wraps_yaw_error_across_pi() -> None:
    """(42) psi channel: psi_d = pi-0.01, psi = -pi+0.01 is a -0.02 rad error, not ~2 pi."""
    out = np.zeros(4)
    ones, zeros = np.ones(4), np.zeros(4)
    xi_d = np.array([math.pi - 0.01, 0.0, 0.0, 0.0])
    xi = np.array([-math.pi + 0.01, 0.0, 0.0, 0.0])
    laws.tracking_term(zeros, xi_d, zeros, xi, zeros, ones, zeros, out)
    assert out[PSI] == pytest.approx(-0.02, abs=1e-12)
    laws.tracking_term(zeros, xi, zeros, xi_d, zeros, ones, zeros, out)
    assert out[PSI] == pytest.approx(0.02, abs=1e-12)


def test_tracking_term_does_not_wrap_position_channels() -> None:
    """(42) x, y, z errors larger than pi are used as they are."""
    out = np.zeros(4)
    zeros = np.zeros(4)
    xi_d = np.array([0.0, 7.0, -5.0, 4.0])
    laws.tracking_term(zeros, xi_d, zeros, zeros, zeros, np.ones(4), zeros, out)
    np.testing.assert_allclose(out, [0.0, 7.0, -5.0, 4.0], rtol=0, atol=1e-14)


def test_tracking_term_is_feedforward_plus_pd() -> None:
    """(42): u_t = u_d + kp (xi_d - xi) + kd (xi_d' - xi') channel by channel."""
    rng = np.random.default_rng(3)
    u_d, xi_d, xi_d_dot, xi, xi_dot = (rng.uniform(-1, 1, 4) for _ in range(5))
    kp, kd = np.array([3.0, 3.0, 3.0, 0.5]), np.array([2.0, 2.0, 2.0, 1.0])
    out = np.zeros(4)
    laws.tracking_term(u_d, xi_d, xi_d_dot, xi, xi_dot, kp, kd, out)
    np.testing.assert_allclose(out, u_d + kp * (xi_d - xi) + kd * (xi_d_dot - xi_dot), rtol=0, atol=1e-14)


# ----------------------------------------------------------------------------------------------
# cooperative term (46)/(47)

ALPHA = np.array([5.0, 5.0, 4.0, 3.0])
BETA = np.array([5.0, 2.0, 3.0, 1.5])


def _formation_state() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vehicle 1 at the origin (moving), vehicle 2 exactly at Delta_d with rate Delta_d'."""
    offset = np.zeros((3, 4))
    laws.formation_offset(1.2, 0.1, 0.0, 0.7, 0.2, 0.0, offset)
    xi1 = np.array([0.7, 0.0, 0.0, 0.0])
    xi1_dot = np.array([0.2, 0.3, -0.1, 0.05])
    return xi1, xi1_dot, xi1 + offset[0], xi1_dot + offset[1], offset


def _coop(
    xi_peer: np.ndarray, xi_peer_dot: np.ndarray, xi: np.ndarray, xi_dot: np.ndarray, offset: np.ndarray, sign: float
) -> np.ndarray:
    out = np.full(4, np.nan)
    laws.cooperative_term(xi_peer, xi_peer_dot, xi, xi_dot, offset, sign, ALPHA, BETA, out)
    return out


def test_cooperative_term_is_zero_in_exact_formation_for_both_vehicles() -> None:
    """(46) with sign -1 for vehicle 1 and (47) with sign +1 for vehicle 2 vanish at xi_2 = xi_1 + Delta."""
    xi1, xi1_dot, xi2, xi2_dot, offset = _formation_state()
    np.testing.assert_allclose(_coop(xi2, xi2_dot, xi1, xi1_dot, offset, -1.0), 0.0, atol=1e-14)
    np.testing.assert_allclose(_coop(xi1, xi1_dot, xi2, xi2_dot, offset, 1.0), 0.0, atol=1e-14)


def test_cooperative_term_pushes_displaced_vehicle2_back() -> None:
    """(47): vehicle 2 displaced by d (rate by v) gets u_c = -alpha d - beta v; (46) pulls vehicle 1 along."""
    xi1, xi1_dot, xi2, xi2_dot, offset = _formation_state()
    d = np.array([0.0, 0.1, -0.2, 0.05])
    v = np.array([0.0, -0.3, 0.1, 0.02])
    u2 = _coop(xi1, xi1_dot, xi2 + d, xi2_dot + v, offset, 1.0)
    np.testing.assert_allclose(u2, -ALPHA * d - BETA * v, atol=1e-13)
    u2_pos_only = _coop(xi1, xi1_dot, xi2 + d, xi2_dot, offset, 1.0)
    assert np.all(u2_pos_only[1:] * d[1:] < 0), "the cooperative term must point from the displaced position back"
    u1 = _coop(xi2 + d, xi2_dot + v, xi1, xi1_dot, offset, -1.0)
    np.testing.assert_allclose(u1, ALPHA * d + BETA * v, atol=1e-13)


def test_cooperative_term_wraps_yaw_difference() -> None:
    """(46)/(47) psi channel: psi_1 = pi-0.01, psi_2 = -pi+0.01 is a 0.02 rad difference."""
    zeros = np.zeros(4)
    off = np.zeros((3, 4))
    xi1 = np.array([math.pi - 0.01, 0.0, 0.0, 0.0])
    xi2 = np.array([-math.pi + 0.01, 0.0, 0.0, 0.0])
    u2 = _coop(xi1, zeros, xi2, zeros, off, 1.0)
    assert u2[PSI] == pytest.approx(ALPHA[PSI] * -0.02, abs=1e-12)


# ----------------------------------------------------------------------------------------------
# UDE (54) in the closed loop of (39)


def _run_ude_loop(
    t_const: float, f: float, duration_s: float, dt: float = 1.0 / 250.0, coop_amplitude: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Double integrator xi'' = u + f under (39) u = u_t + u_c - f_hat with f_hat from (54), as FlightStack runs it."""
    n = int(round(duration_s / dt))
    x, v = 0.4, 0.3  # non-zero initial rate exercises the xi'(0) term
    rate = np.array([v])
    rate0 = rate.copy()
    integral = np.zeros(1)
    t_arr = np.array([t_const])
    f_hat = np.zeros(1)
    f_hist, x_hist = np.empty(n + 1), np.empty(n + 1)
    for k in range(n + 1):
        rate[0] = v
        laws.ude_estimate(rate, rate0, integral, t_arr, f_hat)
        f_hist[k], x_hist[k] = f_hat[0], x
        u_t = -3.0 * x - 2.0 * v
        u_c = coop_amplitude * math.sin(3.0 * k * dt)  # any bounded cooperative input: the estimate must not care
        integral[0] += (u_t + u_c) * dt
        a = u_t + u_c - f_hat[0] + f
        x += v * dt + 0.5 * a * dt * dt
        v += a * dt
    return f_hist, x_hist


@pytest.mark.parametrize("t_const", [1.0, 0.2, 0.04])
def test_ude_estimate_converges_with_time_constant_T(t_const: float) -> None:
    """(54): f_hat follows f (1 - e^{-t/T}): within 5% of 1 - 1/e at t = T and within 0.1% after 8 T."""
    dt = 1.0 / 250.0
    f = 0.7
    f_hist, x_hist = _run_ude_loop(t_const, f, 8.0 * t_const, dt)
    assert f_hist[0] == 0.0
    at_t = f_hist[int(round(t_const / dt))]
    assert at_t / f == pytest.approx(1.0 - math.exp(-1.0), rel=0.05)
    assert f_hist[-1] == pytest.approx(f * (1.0 - math.exp(-8.0)), rel=1e-3)


def test_ude_compensation_rejects_constant_disturbance() -> None:
    """With (39) the PD loop settles at x = 0 despite the constant f (no steady-state offset)."""
    _, x_hist = _run_ude_loop(0.2, 2.0, 20.0, coop_amplitude=0.0)
    assert abs(x_hist[-1]) < 1e-4


def test_ude_estimate_is_eq54_elementwise() -> None:
    """(54): f_hat = (rate - rate0 - integral) / T per channel."""
    rate, rate0, integ = (
        np.array([1.0, 2.0, -3.0, 0.5]),
        np.array([0.1, 0.0, 0.2, 0.0]),
        np.array([0.4, 1.0, -1.0, 0.1]),
    )
    t_const = np.array([1.0, 0.5, 2.0, 0.04])
    out = np.zeros(4)
    laws.ude_estimate(rate, rate0, integ, t_const, out)
    np.testing.assert_allclose(out, (rate - rate0 - integ) / t_const, rtol=1e-15)


# ----------------------------------------------------------------------------------------------
# command conversion (55)-(58)

MASS, G = 1.0, 9.8
THRUST_MIN, THRUST_MAX = 0.05 * 24.5, 0.95 * 24.5
MAX_TILT = math.radians(35.0)


def _convert(u: np.ndarray, euler: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    laws.command_conversion(u, euler, MASS, G, THRUST_MIN, THRUST_MAX, MAX_TILT, out)
    return out


def _rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """Body (FRD) to NED rotation for ZYX Euler angles: R = Rz(psi) Ry(theta) Rx(phi)."""
    cf, sf, ct, st_, cp, sp = (
        math.cos(phi),
        math.sin(phi),
        math.cos(theta),
        math.sin(theta),
        math.cos(psi),
        math.sin(psi),
    )
    rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[ct, 0.0, st_], [0.0, 1.0, 0.0], [-st_, 0.0, ct]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cf, -sf], [0.0, sf, cf]])
    return rz @ ry @ rx


def _accel_eq25(F: float, phi: float, theta: float, psi: float) -> np.ndarray:
    """(25) without disturbance: horizontal accelerations of thrust F at attitude (phi, theta, psi)."""
    ax = -F / MASS * (math.sin(phi) * math.sin(psi) + math.cos(phi) * math.sin(theta) * math.cos(psi))
    ay = -F / MASS * (-math.sin(phi) * math.cos(psi) + math.cos(phi) * math.sin(theta) * math.sin(psi))
    return np.array([ax, ay])


@pytest.mark.parametrize("psi", [-2.8, -1.2, 0.0, 0.4, math.pi / 2, 2.5])
@pytest.mark.parametrize(("ux", "uy"), [(0.05, 0.0), (0.0, -0.04), (0.03, 0.06), (-0.05, -0.02)])
def test_command_conversion_inverts_eq25_to_first_order(psi: float, ux: float, uy: float) -> None:
    """(55)-(58): small u_x, u_y commanded at yaw psi; (25) at (phi_d, theta_d, F) gives back u within 1%."""
    uz = 0.3
    F, phi_d, theta_d = _convert(np.array([0.0, ux, uy, uz]), np.array([0.0, 0.0, psi]))
    assert F == pytest.approx(MASS * (G - uz), rel=1e-12)
    achieved = _accel_eq25(F, phi_d, theta_d, psi)
    np.testing.assert_allclose(achieved, [ux, uy], rtol=0, atol=0.01 * math.hypot(ux, uy))
    # the same from the rotation matrix (independent of how (25) is written), vertical channel included
    a = -F / MASS * _rotation(phi_d, theta_d, psi)[:, 2] + np.array([0.0, 0.0, G])
    np.testing.assert_allclose(a, [ux, uy, uz], rtol=0, atol=0.01 * math.hypot(ux, uy))


def test_command_conversion_thrust_compensates_current_tilt() -> None:
    """(55): F = m (g - u_z) / (cos phi cos theta) at the current attitude."""
    phi, theta = 0.2, -0.15
    F = _convert(np.array([0.0, 0.0, 0.0, -0.5]), np.array([phi, theta, 0.3]))[0]
    assert F == pytest.approx(MASS * (G + 0.5) / (math.cos(phi) * math.cos(theta)), rel=1e-12)


def test_command_conversion_limits_thrust_and_uses_limited_thrust_for_tilt() -> None:
    """Thrust is clipped to [min, max]; the tilt of (58) is computed with the clipped thrust."""
    F, _, theta_d = _convert(np.array([0.0, 1.0, 0.0, -30.0]), np.zeros(3))
    assert F == THRUST_MAX
    assert theta_d == pytest.approx(-MASS * 1.0 / THRUST_MAX, rel=1e-12)
    assert _convert(np.array([0.0, 0.0, 0.0, 50.0]), np.zeros(3))[0] == THRUST_MIN


@pytest.mark.parametrize(("ux", "uy"), [(60.0, 0.0), (-60.0, 0.0), (0.0, 60.0), (0.0, -60.0), (40.0, -40.0)])
def test_command_conversion_limits_tilt(ux: float, uy: float) -> None:
    """|phi_d|, |theta_d| never exceed max_tilt and saturate at it for huge horizontal commands."""
    _, phi_d, theta_d = _convert(np.array([0.0, ux, uy, 0.0]), np.zeros(3))
    assert abs(phi_d) <= MAX_TILT and abs(theta_d) <= MAX_TILT
    assert max(abs(phi_d), abs(theta_d)) == pytest.approx(MAX_TILT)


@settings(max_examples=200, deadline=None)
@given(
    u=st.lists(st.floats(-1e4, 1e4), min_size=4, max_size=4),
    euler=st.lists(st.floats(-3.2, 3.2), min_size=3, max_size=3),
)
def test_command_conversion_outputs_always_within_limits(u: list[float], euler: list[float]) -> None:
    """For any finite command and attitude: F in [min, max] and both tilts within +-max_tilt."""
    F, phi_d, theta_d = _convert(np.array(u), np.array(euler))
    assert THRUST_MIN <= F <= THRUST_MAX
    assert abs(phi_d) <= MAX_TILT and abs(theta_d) <= MAX_TILT


# ----------------------------------------------------------------------------------------------
# Euler-angle rates (6)


def _rates(euler: np.ndarray, omega: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    laws.euler_rates(euler, omega, out)
    return out


def test_euler_rates_match_eq6() -> None:
    """(6) at random attitudes and body rates."""
    rng = np.random.default_rng(6)
    for _ in range(50):
        phi, theta, psi = rng.uniform(-1.2, 1.2, 3)
        p, q, r = rng.uniform(-3, 3, 3)
        expected = [
            p + math.tan(theta) * (q * math.sin(phi) + r * math.cos(phi)),
            q * math.cos(phi) - r * math.sin(phi),
            (q * math.sin(phi) + r * math.cos(phi)) / math.cos(theta),
        ]
        np.testing.assert_allclose(_rates(np.array([phi, theta, psi]), np.array([p, q, r])), expected, rtol=1e-13)


def test_euler_rates_level_attitude_gives_body_rates() -> None:
    """(6) at zero roll and pitch: phi' = p, theta' = q, psi' = r for any yaw."""
    for psi in (-3.0, 0.0, 1.7):
        np.testing.assert_allclose(_rates(np.array([0.0, 0.0, psi]), np.array([0.4, -0.7, 1.3])), [0.4, -0.7, 1.3])


def test_euler_rates_consistent_with_rotation_kinematics() -> None:
    """(6) inverts R' = R [omega_B]x for ZYX angles: body rates of a known Euler path give back its rates."""

    def angles(t: float) -> np.ndarray:
        return np.array([0.3 * math.sin(1.1 * t), -0.4 * math.cos(0.8 * t), 0.5 * t + 0.2 * math.sin(t)])

    def angle_rates(t: float) -> np.ndarray:
        return np.array([0.33 * math.cos(1.1 * t), 0.32 * math.sin(0.8 * t), 0.5 + 0.2 * math.cos(t)])

    h = 1e-6
    for t in (0.0, 0.9, 2.3, 4.0):
        r_dot = (_rotation(*angles(t + h)) - _rotation(*angles(t - h))) / (2 * h)
        skew = _rotation(*angles(t)).T @ r_dot
        omega_b = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
        np.testing.assert_allclose(_rates(angles(t), omega_b), angle_rates(t), rtol=0, atol=1e-7)


# ----------------------------------------------------------------------------------------------
# command filter (Remark 3)


def _filter_matrices(w: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta * w]])
    big = np.zeros((3, 3))
    big[:2, :2] = a
    big[:2, 2] = [0.0, w * w]
    e = scipy.linalg.expm(big * dt)
    return e[:2, :2].copy(), e[:2, 2].copy()


def _run_filter(w: float, zeta: float, dt: float, n: int, target: np.ndarray) -> np.ndarray:
    ad, bd = _filter_matrices(w, zeta, dt)
    state = np.zeros((2, 2))
    out = np.zeros((3, 2))
    hist = np.empty((n, 3, 2))
    for k in range(n):
        laws.command_filter_step(state, target, ad, bd, w * w, 2.0 * zeta * w, out)
        hist[k] = out
    return hist


def test_command_filter_critically_damped_step_response() -> None:
    """zeta = 1: x(t) = 1 - (1 + w t) e^{-w t}; at t = 1/w it is 1 - 2/e, rate w^2 t e^{-w t}."""
    w, dt = 40.0, 1e-3
    hist = _run_filter(w, 1.0, dt, 200, np.array([1.0, -0.5]))
    t = np.arange(200) * dt
    x = 1.0 - (1.0 + w * t) * np.exp(-w * t)
    xd = w * w * t * np.exp(-w * t)
    k = int(round(1.0 / (w * dt)))
    assert hist[k, 0, 0] == pytest.approx(1.0 - 2.0 / math.e, abs=1e-9)
    np.testing.assert_allclose(hist[:, 0, 0], x, atol=1e-9)
    np.testing.assert_allclose(hist[:, 1, 0], xd, atol=1e-7)
    np.testing.assert_allclose(hist[:, 0, 1], -0.5 * x, atol=1e-9)  # channels are independent and linear


def test_command_filter_rate_and_acceleration_match_numerical_derivatives() -> None:
    """Reported rate is d/dt of the reported value, reported acceleration d/dt of the rate (central differences)."""
    w, dt = 40.0, 1e-3
    hist = _run_filter(w, 1.0, dt, 300, np.array([0.3, -0.2]))
    for ch in range(2):
        val, rate, acc = hist[:, 0, ch], hist[:, 1, ch], hist[:, 2, ch]
        num_rate = (val[2:] - val[:-2]) / (2 * dt)
        num_acc = (rate[2:] - rate[:-2]) / (2 * dt)
        np.testing.assert_allclose(rate[1:-1], num_rate, atol=2e-3 * np.max(np.abs(rate)))
        np.testing.assert_allclose(acc[1:-1], num_acc, atol=2e-3 * np.max(np.abs(acc)))


# ----------------------------------------------------------------------------------------------
# mixer

ROTOR = load_vehicle().rotor
ALLOC = allocation_matrix(ROTOR)
ALLOC_INV = np.linalg.inv(ALLOC)
T_MAX = ROTOR.max_rotor_thrust_n


def _mix(wrench: np.ndarray, ideal: bool = False) -> tuple[int, np.ndarray]:
    """(the mixer's MIX_* flags, the motor commands)."""
    out = np.full(4, -9.0)
    flags = laws.mix(np.asarray(wrench, dtype=float), ALLOC_INV, T_MAX, ideal, out)
    return flags, out


def _wrench_of(commands: np.ndarray) -> np.ndarray:
    """Wrench produced by normalized commands: thrust per rotor = max_rotor_thrust * command |command|."""
    return ALLOC @ (T_MAX * commands * np.abs(commands))


def test_mix_round_trip_unsaturated() -> None:
    """wrench -> motors -> allocation_matrix @ thrusts reproduces the wrench when nothing saturates."""
    wrench = np.array([10.3, 0.05, -0.03, 0.01])
    flags, cmd = _mix(wrench)
    assert flags == 0
    np.testing.assert_allclose(_wrench_of(cmd), wrench, rtol=1e-10, atol=1e-12)


def test_mix_px4_quad_x_motor_order() -> None:
    """PX4 quad-X: +roll raises the left rotors (2, 3), +pitch the front ones (1, 3), +yaw the CCW ones (1, 2)."""
    hover = _mix([10.0, 0.0, 0.0, 0.0])[1]
    for wrench, raised in (
        ([10.0, 0.1, 0.0, 0.0], [1, 2]),
        ([10.0, 0.0, 0.1, 0.0], [0, 2]),
        ([10.0, 0.0, 0.0, 0.02], [0, 1]),
    ):
        diff = _mix(wrench)[1] - hover
        lowered = [j for j in range(4) if j not in raised]
        assert np.all(diff[raised] > 0) and np.all(diff[lowered] < 0), (wrench, diff)


def test_mix_sacrifices_yaw_first_when_saturated() -> None:
    """A yaw torque that would saturate rotors is reduced; thrust, roll and pitch torques are kept."""
    wrench = np.array([10.0, 0.1, -0.05, 0.3])
    assert np.any((ALLOC_INV @ wrench > T_MAX) | (ALLOC_INV @ wrench < 0)), "the case must saturate"
    flags, cmd = _mix(wrench)
    assert flags == laws.MIX_YAW_REDUCED
    assert np.all((cmd >= 0) & (cmd <= 1))
    got = _wrench_of(cmd)
    np.testing.assert_allclose(got[:3], wrench[:3], rtol=1e-9, atol=1e-12)
    assert 0.0 < got[3] < wrench[3]


@settings(max_examples=300, deadline=None)
@given(
    f=st.floats(0.5, 24.0),
    tx=st.floats(-0.5, 0.5),
    ty=st.floats(-0.5, 0.5),
    tz=st.floats(-2.0, 2.0),
)
def test_mix_yaw_only_saturation_preserves_thrust_roll_pitch(f: float, tx: float, ty: float, tz: float) -> None:
    """Whenever thrust, roll and pitch alone fit the rotors, they are reproduced and |tau_z| only shrinks."""
    base = ALLOC_INV @ np.array([f, tx, ty, 0.0])
    if np.any(base < 0) or np.any(base > T_MAX):
        return
    flags, cmd = _mix([f, tx, ty, tz])
    assert flags in (0, laws.MIX_YAW_REDUCED)
    got = _wrench_of(cmd)
    np.testing.assert_allclose(got[:3], [f, tx, ty], rtol=1e-9, atol=1e-9)
    assert abs(got[3]) <= abs(tz) + 1e-12
    assert got[3] * tz >= -1e-24  # same sign (up to round-off)
    if abs(got[3]) < abs(tz) - 1e-9:  # yaw given up only as far as needed: some rotor sits at a limit
        thrust = T_MAX * cmd**2
        assert np.any((thrust <= 1e-9) | (thrust >= T_MAX - 1e-9))


@settings(max_examples=300, deadline=None)
@given(wrench=st.lists(st.floats(-1e6, 1e6), min_size=4, max_size=4))
def test_mix_commands_always_in_unit_interval(wrench: list[float]) -> None:
    """Non-ideal mixer: any finite wrench gives four finite commands in [0, 1]."""
    flags, cmd = _mix(wrench)
    assert not flags & laws.MIX_REFUSED
    assert np.all(np.isfinite(cmd))
    assert np.all((cmd >= 0.0) & (cmd <= 1.0))


@settings(max_examples=100, deadline=None)
@given(wrench=st.lists(st.floats(-50.0, 50.0), min_size=4, max_size=4))
def test_mix_ideal_round_trip_with_signed_thrust(wrench: list[float]) -> None:
    """Ideal mixer: nothing is clipped; the signed command reproduces any wrench, negative thrusts included."""
    flags, cmd = _mix(wrench, ideal=True)
    assert flags == 0
    np.testing.assert_allclose(_wrench_of(cmd), wrench, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("index", range(4))
@pytest.mark.parametrize("ideal", [False, True])
def test_mix_rejects_non_finite_wrench_and_leaves_output(bad: float, index: int, ideal: bool) -> None:
    """A non-finite wrench component returns MIX_REFUSED and leaves the motor commands untouched."""
    wrench = np.array([10.0, 0.01, 0.01, 0.0])
    wrench[index] = bad
    out = np.array([0.1, 0.2, 0.3, 0.4])
    assert laws.mix(wrench, ALLOC_INV, T_MAX, ideal, out) == laws.MIX_REFUSED
    np.testing.assert_array_equal(out, [0.1, 0.2, 0.3, 0.4])


@pytest.mark.parametrize(("ux", "uy", "want"), [(1.0, 0.0, "tilted"), (0.0, 0.0, "level"), (-2.0, 3.0, "tilted")])
def test_command_conversion_at_zero_thrust_gives_finite_tilt(ux: float, uy: float, want: str) -> None:
    """Issue 13: with ``thrust_min`` 0 (the config allows it) and a demand to fall at g or faster, F was clamped
    to 0 and then divided by: the tilt became inf or NaN (0 / 0) and went on to the attitude loop. At zero
    thrust no tilt makes a horizontal acceleration; the tilt keeps the demand's direction, clamped."""
    out = np.zeros(3)
    u = np.array([0.0, ux, uy, 2.0 * G])  # psi, x, y, z: u_z = 2 g asks for more than free fall
    laws.command_conversion(u, np.zeros(3), MASS, G, 0.0, THRUST_MAX, MAX_TILT, out)
    assert np.all(np.isfinite(out)) and out[0] == 0.0
    if want == "level":
        assert out[1] == 0.0 and out[2] == 0.0
    else:
        assert max(abs(out[1]), abs(out[2])) == pytest.approx(MAX_TILT)
        assert np.sign(out[2]) == -np.sign(ux) or ux == 0.0  # pitch forward (negative) for +x


# ----------------------------------------------------------------------------------------------
# issue 13: the limits act as PX4's do (a tilt cone; the mixer keeps roll and pitch first) and say so


def _tilt(phi: float, theta: float) -> float:
    """The thrust axis's angle from the vertical for ZYX (phi, theta)."""
    return math.acos(math.cos(phi) * math.cos(theta))


@settings(max_examples=200, deadline=None)
@given(ux=st.floats(-30.0, 30.0), uy=st.floats(-30.0, 30.0), psi=st.floats(-math.pi, math.pi))
def test_command_conversion_limits_the_tilt_as_a_cone_keeping_its_direction(ux: float, uy: float, psi: float) -> None:
    """The tilt is at most the limit whatever the direction (per axis it reached 48 deg at a 35 deg limit),
    and the limited thrust axis keeps the horizontal direction of (58)'s unlimited one."""
    out = np.zeros(3)
    flags = laws.command_conversion(np.array([psi, ux, uy, 0.0]), np.array([0.0, 0.0, psi]), MASS, G,
                                    THRUST_MIN, THRUST_MAX, MAX_TILT, out)  # fmt: skip
    phi, theta = out[1], out[2]
    assert _tilt(phi, theta) <= MAX_TILT + 1e-9
    # (58) at level attitude with F = m g (no vertical demand): the linearised angles, held to +-90 deg
    phi58 = float(np.clip(MASS * (-ux * math.sin(psi) + uy * math.cos(psi)) / (MASS * G), -math.pi / 2, math.pi / 2))
    theta58 = float(np.clip(-MASS * (ux * math.cos(psi) + uy * math.sin(psi)) / (MASS * G), -math.pi / 2, math.pi / 2))
    want = np.array([-math.cos(phi58) * math.sin(theta58), math.sin(phi58)])  # the thrust axis's horizontal part
    axis = np.array([-math.cos(phi) * math.sin(theta), math.sin(phi)])
    if np.linalg.norm(want) > 1e-6:
        assert float(want @ axis) / (np.linalg.norm(want) * np.linalg.norm(axis)) == pytest.approx(1.0, abs=1e-9)
    limited = _tilt(phi58, theta58) > MAX_TILT
    assert bool(flags & laws.CONV_TILT_LIMITED) == limited
    if not limited:
        assert (phi, theta) == pytest.approx((phi58, theta58), abs=1e-12)


def test_a_diagonal_demand_is_held_to_the_tilt_limit_not_to_it_on_each_axis() -> None:
    out = np.zeros(3)
    flags = laws.command_conversion(np.array([0.0, 20.0, 20.0, 0.0]), np.zeros(3), MASS, G, THRUST_MIN, THRUST_MAX,
                                    MAX_TILT, out)  # fmt: skip
    assert _tilt(out[1], out[2]) == pytest.approx(MAX_TILT, abs=1e-12)  # per axis: acos(cos^2 35 deg) = 48.0 deg
    assert flags == laws.CONV_TILT_LIMITED
    assert laws.command_conversion(np.array([0.0, 0.5, 0.0, -30.0]), np.zeros(3), MASS, G, THRUST_MIN, THRUST_MAX,
                                   MAX_TILT, out) == laws.CONV_THRUST_LIMITED  # fmt: skip


def test_mix_lowers_the_collective_before_it_touches_roll_and_pitch() -> None:
    """A rotor over its maximum: F comes down just enough and the roll and pitch torques are flown exactly
    (a per-rotor clip flew less roll than asked and did not say so)."""
    wrench = np.array([0.97 * 4 * T_MAX, 0.2, 0.1, 0.0])
    assert np.max(ALLOC_INV @ wrench) > T_MAX and np.min(ALLOC_INV @ wrench) > 0, "one side over the top only"
    flags, cmd = _mix(wrench)
    got = _wrench_of(cmd)
    assert flags == laws.MIX_COLLECTIVE_REDUCED
    np.testing.assert_allclose(got[1:3], wrench[1:3], rtol=1e-9)
    assert got[0] < wrench[0] and np.max(T_MAX * cmd**2) == pytest.approx(T_MAX, rel=1e-12)


def test_mix_scales_roll_and_pitch_together_when_a_rotor_would_go_below_zero() -> None:
    wrench = np.array([2.0, 0.6, -0.3, 0.0])
    assert np.min(ALLOC_INV @ wrench) < 0
    flags, cmd = _mix(wrench)
    got = _wrench_of(cmd)
    assert flags == laws.MIX_ROLL_PITCH_REDUCED
    assert got[0] == pytest.approx(wrench[0], rel=1e-9)  # the collective is kept
    assert got[1] / got[2] == pytest.approx(wrench[1] / wrench[2], rel=1e-9)  # the torque's direction too
    assert 0 < got[1] < wrench[1] and np.min(T_MAX * cmd**2) == pytest.approx(0.0, abs=1e-12)


@settings(max_examples=300, deadline=None)
@given(f=st.floats(0.0, 4 * 6.125), tx=st.floats(-3.0, 3.0), ty=st.floats(-3.0, 3.0), tz=st.floats(-1.0, 1.0))
def test_mix_never_turns_the_roll_pitch_torque_and_never_raises_the_collective(
    f: float, tx: float, ty: float, tz: float
) -> None:
    """Whatever saturates: the flown roll/pitch torque is the asked one scaled by [0, 1], F never exceeds the
    demand, and every reduction is flagged."""
    flags, cmd = _mix([f, tx, ty, tz])
    got = _wrench_of(cmd)
    assert not flags & laws.MIX_REFUSED
    assert got[0] <= f + 1e-9
    asked = np.array([tx, ty])
    if np.linalg.norm(asked) > 1e-6:  # below that the ratio is round-off (1e-17 N m of 1e-9 N m)
        k = float(got[1:3] @ asked) / float(asked @ asked)
        assert -1e-9 <= k <= 1 + 1e-9
        np.testing.assert_allclose(got[1:3], k * asked, atol=1e-7)
        if k < 1 - 1e-7:
            assert flags & laws.MIX_ROLL_PITCH_REDUCED
    if got[0] < f - 1e-7:
        assert flags & laws.MIX_COLLECTIVE_REDUCED
