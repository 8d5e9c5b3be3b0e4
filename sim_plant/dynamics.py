"""Numba kernels of the coupled two-quadrotor / Y-cable / payload physics.

Pure functions over flat float64 arrays so that one RK4 step of the whole system is a single
compiled call. Layout of the state vector ``y`` (all SI, NED, z down):

=========  ==========================================================
index      meaning
=========  ==========================================================
16*i+0..2  quadrotor i position in NED [m]                       (1)-(4)
16*i+3..5  quadrotor i body-frame velocity V^B [m/s]              (1)
16*i+6..8  ZYX Euler angles phi, theta, psi [rad]                 (6)
16*i+9..11 body rates omega^B [rad/s]                             (5)
16*i+12..15 rotor speeds of PX4 quad-X motors 1..4 [rad/s]
32..35     payload swing alpha, beta [rad] and their rates [rad/s]
=========  ==========================================================

The payload model follows Section 2.3 of the paper (massless cables and knot, so the payload, the
knot and both vehicles are coplanar) but is derived by Lagrange-d'Alembert for arbitrary vehicle
motion, which corrects (16) and generalises (16)-(22); see docs/model.md.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground.airframe import MOTOR_DIR_X, MOTOR_DIR_Y, MOTOR_SPIN_SIGN, MOTOR_YAW_SIGN
from ground.kinematics import euler_rates, rot_body_to_ned

# --- state layout -------------------------------------------------------------------------------
QUAD_STRIDE = 16
POS, VEL_B, EUL, OMEGA_B, ROTOR = 0, 3, 6, 9, 12
PAYLOAD = 32
STATE_SIZE = 36

# --- parameter vector layout -----------------------------------------------------------------
P_MQ, P_MP, P_L, P_LQ = 0, 1, 2, 3
P_JX, P_JY, P_JZ, P_JR = 4, 5, 6, 7
P_KDRAG, P_G = 8, 9
P_ARM, P_KF, P_KM, P_WMAX, P_TAU_M = 10, 11, 12, 13, 14
P_IDEAL, P_RELEASED, P_FIX_QUADS, P_KDRAG_P = 15, 16, 17, 18
P_WIND = 19  # 19..21: the air's velocity, NED [m/s] (drag acts on the velocity relative to it)
# P_MQ, P_JX..P_JZ, P_KDRAG, P_KF, P_KM are vehicle 1's; vehicle 2's own values (a mismatch may make the two
# vehicles differ) follow at P_V2 + these offsets
P_V2 = 22
V_MQ, V_JX, V_JY, V_JZ, V_KDRAG, V_KF, V_KM = 0, 1, 2, 3, 4, 5, 6
PARAM_SIZE = 29
VEHICLE_PARAMS = (
    (P_MQ, V_MQ),
    (P_JX, V_JX),
    (P_JY, V_JY),
    (P_JZ, V_JZ),
    (P_KDRAG, V_KDRAG),
    (P_KF, V_KF),
    (P_KM, V_KM),
)

# --- per-evaluation diagnostics written by the derivative ----------------------------------
D_TENSION = 0  # T_p [N], positive when taut
D_CABLE1 = 1  # 1..3: cable force on vehicle 1, NED [N]
D_CABLE2 = 4  # 4..6: cable force on vehicle 2, NED [N]
D_PAYLOAD_POS = 7  # 7..9
D_PAYLOAD_VEL = 10  # 10..12
D_ACC1 = 13  # 13..15: inertial acceleration of vehicle 1
D_ACC2 = 16  # 16..18
D_DRAG1 = 19  # 19..21: air drag on vehicle 1, NED [N]
D_DRAG2 = 22  # 22..24
DIAG_SIZE = 25

# --- rk4_steps status, and payload_kinematics' geometry status ----------------------------------
STATUS_OK, STATUS_NON_FINITE, STATUS_CABLE_LIMIT = 0, 1, 2
STATUS_COINCIDENT = 3  # the vehicles at one point: the line AB, and so the frame L_1, is undefined
STATUS_STACKED = 4  # one vehicle straight above the other: the heading delta of AB is undefined
STATUS_PAYLOAD_AT_KNOT = 5  # r = c + l cos(beta) = 0: the payload on the line AB, alpha undefined
# A geometry this close to a singularity is outside the model's domain (relative to the lengths
# involved); the kernels stop there instead of dividing by a vanishing quantity.
GEOMETRY_EPS = 1e-6


@njit(cache=True)
def vehicle_param(prm: np.ndarray, i: int, p1: int, v2: int) -> float:
    """Vehicle i's (0 or 1) value of a per-vehicle parameter: vehicle 1's at p1, vehicle 2's at P_V2 + v2."""
    return prm[p1] if i == 0 else prm[P_V2 + v2]


