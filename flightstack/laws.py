"""The control laws of the paper as pure compiled functions (no state of their own, no I/O).

Vectors follow the paper's ordering: xi = [psi, x, y, z] (28), eta = [phi, theta]. All angles in
rad, positions NED in m. Every function writes into caller-owned arrays so a tick allocates nothing.
The stateful pieces (UDE integrals, observer, command filter) live in arrays owned by
:class:`flightstack.vehicle.FlightStack` and are passed in explicitly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground import kinematics as kin
from ground.kernel_cache import invalidate_on_change
from ground.numerics import all_finite

PSI, X, Y, Z = 0, 1, 2, 3
PHI, THETA = 0, 1


@njit(cache=True)
def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi): yaw errors must not jump by 2 pi."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def formation_offset(L: float, dL: float, ddL: float, yaw: float, dyaw: float, ddyaw: float, out: np.ndarray) -> None:
    """Offset Delta, Delta', Delta'' (rows of out[3, 4]) of (31)-(33), or (35)-(37) with yaw = psi_1.

    Vehicle 2 sits at vehicle 1 + [0, L sin(yaw), -L cos(yaw), 0].
    """
    s, c = math.sin(yaw), math.cos(yaw)
    for k in range(3):
        out[k, PSI] = 0.0
        out[k, Z] = 0.0
    out[0, X] = L * s
    out[0, Y] = -L * c
    out[1, X] = L * dyaw * c + dL * s
    out[1, Y] = L * dyaw * s - dL * c
    out[2, X] = -L * dyaw * dyaw * s + L * ddyaw * c + 2.0 * dL * dyaw * c + ddL * s
    out[2, Y] = L * dyaw * dyaw * c + L * ddyaw * s + 2.0 * dL * dyaw * s - ddL * c


@njit(cache=True)
def tracking_term(
    u_d: np.ndarray,
    xi_d: np.ndarray,
    xi_d_dot: np.ndarray,
    xi: np.ndarray,
    xi_dot: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    out: np.ndarray,
) -> None:
    """(42)/(43): u_t = u_d + k_p (xi_d - xi) + k_d (xi_d' - xi'); channel 0 is an angle."""
    for k in range(out.shape[0]):
        e = xi_d[k] - xi[k]
        if k == 0:
            e = wrap_pi(e)
        out[k] = u_d[k] + kp[k] * e + kd[k] * (xi_d_dot[k] - xi_dot[k])


@njit(cache=True)
def cooperative_term(
    xi_peer: np.ndarray,
    xi_peer_dot: np.ndarray,
    xi: np.ndarray,
    xi_dot: np.ndarray,
    offset: np.ndarray,
    offset_sign: float,
    alpha: np.ndarray,
    beta: np.ndarray,
    out: np.ndarray,
) -> None:
    """(46) with offset_sign = -1 (vehicle 1, Delta_d) and (47) with +1 (vehicle 2, Delta_2).

    u_c = alpha (xi_peer - xi + s Delta) + beta (xi_peer' - xi' + s Delta').
    """
    for k in range(4):
        e = xi_peer[k] - xi[k] + offset_sign * offset[0, k]
        if k == PSI:
            e = wrap_pi(e)
        out[k] = alpha[k] * e + beta[k] * (xi_peer_dot[k] - xi_dot[k] + offset_sign * offset[1, k])


@njit(cache=True)
def ude_estimate(
    rate: np.ndarray, rate0: np.ndarray, integral: np.ndarray, t_const: np.ndarray, out: np.ndarray
) -> None:
    """(54): f_hat = (1/T) [xi'(t) - xi'(0) - int_0^t (u_t + u_c) dt] (the xi'(0) term keeps (52) exact
    for a non-zero initial rate)."""
    for k in range(out.shape[0]):
        out[k] = (rate[k] - rate0[k] - integral[k]) / t_const[k]


MIN_TILT_THRUST_G = 1e-6  # command_conversion: the tilt is computed with at least this fraction of m g
# command_conversion's flags: which limit it applied this tick
CONV_THRUST_LIMITED, CONV_TILT_LIMITED = 1, 2
HALF_PI = 0.5 * math.pi


@njit(cache=True)
def limit_tilt(phi: float, theta: float, tilt_max: float) -> tuple[float, float, bool]:
    """(phi, theta) with the thrust axis moved back onto the tilt cone if it lies outside it (PX4 limits
    the tilt of the thrust vector, not each Euler angle: per axis, 35 deg each is 48 deg combined).

    The ZYX thrust axis in the yaw frame is (cos phi sin theta, -sin phi, cos phi cos theta); its
    tilt is acos(cos phi cos theta). Outside the cone, the horizontal part keeps its direction.
    """
    hx, hy, v = math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(phi) * math.cos(theta)
    if v >= math.cos(tilt_max):
        return phi, theta, False
    h = math.sqrt(hx * hx + hy * hy)
    if h < 1e-12:  # upside down with no horizontal part: level is the only safe answer
        return 0.0, 0.0, True
    s, c = math.sin(tilt_max) / h, math.cos(tilt_max)
    hx, hy = hx * s, hy * s
    phi_l = math.asin(max(-1.0, min(1.0, -hy)))
    theta_l = math.atan2(hx, c)
    return phi_l, theta_l, True


@njit(cache=True)
def command_conversion(
    u_xi: np.ndarray,
    euler: np.ndarray,
    mass: float,
    g: float,
    thrust_min: float,
    thrust_max: float,
    max_tilt: float,
    out: np.ndarray,
) -> int:
    """(55)-(58): out = [F_qz [N], phi_d, theta_d] from the commanded accelerations u_x, u_y, u_z.

    Uses the linearised (58) as the paper does, then limits thrust and tilt; a saturated thrust is
    the value used for the tilt, so the achieved horizontal acceleration is what (25) predicts. The
    tilt is limited as a cone (``limit_tilt``), as PX4 and our offboard path do; the linearised angles
    are first held to +-90 deg, beyond which only their direction means anything. Returns the limits
    applied (CONV_THRUST_LIMITED | CONV_TILT_LIMITED), for the flight stack's counts.
    """
    phi, theta, psi = euler[0], euler[1], euler[2]
    cf = max(math.cos(phi), 0.2)
    ct = max(math.cos(theta), 0.2)
    F_demand = mass * (g - u_xi[Z]) / (cf * ct)
    F = min(max(F_demand, thrust_min), thrust_max)
    flags = 0 if F == F_demand else CONV_THRUST_LIMITED
    # the tilt's thrust: never 0 (thrust_min may be): at no thrust no tilt accelerates the vehicle, so the
    # tilt keeps the demand's direction and saturates at max_tilt below, finite (not 0 / 0 or inf)
    F_tilt = max(F, MIN_TILT_THRUST_G * mass * g)
    sp, cp = math.sin(psi), math.cos(psi)
    theta_d = -mass * (u_xi[X] * cp + u_xi[Y] * sp) / (F_tilt * cf)
    phi_d = -mass * (u_xi[X] * sp - u_xi[Y] * cp) / F_tilt
    phi_l, theta_l, limited = limit_tilt(
        min(max(phi_d, -HALF_PI), HALF_PI), min(max(theta_d, -HALF_PI), HALF_PI), max_tilt
    )
    out[0] = F
    out[1] = phi_l
    out[2] = theta_l
    return flags | CONV_TILT_LIMITED if limited else flags


@njit(cache=True)
def euler_rates(euler: np.ndarray, omega_b: np.ndarray, out: np.ndarray) -> None:
    """ZYX Euler-angle rates from body rates, (6) (the plant integrates the same kinematics)."""
    out[0], out[1], out[2] = kin.euler_rates(euler[0], euler[1], omega_b[0], omega_b[1], omega_b[2])


@njit(cache=True)
def command_filter_step(
    state: np.ndarray, target: np.ndarray, ad: np.ndarray, bd: np.ndarray, w2: float, two_zw: float, out: np.ndarray
) -> None:
    """Remark 3, numerical differentiation: a second-order filter x'' = w^2 (eta_d - x) - 2 z w x'.

    out[0, k], out[1, k], out[2, k] = filtered eta_d, its rate and acceleration for channel k; then
    the state advances one tick with the exact zero-order-hold discretisation (ad, bd).
    """
    for k in range(state.shape[0]):
        x0, x1 = state[k, 0], state[k, 1]
        out[0, k] = x0
        out[1, k] = x1
        out[2, k] = w2 * (target[k] - x0) - two_zw * x1
        state[k, 0] = ad[0, 0] * x0 + ad[0, 1] * x1 + bd[0] * target[k]
        state[k, 1] = ad[1, 0] * x0 + ad[1, 1] * x1 + bd[1] * target[k]


# mix's flags: what it did this tick (MIX_REFUSED: nothing, the wrench was not finite)
MIX_REFUSED, MIX_COLLECTIVE_REDUCED, MIX_ROLL_PITCH_REDUCED, MIX_YAW_REDUCED = 1, 2, 4, 8


@njit(cache=True)
def mix(
    wrench: np.ndarray,
    alloc_inv: np.ndarray,
    rotor_thrust_max: float,
    ideal: bool,
    out: np.ndarray,
) -> int:
    """Normalized motor commands (PX4 quad-X order, w = w_max * command) from [F, tau_x, tau_y, tau_z].

    Saturation is resolved in the order of PX4's mixer with airmode off
    (ControlAllocationSequentialDesaturation::mixAirmodeDisabled), never by clipping a rotor alone,
    which changed the roll and pitch torques silently:
    1. a rotor above its maximum: the collective F is reduced until it fits (never raised: no airmode);
    2. a rotor then below 0: the roll and pitch torques are scaled down together (their ratio kept);
    3. the yaw torque is given up as far as it does not fit in what is left.
    In the ideal model nothing is limited and negative thrust maps to a negative command.

    Returns the MIX_* flags of what was reduced (0: the wrench flown as asked). A wrench that is not
    finite returns MIX_REFUSED and leaves ``out`` untouched, so a NaN never reaches a motor.
    """
    for k in range(4):
        if not math.isfinite(wrench[k]):
            return MIX_REFUSED
    t = np.empty(4)
    col = np.empty(4)
    for j in range(4):
        t[j] = alloc_inv[j, 0] * wrench[0] + alloc_inv[j, 1] * wrench[1] + alloc_inv[j, 2] * wrench[2]
        col[j] = alloc_inv[j, 3] * wrench[3]
    flags = 0
    if not ideal:
        f = wrench[0]
        for j in range(4):  # 1. the collective: the largest F <= the demand at which no rotor exceeds its maximum
            if t[j] > rotor_thrust_max and alloc_inv[j, 0] > 0.0:
                f = min(f, wrench[0] - (t[j] - rotor_thrust_max) / alloc_inv[j, 0])
        if f < wrench[0]:
            for j in range(4):
                t[j] -= alloc_inv[j, 0] * (wrench[0] - f)
            flags |= MIX_COLLECTIVE_REDUCED
        k_rp = 1.0
        for j in range(4):  # 2. roll and pitch: the largest share of both that keeps every rotor >= 0
            c = alloc_inv[j, 0] * f
            if t[j] < 0.0:
                k_rp = min(k_rp, c / (c - t[j]) if c > 0.0 else 0.0)  # c + k (t - c) = 0
        if k_rp < 1.0:
            for j in range(4):
                c = alloc_inv[j, 0] * f
                t[j] = c + k_rp * (t[j] - c)
            flags |= MIX_ROLL_PITCH_REDUCED
        scale = 1.0  # 3. yaw: what fits in each rotor's remaining range
        for j in range(4):
            full = t[j] + col[j]
            if full > rotor_thrust_max and col[j] > 0.0:
                scale = min(scale, max(0.0, (rotor_thrust_max - t[j]) / col[j]))
            elif full < 0.0 and col[j] < 0.0:
                scale = min(scale, max(0.0, -t[j] / col[j]))
        if scale < 1.0:
            flags |= MIX_YAW_REDUCED
        for j in range(4):
            tj = min(max(t[j] + scale * col[j], 0.0), rotor_thrust_max)
            out[j] = math.sqrt(tj / rotor_thrust_max)
    else:
        for j in range(4):
            tj = t[j] + col[j]
            out[j] = math.copysign(math.sqrt(abs(tj) / rotor_thrust_max), tj)
    return flags


@njit(cache=True)
def attitude_step(
    filt: np.ndarray,
    eta_d: np.ndarray,
    filt_ad: np.ndarray,
    filt_bd: np.ndarray,
    filt_w2: float,
    filt_2zw: float,
    eta: np.ndarray,
    eta_dot: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    ude_on: bool,
    ude_rate0: np.ndarray,
    ude_int: np.ndarray,
    t_const: np.ndarray,
    dt: float,
    thrust: float,
    u_psi: float,
    inertia: np.ndarray,
    alloc_inv: np.ndarray,
    rotor_thrust_max: float,
    ideal: bool,
    eta_ref: np.ndarray,
    u_t: np.ndarray,
    f_hat: np.ndarray,
    u: np.ndarray,
    wrench: np.ndarray,
    motors: np.ndarray,
) -> int:
    """One attitude tick in one call: Remark 3's command filter, (43)/(45), UDE (54) for eta,
    (40), tau = J u (26) and the mixer. Returns the mixer's MIX_* flags (MIX_REFUSED: a non-finite
    wrench, the motors untouched)."""
    command_filter_step(filt, eta_d, filt_ad, filt_bd, filt_w2, filt_2zw, eta_ref)
    tracking_term(eta_ref[2], eta_ref[0], eta_ref[1], eta, eta_dot, kp, kd, u_t)
    if ude_on:
        ude_estimate(eta_dot, ude_rate0, ude_int, t_const, f_hat)
    for k in range(2):
        ude_int[k] += u_t[k] * dt
        u[k] = u_t[k] - f_hat[k]
    wrench[0] = thrust
    wrench[1] = inertia[0] * u[0]
    wrench[2] = inertia[1] * u[1]
    wrench[3] = inertia[2] * u_psi
    return mix(wrench, alloc_inv, rotor_thrust_max, ideal, motors)


@njit(cache=True)
def ingest(
    pos: np.ndarray,
    vel: np.ndarray,
    euler: np.ndarray,
    omega_b: np.ndarray,
    xi: np.ndarray,
    xi_dot: np.ndarray,
    eta: np.ndarray,
    eta_dot: np.ndarray,
    euler_dot: np.ndarray,
) -> bool:
    """Measurements -> xi, xi', eta, eta' of (28); False (nothing written) if any value is not finite."""
    if not all_finite(pos, vel, euler, omega_b):
        return False
    euler_rates(euler, omega_b, euler_dot)
    xi[0] = euler[2]
    xi_dot[0] = euler_dot[2]
    for k in range(3):
        xi[1 + k] = pos[k]
        xi_dot[1 + k] = vel[k]
    for k in range(2):
        eta[k] = euler[k]
        eta_dot[k] = euler_dot[k]
    return True


@njit(cache=True)
def robust_input(
    ude_on: bool,
    xi_dot: np.ndarray,
    ude_rate0: np.ndarray,
    ude_int: np.ndarray,
    t_const: np.ndarray,
    dt: float,
    u_t: np.ndarray,
    u_c: np.ndarray,
    f_hat: np.ndarray,
    u: np.ndarray,
) -> None:
    """(54) then (39): u = u_t + u_c - f_hat, and the UDE integral of u_t + u_c advances one tick."""
    if ude_on:
        ude_estimate(xi_dot, ude_rate0, ude_int, t_const, f_hat)
    for k in range(4):
        s = u_t[k] + u_c[k]
        ude_int[k] += s * dt
        u[k] = s - f_hat[k]


@njit(cache=True)
def body_to_ned(euler: np.ndarray, v_b: np.ndarray, out: np.ndarray) -> None:
    """out = R_B^I(euler) v_b with R of (4): a body-frame vector (e.g. V^B) in NED."""
    R = np.empty((3, 3))
    kin.rot_body_to_ned(euler[0], euler[1], euler[2], R)
    for k in range(3):
        out[k] = R[k, 0] * v_b[0] + R[k, 1] * v_b[1] + R[k, 2] * v_b[2]


invalidate_on_change(__name__)  # the njit functions above compile in other modules: see ground.kernel_cache