@njit(cache=True)
def rotor_thrusts(w: np.ndarray, kf: float, out: np.ndarray) -> None:
    """Per-rotor thrust k_f*w*|w| [N] (the signed form only matters in the ideal model)."""
    for j in range(4):
        out[j] = kf * w[j] * abs(w[j])


@njit(cache=True)
def payload_kinematics(
    P1: np.ndarray,
    P2: np.ndarray,
    V1: np.ndarray,
    V2: np.ndarray,
    alpha: float,
    beta: float,
    dalpha: float,
    dbeta: float,
    l: float,
    lq: float,
    out: np.ndarray,
) -> int:
    """Payload position/velocity and the affine map of its acceleration (docs/model.md, K1-K6).

    The payload sits at p = O + R_F(delta, gamma) p_F(alpha, beta, L) with O the vehicles' midpoint,
    R_F the frame L_1 (y along AB towards vehicle 1, z perpendicular to AB in the vertical plane,
    down) and p_F = [r sin a, -l sin b, r cos a], r = sqrt(lq^2 - L^2/4) + l cos b, (14)-(15).
    Its acceleration is exactly  p'' = JP1 P1'' + JP2 P2'' + Ja a'' + Jb b'' + h.

    ``out`` (length 46) receives: p[0:3], v_p[3:6], n_c[6:9] (unit, payload to knot), Ja[9:12],
    Jb[12:15], JP1[15:24] (row-major 3x3), JP2[24:33], h[33:36], L[36], delta[37], gamma[38],
    lambda/2 [39], r [40].

    Returns STATUS_OK, or the reason the geometry is outside the model's domain (STATUS_COINCIDENT,
    STATUS_STACKED, STATUS_CABLE_LIMIT, STATUS_PAYLOAD_AT_KNOT; non-finite inputs give
    STATUS_NON_FINITE): then ``out`` is left as it was and nothing is divided by a vanishing length.
    """
    dx = P1[0] - P2[0]
    dy = P1[1] - P2[1]
    dz = P1[2] - P2[2]
    L = math.sqrt(dx * dx + dy * dy + dz * dz)
    if not (math.isfinite(L) and math.isfinite(alpha) and math.isfinite(beta)):
        return STATUS_NON_FINITE
    if L <= GEOMETRY_EPS * lq:
        return STATUS_COINCIDENT
    if L >= 2.0 * lq * (1.0 - GEOMETRY_EPS):
        return STATUS_CABLE_LIMIT
    nx, ny, nz = dx / L, dy / L, dz / L
    cg = math.sqrt(nx * nx + ny * ny)
    if cg <= GEOMETRY_EPS:
        return STATUS_STACKED
    c = math.sqrt(lq * lq - 0.25 * L * L)  # knot below the midpoint, (15)
    r = c + l * math.cos(beta)
    if r <= GEOMETRY_EPS * (lq + l):
        return STATUS_PAYLOAD_AT_KNOT
    sg = nz
    delta = math.atan2(-nx, ny)
    cd, sd = math.cos(delta), math.sin(delta)
    # frame L_1 axes in NED: x1 = R_z(delta) e_x, y1 = n, z1 = R_z(delta) [0, -sg, cg]
    x1 = (cd, sd, 0.0)
    y1 = (nx, ny, nz)
    z1 = (sd * sg, -cd * sg, cg)

    ddx = V1[0] - V2[0]
    ddy = V1[1] - V2[1]
    ddz = V1[2] - V2[2]
    # d' expressed in F: v_F = (-L cg delta', L', L gamma')
    vfx = x1[0] * ddx + x1[1] * ddy
    vfy = y1[0] * ddx + y1[1] * ddy + y1[2] * ddz
    vfz = z1[0] * ddx + z1[1] * ddy + z1[2] * ddz
    Ld = vfy
    dd = -vfx / (L * cg)  # delta'
    gd = vfz / L  # gamma'
    # frame angular velocity in F coordinates
    wx, wy, wz = gd, dd * sg, dd * cg
    # bias part (d'' = 0) of v_F' = R_F^T d'' - w x v_F
    bvx = -(wy * vfz - wz * vfy)
    bvy = -(wz * vfx - wx * vfz)
    bvz = -(wx * vfy - wy * vfx)
    Ldd_b = bvy
    gdd_b = (bvz - Ld * gd) / L
    ddd_b = -(bvx + Ld * cg * dd - L * sg * gd * dd) / (L * cg)
    # bias part of the frame's angular acceleration (in F)
    awx = gdd_b
    awy = ddd_b * sg + dd * gd * cg
    awz = ddd_b * cg - dd * gd * sg

    # payload in F (c and r are computed above)
    c_L = -L / (4.0 * c)
    c_LL = -1.0 / (4.0 * c) - L * L / (16.0 * c * c * c)
    sa, ca = math.sin(alpha), math.cos(alpha)
    sb, cb = math.sin(beta), math.cos(beta)
    pfx, pfy, pfz = r * sa, -l * sb, r * ca
    # partial derivatives of p_F
    pa = (r * ca, 0.0, -r * sa)
    pb = (-l * sb * sa, -l * cb, -l * sb * ca)
    pL = (c_L * sa, 0.0, c_L * ca)
    # relative velocity in F
    rd = -l * sb * dbeta + c_L * Ld
    vrx = pa[0] * dalpha + pb[0] * dbeta + pL[0] * Ld
    vry = pb[1] * dbeta
    vrz = pa[2] * dalpha + pb[2] * dbeta + pL[2] * Ld
    # bias of relative acceleration in F (alpha'' = beta'' = 0, L'' = its bias part)
    rdd_b = -l * cb * dbeta * dbeta + c_L * Ldd_b + c_LL * Ld * Ld
    arx = rdd_b * sa + 2.0 * rd * ca * dalpha - r * sa * dalpha * dalpha
    ary = l * sb * dbeta * dbeta
    arz = rdd_b * ca - 2.0 * rd * sa * dalpha - r * ca * dalpha * dalpha
    # w x p_F, w x (w x p_F), 2 w x v_rel, aw x p_F
    wpx = wy * pfz - wz * pfy
    wpy = wz * pfx - wx * pfz
    wpz = wx * pfy - wy * pfx
    wwpx = wy * wpz - wz * wpy
    wwpy = wz * wpx - wx * wpz
    wwpz = wx * wpy - wy * wpx
    cvx = 2.0 * (wy * vrz - wz * vry)
    cvy = 2.0 * (wz * vrx - wx * vrz)
    cvz = 2.0 * (wx * vry - wy * vrx)
    apx = awy * pfz - awz * pfy
    apy = awz * pfx - awx * pfz
    apz = awx * pfy - awy * pfx
    hfx = apx + wwpx + cvx + arx
    hfy = apy + wwpy + cvy + ary
    hfz = apz + wwpz + cvz + arz

    # rotate F -> NED: v_N = x1*v0 + y1*v1 + z1*v2
    for k in range(3):
        rho_k = x1[k] * pfx + y1[k] * pfy + z1[k] * pfz
        out[k] = 0.5 * (P1[k] + P2[k]) + rho_k
        out[3 + k] = 0.5 * (V1[k] + V2[k]) + x1[k] * (wpx + vrx) + y1[k] * (wpy + vry) + z1[k] * (wpz + vrz)
        out[6 + k] = -(x1[k] * cb * sa - y1[k] * sb + z1[k] * cb * ca)
        out[9 + k] = x1[k] * pa[0] + z1[k] * pa[2]
        out[12 + k] = x1[k] * pb[0] + y1[k] * pb[1] + z1[k] * pb[2]
        out[33 + k] = x1[k] * hfx + y1[k] * hfy + z1[k] * hfz

    # dp/dd = (e_z x rho) d(delta)/dd + (x1 x rho) d(gamma)/dd + R_F p_L dL/dd
    rho0 = x1[0] * pfx + y1[0] * pfy + z1[0] * pfz
    rho1 = x1[1] * pfx + y1[1] * pfy + z1[1] * pfz
    rho2 = x1[2] * pfx + y1[2] * pfy + z1[2] * pfz
    ez_x_rho = (-rho1, rho0, 0.0)
    x1_x_rho = (x1[1] * rho2 - x1[2] * rho1, x1[2] * rho0 - x1[0] * rho2, x1[0] * rho1 - x1[1] * rho0)
    pLn = (x1[0] * pL[0] + z1[0] * pL[2], x1[1] * pL[0] + z1[1] * pL[2], x1[2] * pL[0] + z1[2] * pL[2])
    inv_Lcg = 1.0 / (L * cg)
    for a in range(3):
        for b in range(3):
            dpdd = -ez_x_rho[a] * x1[b] * inv_Lcg + x1_x_rho[a] * z1[b] / L + pLn[a] * y1[b]
            eye = 0.5 if a == b else 0.0
            out[15 + 3 * a + b] = eye + dpdd
            out[24 + 3 * a + b] = eye - dpdd
    out[36] = L
    out[37] = delta
    out[38] = math.asin(sg)
    out[39] = math.asin(min(1.0, 0.5 * L / lq))
    out[40] = r
    return STATUS_OK


@njit(cache=True)
def derivative(y: np.ndarray, w_cmd: np.ndarray, prm: np.ndarray, dy: np.ndarray, diag: np.ndarray) -> int:
    """dy/dt of the whole system for rotor-speed commands w_cmd[8] (vehicle 1 then 2) [rad/s].

    Returns the payload geometry's status (payload_kinematics). Outside the domain, with the payload
    attached, dy and diag are not meaningful and the caller must not use them. After the release the
    payload carries no force, so a geometry the model cannot describe only makes the (notional)
    payload position and velocity NaN; the status is then STATUS_OK.
    """
    mp = prm[P_MP]
    g = prm[P_G]
    mqs = np.empty(2)
    released = prm[P_RELEASED] > 0.5
    fix_bits = int(prm[P_FIX_QUADS] + 0.5)  # bit i: vehicle i held still (a launch stand)
    R = np.empty((2, 3, 3))
    Fapp = np.zeros((2, 3))  # applied inertial force without the cable [N]
    drag = np.zeros((2, 3))
    V_ned = np.zeros((2, 3))
    thrust = np.empty(4)
    for i in range(2):
        o = QUAD_STRIDE * i
        mq = vehicle_param(prm, i, P_MQ, V_MQ)
        mqs[i] = mq
        kdrag = vehicle_param(prm, i, P_KDRAG, V_KDRAG)
        rot_body_to_ned(y[o + EUL], y[o + EUL + 1], y[o + EUL + 2], R[i])
        for k in range(3):
            V_ned[i, k] = R[i, k, 0] * y[o + VEL_B] + R[i, k, 1] * y[o + VEL_B + 1] + R[i, k, 2] * y[o + VEL_B + 2]
        rotor_thrusts(y[o + ROTOR : o + ROTOR + 4], vehicle_param(prm, i, P_KF, V_KF), thrust)
        F = thrust[0] + thrust[1] + thrust[2] + thrust[3]
        ax = V_ned[i, 0] - prm[P_WIND]
        ay = V_ned[i, 1] - prm[P_WIND + 1]
        az = V_ned[i, 2] - prm[P_WIND + 2]
        speed = math.sqrt(ax * ax + ay * ay + az * az)  # airspeed: the velocity relative to the air
        for k in range(3):
            # thrust along -z_B, gravity, air drag (3) on the air-relative velocity
            drag[i, k] = -0.5 * kdrag * speed * (V_ned[i, k] - prm[P_WIND + k])
            Fapp[i, k] = -F * R[i, k, 2] + drag[i, k]
        Fapp[i, 2] += mq * g

    acc = np.zeros((2, 3))
    cable = np.zeros((2, 3))
    pk = np.empty(46)
    P1 = y[0:3]
    P2 = y[QUAD_STRIDE : QUAD_STRIDE + 3]
    alpha, beta, dalpha, dbeta = y[PAYLOAD], y[PAYLOAD + 1], y[PAYLOAD + 2], y[PAYLOAD + 3]
    geometry = payload_kinematics(P1, P2, V_ned[0], V_ned[1], alpha, beta, dalpha, dbeta, prm[P_L], prm[P_LQ], pk)
    if geometry != STATUS_OK:
        if not released:
            return geometry
        pk[0:6] = np.nan
    Tp = 0.0
    if released:
        for i in range(2):
            for k in range(3):
                acc[i, k] = 0.0 if (fix_bits >> i) & 1 else Fapp[i, k] / mqs[i]
        dy[PAYLOAD : PAYLOAD + 4] = 0.0
    else:
        rel_p = np.empty(3)  # the payload's velocity relative to the air
        for k in range(3):
            rel_p[k] = pk[3 + k] - prm[P_WIND + k]
        speed_p = math.sqrt(rel_p[0] ** 2 + rel_p[1] ** 2 + rel_p[2] ** 2)
        b = np.empty(3)
        w = np.empty(3)
        g1 = np.empty(3)
        g2 = np.empty(3)
        for k in range(3):  # g_i = JP_i^T n_c: cable force direction on vehicle i per newton of T_p
            g1[k] = pk[15 + k] * pk[6] + pk[18 + k] * pk[7] + pk[21 + k] * pk[8]
            g2[k] = pk[24 + k] * pk[6] + pk[27 + k] * pk[7] + pk[30 + k] * pk[8]
        r0 = 0.0 if fix_bits & 1 else mp / mqs[0]  # a held vehicle does not move with the cable's pull
        r1 = 0.0 if fix_bits & 2 else mp / mqs[1]
        for k in range(3):
            # b = G + F_Dp - m_p h - (m_p/m_q) sum_i JP_i F_i ; w = n_c + (m_p/m_q) sum_i JP_i g_i
            jf = 0.0
            jg = 0.0
            for m in range(3):
                jf += r0 * pk[15 + 3 * k + m] * Fapp[0, m] + r1 * pk[24 + 3 * k + m] * Fapp[1, m]
                jg += r0 * pk[15 + 3 * k + m] * g1[m] + r1 * pk[24 + 3 * k + m] * g2[m]
            b[k] = -0.5 * prm[P_KDRAG_P] * speed_p * rel_p[k] - mp * pk[33 + k] - jf
            w[k] = pk[6 + k] + jg
        b[2] += mp * g
        ncb = pk[6] * b[0] + pk[7] * b[1] + pk[8] * b[2]
        ncw = pk[6] * w[0] + pk[7] * w[1] + pk[8] * w[2]
        Tp = -ncb / ncw
        ja2 = pk[9] ** 2 + pk[10] ** 2 + pk[11] ** 2
        jb2 = pk[12] ** 2 + pk[13] ** 2 + pk[14] ** 2
        ra = 0.0
        rb = 0.0
        for k in range(3):
            s = b[k] + Tp * w[k]
            ra += pk[9 + k] * s
            rb += pk[12 + k] * s
        dy[PAYLOAD] = dalpha
        dy[PAYLOAD + 1] = dbeta
        dy[PAYLOAD + 2] = ra / (mp * ja2)
        dy[PAYLOAD + 3] = rb / (mp * jb2)
        for k in range(3):
            cable[0, k] = -Tp * g1[k]
            cable[1, k] = -Tp * g2[k]
            for i in range(2):
                acc[i, k] = 0.0 if (fix_bits >> i) & 1 else (Fapp[i, k] + cable[i, k]) / mqs[i]

    Jr = prm[P_JR]
    arm = prm[P_ARM]
    ideal = prm[P_IDEAL] > 0.5
    for i in range(2):
        o = QUAD_STRIDE * i
        Jx = vehicle_param(prm, i, P_JX, V_JX)
        Jy = vehicle_param(prm, i, P_JY, V_JY)
        Jz = vehicle_param(prm, i, P_JZ, V_JZ)
        kf = vehicle_param(prm, i, P_KF, V_KF)
        km = vehicle_param(prm, i, P_KM, V_KM)
        u, v, wv = y[o + VEL_B], y[o + VEL_B + 1], y[o + VEL_B + 2]
        p, q, rr = y[o + OMEGA_B], y[o + OMEGA_B + 1], y[o + OMEGA_B + 2]
        phi, theta = y[o + EUL], y[o + EUL + 1]
        Ri = R[i]
        fixed = (fix_bits >> i) & 1 == 1
        # position kinematics and (1) written as V^B' = R^T a - omega x V^B
        for k in range(3):
            dy[o + POS + k] = 0.0 if fixed else V_ned[i, k]
        ab0 = Ri[0, 0] * acc[i, 0] + Ri[1, 0] * acc[i, 1] + Ri[2, 0] * acc[i, 2]
        ab1 = Ri[0, 1] * acc[i, 0] + Ri[1, 1] * acc[i, 1] + Ri[2, 1] * acc[i, 2]
        ab2 = Ri[0, 2] * acc[i, 0] + Ri[1, 2] * acc[i, 1] + Ri[2, 2] * acc[i, 2]
        if fixed:
            dy[o + VEL_B : o + VEL_B + 3] = 0.0
        else:
            dy[o + VEL_B] = ab0 + v * rr - wv * q
            dy[o + VEL_B + 1] = ab1 + wv * p - u * rr
            dy[o + VEL_B + 2] = ab2 + u * q - v * p
        # Euler kinematics (6)
        dy[o + EUL], dy[o + EUL + 1], dy[o + EUL + 2] = euler_rates(phi, theta, p, q, rr)
        # rotor torques (quad-X) and gyroscopic term, (5)
        rotor_thrusts(y[o + ROTOR : o + ROTOR + 4], kf, thrust)
        tx = 0.0
        ty = 0.0
        tz = 0.0
        Om = 0.0
        for j in range(4):
            tx -= arm * MOTOR_DIR_Y[j] * thrust[j]
            ty += arm * MOTOR_DIR_X[j] * thrust[j]
            tz += MOTOR_YAW_SIGN[j] * (km / kf) * thrust[j]
            Om += MOTOR_SPIN_SIGN[j] * y[o + ROTOR + j]
        if fixed:
            dy[o + OMEGA_B : o + OMEGA_B + 3] = 0.0
            dy[o + EUL : o + EUL + 3] = 0.0
        else:
            dy[o + OMEGA_B] = (tx + (Jy - Jz) * q * rr - Jr * q * Om) / Jx
            dy[o + OMEGA_B + 1] = (ty + (Jz - Jx) * p * rr + Jr * p * Om) / Jy
            dy[o + OMEGA_B + 2] = (tz + (Jx - Jy) * p * q) / Jz
        # first-order motor lag; the ideal model sets the speed directly between steps
        for j in range(4):
            dy[o + ROTOR + j] = 0.0 if ideal else (w_cmd[4 * i + j] - y[o + ROTOR + j]) / prm[P_TAU_M]

    diag[D_TENSION] = Tp
    for k in range(3):
        diag[D_CABLE1 + k] = cable[0, k]
        diag[D_CABLE2 + k] = cable[1, k]
        diag[D_PAYLOAD_POS + k] = pk[k]
        diag[D_PAYLOAD_VEL + k] = pk[3 + k]
        diag[D_ACC1 + k] = acc[0, k]
        diag[D_ACC2 + k] = acc[1, k]
        diag[D_DRAG1 + k] = drag[0, k]
        diag[D_DRAG2 + k] = drag[1, k]
    return STATUS_OK


@njit(cache=True)
def rk4_steps(
    y: np.ndarray, w_cmd: np.ndarray, prm: np.ndarray, dt: float, n: int, diag: np.ndarray
) -> tuple[float, int]:
    """Advance y in place by n fixed RK4 steps of dt with rotor commands held.

    Returns (min T_p seen, status): status STATUS_OK, or why a step would leave the model's domain:
    STATUS_NON_FINITE, or a geometry status of payload_kinematics (the vehicles 2 l_q apart, at one
    point or stacked, the payload on the line AB), checked at every RK stage, since a stage's state
    can leave the domain when the step's ends do not. Then y is left at the last good step. ``diag``
    holds the diagnostics of the final state (of the last good one after a fault).
    """
    k1 = np.empty(STATE_SIZE)
    k2 = np.empty(STATE_SIZE)
    k3 = np.empty(STATE_SIZE)
    k4 = np.empty(STATE_SIZE)
    tmp = np.empty(STATE_SIZE)
    d = np.empty(DIAG_SIZE)
    min_tp = np.inf
    if prm[P_IDEAL] > 0.5:
        for i in range(2):
            for j in range(4):
                y[QUAD_STRIDE * i + ROTOR + j] = w_cmd[4 * i + j]
    status = derivative(y, w_cmd, prm, k1, d)  # the start must be inside the domain too
    for _ in range(n):
        if status != STATUS_OK:
            break
        if d[D_TENSION] < min_tp:
            min_tp = d[D_TENSION]
        for m in range(STATE_SIZE):
            tmp[m] = y[m] + 0.5 * dt * k1[m]
        status = derivative(tmp, w_cmd, prm, k2, d)
        if status != STATUS_OK:
            break
        for m in range(STATE_SIZE):
            tmp[m] = y[m] + 0.5 * dt * k2[m]
        status = derivative(tmp, w_cmd, prm, k3, d)
        if status != STATUS_OK:
            break
        for m in range(STATE_SIZE):
            tmp[m] = y[m] + dt * k3[m]
        status = derivative(tmp, w_cmd, prm, k4, d)
        if status != STATUS_OK:
            break
        for m in range(STATE_SIZE):
            tmp[m] = y[m] + dt / 6.0 * (k1[m] + 2.0 * k2[m] + 2.0 * k3[m] + k4[m])
        for m in range(STATE_SIZE):
            if not math.isfinite(tmp[m]):
                status = STATUS_NON_FINITE
        if status != STATUS_OK:
            break
        # the new state's own derivative is the next step's k1 (the same call the old loop made)
        status = derivative(tmp, w_cmd, prm, k1, d)
        if status != STATUS_OK:
            break
        y[:] = tmp
    if status == STATUS_OK:
        diag[:] = d  # the last evaluation was at y itself
    elif derivative(y, w_cmd, prm, k1, diag) != STATUS_OK:  # the last good state's diagnostics
        return min_tp, status  # the start itself was outside the domain: diag left as it was
    if diag[D_TENSION] < min_tp:
        min_tp = diag[D_TENSION]
    return min_tp, status


@njit(cache=True)
def read_vehicle(
    y: np.ndarray, i: int, pos: np.ndarray, vel_ned: np.ndarray, euler: np.ndarray, omega: np.ndarray
) -> None:
    """Copy vehicle i's position, NED velocity (R V^B), Euler angles and body rates out of y."""
    o = QUAD_STRIDE * i
    R = np.empty((3, 3))
    rot_body_to_ned(y[o + EUL], y[o + EUL + 1], y[o + EUL + 2], R)
    for k in range(3):
        pos[k] = y[o + POS + k]
        euler[k] = y[o + EUL + k]
        omega[k] = y[o + OMEGA_B + k]
        vel_ned[k] = R[k, 0] * y[o + VEL_B] + R[k, 1] * y[o + VEL_B + 1] + R[k, 2] * y[o + VEL_B + 2]


@njit(cache=True)
def commands_to_speeds(commands: np.ndarray, w_cmd: np.ndarray, i: int, w_max: float, ideal: bool) -> None:
    """Rotor speed commands w = w_max * c of vehicle i; c clipped to [0, 1] unless ideal, NaN -> 0."""
    for j in range(4):
        c = commands[j]
        if not math.isfinite(c):
            c = 0.0
        if not ideal:
            c = min(max(c, 0.0), 1.0)
        w_cmd[4 * i + j] = w_max * c


@njit(cache=True)
def truth_row(y: np.ndarray, diag: np.ndarray, prm: np.ndarray, out: np.ndarray) -> None:
    """Ground truth for logging: pos1, pos2, euler1, euler2, vel1, vel2 (NED), alpha, beta, T_p,
    payload position, L, and each vehicle's true translational disturbance (cable + drag)/m_q."""
    scratch = np.empty((3, 3))
    read_vehicle(y, 0, out[0:3], out[12:15], out[6:9], scratch[0])
    read_vehicle(y, 1, out[3:6], out[15:18], out[9:12], scratch[1])
    out[18] = y[PAYLOAD]
    out[19] = y[PAYLOAD + 1]
    out[20] = diag[D_TENSION]
    for k in range(3):
        out[21 + k] = diag[D_PAYLOAD_POS + k]
        out[27 + k] = (diag[D_CABLE1 + k] + diag[D_DRAG1 + k]) / prm[P_MQ]
        out[30 + k] = (diag[D_CABLE2 + k] + diag[D_DRAG2 + k]) / prm[P_V2 + V_MQ]
    out[24] = math.sqrt(
        (y[0] - y[QUAD_STRIDE]) ** 2 + (y[1] - y[QUAD_STRIDE + 1]) ** 2 + (y[2] - y[QUAD_STRIDE + 2]) ** 2
    )
    out[25] = 0.0
    out[26] = 0.0
