"""The plant checked against physics: conservation laws, small-swing periods, statics, Newton's laws at
the massless knot and on the payload, the paper's equations (16)-(22) in the level case, slack and
release, and the order of the RK4 integrator.

Every expected value here is computed from the physics (geometry of Section 2.3, Newton, Lagrange,
energy and momentum) inside this file, never read back from the plant's own helpers. NED frame, z down.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ground.config import VehicleParams, load_vehicle
from sim_plant import dynamics as dyn
from sim_plant.plant import Plant, param_vector

VP = load_vehicle()
MQ = VP.mass_kg
MP = VP.payload_mass_kg
L_LOW = VP.lower_cable_m  # l: knot to payload
LQ = VP.upper_cable_m  # l_q: knot to each vehicle
G = VP.gravity_m_s2
EZ = np.array([0.0, 0.0, 1.0])
S = dyn.QUAD_STRIDE
PL = dyn.PAYLOAD


# ------------------------------------------------------------------------------------------------
# independent physics helpers


def frictionless(vp: VehicleParams = VP, ideal: bool = True) -> VehicleParams:
    """The vehicle with no air drag on vehicles or payload (and, by default, ideal rotors)."""
    vp = replace(vp, drag_coeff_kg_m=0.0, payload_drag_coeff_kg_m=0.0)
    if ideal:
        vp = replace(vp, rotor=replace(vp.rotor, model="ideal"))
    return vp


def rot(phi: float, theta: float, psi: float) -> np.ndarray:
    """R_B^I of (4), written out from the paper."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [ct * cp, sf * st * cp - sp * cf, cf * st * cp + sp * sf],
            [ct * sp, sf * st * sp + cp * cf, cf * st * sp - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def attitude_for_thrust(direction: np.ndarray, psi: float) -> tuple[float, float, float]:
    """Euler angles with yaw psi whose thrust axis -z_B points along ``direction``."""
    b = -np.asarray(direction, float) / np.linalg.norm(direction)  # wanted z_B in NED
    c, s = math.cos(psi), math.sin(psi)
    bx, by = c * b[0] + s * b[1], -s * b[0] + c * b[1]  # R_z(-psi) b = (cphi sth, -sphi, cphi cth)
    phi = math.asin(-by)
    theta = math.atan2(bx, b[2])
    return phi, theta, psi


def knot_depth(L: float) -> float:
    """Distance from the vehicles' midpoint to the knot, l_q cos(lambda/2) of (15)."""
    return math.sqrt(LQ * LQ - 0.25 * L * L)


def half_lambda(L: float) -> float:
    """lambda/2 from (15): lambda = arccos((2 l_q^2 - L^2) / (2 l_q^2))."""
    return 0.5 * math.acos((2 * LQ * LQ - L * L) / (2 * LQ * LQ))


def level_axes(delta: float) -> tuple[np.ndarray, np.ndarray]:
    """x_L1 and y_L1 (towards vehicle 1) of the level frame L_1 at formation yaw delta."""
    return np.array([math.cos(delta), math.sin(delta), 0.0]), np.array([-math.sin(delta), math.cos(delta), 0.0])


def level_pair(O: np.ndarray, L: float, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle positions at distance L about midpoint O, vehicle 1 along +y_L1."""
    _, y1 = level_axes(delta)
    return O + 0.5 * L * y1, O - 0.5 * L * y1


def level_geometry(O: np.ndarray, L: float, delta: float, alpha: float, beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot and payload positions from (12)-(15): knot on z_L below AB, payload l further at beta."""
    x1, y1 = level_axes(delta)
    zL = math.sin(alpha) * x1 + math.cos(alpha) * EZ
    knot = O + knot_depth(L) * zL
    payload = knot + L_LOW * (-math.sin(beta) * y1 + math.cos(beta) * zL)
    return knot, payload


def make_state(
    P1,
    P2,
    swing=(0.0, 0.0, 0.0, 0.0),
    eul=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    vel_ned=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    omega=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    rotor=(0.0, 0.0),
) -> np.ndarray:
    """A full state vector; velocities are given in NED and stored as V^B = R^T V^I."""
    y = np.zeros(dyn.STATE_SIZE)
    for i, P in enumerate((P1, P2)):
        o = S * i
        y[o + dyn.POS : o + dyn.POS + 3] = P
        y[o + dyn.EUL : o + dyn.EUL + 3] = eul[i]
        y[o + dyn.VEL_B : o + dyn.VEL_B + 3] = rot(*eul[i]).T @ np.asarray(vel_ned[i], float)
        y[o + dyn.OMEGA_B : o + dyn.OMEGA_B + 3] = omega[i]
        y[o + dyn.ROTOR : o + dyn.ROTOR + 4] = rotor[i]
    y[PL : PL + 4] = swing
    return y


def rotor_cmd(y: np.ndarray) -> np.ndarray:
    """Rotor-speed commands equal to the current rotor speeds (no motor transient)."""
    return np.concatenate([y[dyn.ROTOR : dyn.ROTOR + 4], y[S + dyn.ROTOR : S + dyn.ROTOR + 4]])


def evaluate(y: np.ndarray, prm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """State derivative and diagnostics of the plant at y."""
    dy = np.zeros(dyn.STATE_SIZE)
    diag = np.zeros(dyn.DIAG_SIZE)
    dyn.derivative(y.copy(), rotor_cmd(y), prm, dy, diag)
    return dy, diag


def vehicle_vel(y: np.ndarray, i: int) -> np.ndarray:
    o = S * i
    return rot(*y[o + dyn.EUL : o + dyn.EUL + 3]) @ y[o + dyn.VEL_B : o + dyn.VEL_B + 3]


def thrust_force(y: np.ndarray, i: int, kf: float) -> np.ndarray:
    """Rotor thrust on vehicle i in NED: -sum(k_f w^2) z_B."""
    o = S * i
    w = y[o + dyn.ROTOR : o + dyn.ROTOR + 4]
    F = kf * float(np.sum(w * np.abs(w)))
    return -F * rot(*y[o + dyn.EUL : o + dyn.EUL + 3])[:, 2]


def refresh(p: Plant) -> None:
    """Recompute the plant's diagnostics after its state was edited (no time step, no slack bookkeeping)."""
    dyn.rk4_steps(p.y, p.w_cmd, p.prm, p.dt_s, 0, p.diag)


def held_plant(vp: VehicleParams, P1, P2, swing, rate_hz: float = 1000.0) -> Plant:
    p = Plant(vp, tuple(P1), tuple(P2), rate_hz=rate_hz, fix_quads=True)
    p.y[PL : PL + 4] = swing
    refresh(p)
    return p


def payload_energy(pos: np.ndarray, vel: np.ndarray) -> float:
    """0.5 m_p |v_p|^2 - m_p g z_p (z down)."""
    return 0.5 * MP * float(vel @ vel) - MP * G * float(pos[2])


def knot_from_payload(P1: np.ndarray, P2: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The knot from geometry only: on the circle of radius sqrt(l_q^2 - L^2/4) about the midpoint,
    perpendicular to AB, in the plane through AB and the payload (massless knot => coplanar)."""
    O = 0.5 * (P1 + P2)
    n = (P1 - P2) / np.linalg.norm(P1 - P2)
    d = p - O
    perp = d - (d @ n) * n
    return O + knot_depth(float(np.linalg.norm(P1 - P2))) * perp / np.linalg.norm(perp)


# ------------------------------------------------------------------------------------------------
# the paper's level-case payload equations (16)-(22), as printed (delta^2 read as delta_dot^2)


def paper_brackets(A1, A2, delta, ddelta, dddelta, alpha, beta, r, FD=(0.0, 0.0, 0.0)):
    """The three square brackets shared by (16)-(18): A_Q + A_delta - F_Dp/m_p, per NED axis."""
    sa, sb = math.sin(alpha), math.sin(beta)
    sd, cd = math.sin(delta), math.cos(delta)
    l = L_LOW
    Bx = (
        0.5 * (A1[0] + A2[0])
        - ddelta**2 * (r * sa * cd + l * sb * sd)
        - dddelta * (r * sa * sd - l * sb * cd)
        - FD[0] / MP
    )
    By = (
        0.5 * (A1[1] + A2[1])
        - ddelta**2 * (r * sa * sd - l * sb * cd)
        + dddelta * (r * sa * cd + l * sb * sd)
        - FD[1] / MP
    )
    Bz = 0.5 * (A1[2] + A2[2]) - FD[2] / MP
    return Bx, By, Bz


def paper_swing(
    alpha,
    beta,
    dalpha,
    dbeta,
    L,
    delta=0.0,
    ddelta=0.0,
    dddelta=0.0,
    A1=(0.0, 0.0, 0.0),
    A2=(0.0, 0.0, 0.0),
    *,
    coriolis16=False,
    extra=(0.0, 0.0, 0.0),
    FD=(0.0, 0.0, 0.0),
):
    """(alpha'', beta'', T_p) of the printed (16), (17), (18).

    ``coriolis16=True`` adds the term +2 alpha' beta' l sin(beta) / r that the printed (16) lacks;
    ``extra=(ax, ay, az)`` adds a further known frame acceleration to the brackets (used for the
    Coriolis acceleration of the delta rotation, which (9) also leaves out).
    """
    l = L_LOW
    sa, ca = math.sin(alpha), math.cos(alpha)
    sb, cb = math.sin(beta), math.cos(beta)
    sd, cd = math.sin(delta), math.cos(delta)
    r = LQ * math.cos(half_lambda(L)) + l * cb  # (15)
    Bx, By, Bz = paper_brackets(A1, A2, delta, ddelta, dddelta, alpha, beta, r, FD)
    Bx, By, Bz = Bx + extra[0], By + extra[1], Bz + extra[2]
    dda = (-G * sa - Bx * ca * cd - By * ca * sd + Bz * sa) / r  # (16)
    if coriolis16:
        dda += 2.0 * dalpha * dbeta * l * sb / r
    ddb = (
        -(dalpha**2) * r * sb
        - G * ca * sb
        + Bx * (sa * sb * cd - cb * sd)
        + By * (sa * sb * sd + cb * cd)
        + Bz * ca * sb
    ) / l  # (17)
    Tp = MP * (
        dalpha**2 * r * cb
        + dbeta**2 * l
        + G * ca * cb
        - Bx * (sb * sd + sa * cb * cd)
        + By * (sb * cd - sa * cb * sd)
        - Bz * ca * cb
    )  # (18)
    return dda, ddb, Tp


def paper_cable_forces(Tp, alpha, beta, L, delta):
    """Cable forces on vehicles 1 and 2 in NED, (19)-(22)."""
    hl = half_lambda(L)
    sh, ch, th = math.sin(hl), math.cos(hl), math.tan(hl)
    sa, ca = math.sin(alpha), math.cos(alpha)
    sb, cb = math.sin(beta), math.cos(beta)
    sd, cd = math.sin(delta), math.cos(delta)
    T1 = -0.5 * Tp * (sb + cb * th) / sh  # (19)
    T2 = -Tp * (cb / ch - (sb + cb * th) / (2.0 * sh))  # (20)
    v1 = T1 * np.array([-sd * sh - sa * cd * ch, cd * sh - sa * sd * ch, -ca * ch])  # (21)
    v2 = T2 * np.array([sd * sh - sa * cd * ch, -cd * sh - sa * sd * ch, -ca * ch])  # (22)
    return v1, v2


def level_swing_energy(alpha, beta, dalpha, dbeta, L):
    """Payload energy for held level vehicles at z = 0: 0.5 m_p (r^2 a'^2 + l^2 b'^2) - m_p g r cos a."""
    r = knot_depth(L) + L_LOW * math.cos(beta)
    return 0.5 * MP * (r * r * dalpha**2 + L_LOW**2 * dbeta**2) - MP * G * r * math.cos(alpha)


def rk4_paper(x0, L, dt, n, coriolis16):
    """Integrate the printed (16)+(17) for held level vehicles; return the energy along the way."""

    def f(x):
        dda, ddb, _ = paper_swing(x[0], x[1], x[2], x[3], L, coriolis16=coriolis16)
        return np.array([x[2], x[3], dda, ddb])

    x = np.array(x0, float)
    energies = [level_swing_energy(*x, L)]
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        energies.append(level_swing_energy(*x, L))
    return np.array(energies)


# ------------------------------------------------------------------------------------------------
# 1. energy with the vehicles held still

HELD_L = 1.0
HELD_DELTA = 0.3
HELD_O = np.array([2.0, -1.0, -3.0])


@pytest.mark.parametrize(
    "swing",
    [
        (0.4, 0.4, 0.0, 0.0),
        (0.4, 0.0, 0.0, 0.0),
        (0.0, 0.4, 0.0, 0.0),
        (0.4, 0.4, 1.0, -1.5),
        (-0.3, 0.2, 0.8, 2.0),
    ],
)
def test_payload_energy_is_conserved_with_vehicles_held_and_no_drag(swing):
    """Vehicles held, no drag: the payload's kinetic + potential energy is a constant of motion."""
    P1, P2 = level_pair(HELD_O, HELD_L, HELD_DELTA)
    p = held_plant(frictionless(ideal=False), P1, P2, swing)
    scale = MP * G * (knot_depth(HELD_L) + L_LOW)  # energy scale of the pendulum, independent of the datum
    e0 = payload_energy(p.payload_pos_ned, p.payload_vel_ned) - MP * G * (-HELD_O[2])
    drift = 0.0
    for _ in range(1000):  # 10 s at 1 kHz
        p.step(10)
        e = payload_energy(p.payload_pos_ned, p.payload_vel_ned) - MP * G * (-HELD_O[2])
        drift = max(drift, abs(e - e0) / scale)
    assert p.t_s == pytest.approx(10.0)
    # the swing really happened (a frozen state would conserve energy trivially)
    assert p.tension_n > 0.0
    assert abs(p.alpha) + abs(p.beta) + abs(p.y[PL + 2]) + abs(p.y[PL + 3]) > 0.1
    assert drift < 1e-6, f"relative energy drift {drift:.3e}"


# ------------------------------------------------------------------------------------------------
# 2. small-swing periods


def zero_crossing_period(t: np.ndarray, x: np.ndarray) -> tuple[float, int]:
    """Period from linearly interpolated zero crossings (half a period apart)."""
    idx = np.nonzero(np.sign(x[:-1]) * np.sign(x[1:]) < 0)[0]
    tc = t[idx] + (t[idx + 1] - t[idx]) * x[idx] / (x[idx] - x[idx + 1])
    return 2.0 * (tc[-1] - tc[0]) / (len(tc) - 1), len(tc)


@pytest.mark.parametrize("L", [1.0, 0.6])
@pytest.mark.parametrize("which", ["alpha", "beta"])
def test_small_swing_periods_match_pendulum_lengths(which, L):
    """Small swings: alpha is a pendulum of length sqrt(l_q^2 - L^2/4) + l, beta one of length l."""
    amp = 0.01
    swing = (amp, 0.0, 0.0, 0.0) if which == "alpha" else (0.0, amp, 0.0, 0.0)
    length = knot_depth(L) + L_LOW if which == "alpha" else L_LOW
    expected = 2.0 * math.pi * math.sqrt(length / G) * (1.0 + amp * amp / 16.0)  # finite-amplitude term: 6e-6
    P1, P2 = level_pair(HELD_O, L, -0.8)
    vp = frictionless(ideal=False)
    prm = param_vector(vp, fix_quads=True)
    y = make_state(P1, P2, swing)
    diag = np.zeros(dyn.DIAG_SIZE)
    w = np.zeros(8)
    dt = 1e-3
    n = int(5.2 * expected / dt)
    t = np.arange(n + 1) * dt
    xs = np.empty(n + 1)
    other = np.empty(n + 1)
    k = 0 if which == "alpha" else 1
    xs[0], other[0] = y[PL + k], y[PL + 1 - k]
    for j in range(1, n + 1):
        dyn.rk4_steps(y, w, prm, dt, 1, diag)
        xs[j], other[j] = y[PL + k], y[PL + 1 - k]
    period, crossings = zero_crossing_period(t, xs)
    assert crossings >= 10
    assert abs(period / expected - 1.0) < 1e-3, f"{which} period {period:.6f} s, expected {expected:.6f} s"
    assert np.max(np.abs(other)) < 1e-12  # the two planar swings decouple when the other angle is 0
    assert np.max(np.abs(xs)) == pytest.approx(amp, rel=1e-3)


# ------------------------------------------------------------------------------------------------
# 3. static hover


@pytest.mark.parametrize("L,delta", [(1.0, 0.0), (1.0, 0.7), (0.8, -2.0), (1.3, 2.5)])
def test_static_hanging_payload_forces(L, delta):
    """Hanging at rest: T_p = m_p g; each vehicle carries m_p g/2 down and m_p g/2 tan(lambda/2) inward."""
    O = np.array([1.0, 2.0, -4.0])
    P1, P2 = level_pair(O, L, delta)
    p = held_plant(VP, P1, P2, (0.0, 0.0, 0.0, 0.0))
    dy, _ = evaluate(p.y, p.prm)
    assert dy[PL + 2] == pytest.approx(0.0, abs=1e-12) and dy[PL + 3] == pytest.approx(0.0, abs=1e-12)

    knot, payload = level_geometry(O, L, delta, 0.0, 0.0)
    np.testing.assert_allclose(p.payload_pos_ned, payload, atol=1e-12)
    np.testing.assert_allclose(p.payload_vel_ned, 0.0, atol=1e-12)
    assert p.tension_n == pytest.approx(MP * G, rel=1e-12)

    lateral = 0.5 * MP * G * math.tan(half_lambda(L))
    _, y1 = level_axes(delta)
    F1, F2 = p.cable_force_ned(0).copy(), p.cable_force_ned(1).copy()
    np.testing.assert_allclose(F1, -lateral * y1 + 0.5 * MP * G * EZ, atol=1e-12)  # towards the midpoint
    np.testing.assert_allclose(F2, lateral * y1 + 0.5 * MP * G * EZ, atol=1e-12)
    # along the upper cables, from each vehicle to the knot
    for F, P in ((F1, P1), (F2, P2)):
        u = (knot - P) / np.linalg.norm(knot - P)
        assert np.linalg.norm(knot - P) == pytest.approx(LQ, rel=1e-12)
        np.testing.assert_allclose(F / np.linalg.norm(F), u, atol=1e-12)
    # massless knot: -F1 - F2 (upper cables) + T_p towards the payload = 0
    pull = p.tension_n * (payload - knot) / L_LOW
    np.testing.assert_allclose(-F1 - F2 + pull, 0.0, atol=1e-12 * MP * G)


@pytest.mark.parametrize("L", [1.0, 0.7])
def test_free_vehicles_at_hover_thrust_follow_the_closed_form_knot_statics(L):
    """Free vehicles at thrust (m_q + m_p/2) g: T_p = m_p g (1 + mu/2) / (1 + mu/2 + mu L^2 / (8 c^2)), mu = m_p/m_q."""

    # Newton on both vehicles and the payload plus the massless-knot geometry c'' = -L L'' / (4 c) at rest.
    vp = frictionless()
    prm = param_vector(vp)
    w = math.sqrt((MQ + 0.5 * MP) * G / (4.0 * vp.rotor.thrust_coeff))
    O = np.array([0.0, 0.0, -2.0])
    delta = 0.4
    P1, P2 = level_pair(O, L, delta)
    y = make_state(P1, P2, rotor=(w, w))
    _, diag = evaluate(y, prm)
    c = knot_depth(L)
    mu = MP / MQ
    Tp = MP * G * (1 + 0.5 * mu) / (1 + 0.5 * mu + mu * L * L / (8 * c * c))
    assert diag[dyn.D_TENSION] == pytest.approx(Tp, rel=1e-12)
    assert abs(Tp / (MP * G) - 1.0) > 1e-3  # the vehicles' recoil matters: not the held-vehicle value
    _, y1 = level_axes(delta)
    a_in = Tp * L / (4 * c * MQ)  # inward acceleration of each vehicle
    a_z = (Tp - MP * G) / (2 * MQ)
    np.testing.assert_allclose(diag[dyn.D_ACC1 : dyn.D_ACC1 + 3], -a_in * y1 + a_z * EZ, atol=1e-12)
    np.testing.assert_allclose(diag[dyn.D_ACC2 : dyn.D_ACC2 + 3], a_in * y1 + a_z * EZ, atol=1e-12)


# ------------------------------------------------------------------------------------------------
# 4. knot balance, cable directions and Newton's laws in arbitrary states


def random_state(rng: np.random.Generator, vp: VehicleParams, fixed: bool) -> np.ndarray:
    O = rng.uniform(-3, 3, 3)
    L = rng.uniform(0.5, 1.3)
    delta = rng.uniform(-math.pi, math.pi)
    gamma = rng.uniform(-0.3, 0.3)  # AB inclined: vehicles at different altitudes
    n = np.array([-math.sin(delta) * math.cos(gamma), math.cos(delta) * math.cos(gamma), math.sin(gamma)])
    P1, P2 = O + 0.5 * L * n, O - 0.5 * L * n
    eul = tuple((rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-math.pi, math.pi)) for _ in range(2))
    vel = ((0, 0, 0), (0, 0, 0)) if fixed else tuple(rng.uniform(-2, 2, 3) for _ in range(2))
    omega = tuple(rng.uniform(-1, 1, 3) for _ in range(2))
    w_hover = math.sqrt((MQ + 0.5 * MP) * G / (4.0 * vp.rotor.thrust_coeff))
    rotor = tuple(w_hover * rng.uniform(0.8, 1.2, 4) for _ in range(2))
    swing = (rng.uniform(-1.2, 1.2), rng.uniform(-0.6, 0.6), rng.uniform(-3, 3), rng.uniform(-3, 3))
    return make_state(P1, P2, swing, eul, vel, omega, rotor)


def flow_derivative(y, prm, quantity, eps=1e-6):
    """d/dt of quantity(y, diag) along the plant's flow, by a central difference."""
    dy, _ = evaluate(y, prm)
    yp, ym = y + eps * dy, y - eps * dy
    _, dp = evaluate(yp, prm)
    _, dm = evaluate(ym, prm)
    return (quantity(yp, dp) - quantity(ym, dm)) / (2 * eps)


@pytest.mark.parametrize("fixed", [False, True])
def test_knot_balance_cable_directions_and_newton_in_random_states(fixed):
    """Any state: cable lengths hold, vehicle forces lie along the upper cables and balance the knot, m a = sum F."""
    rng = np.random.default_rng(20240611 + fixed)
    vp = VP  # with drag: the statements hold for any applied forces
    prm = param_vector(vp, fix_quads=fixed)
    kf = vp.rotor.thrust_coeff
    taut = 0
    for _ in range(60):
        y = random_state(rng, vp, fixed)
        _, diag = evaluate(y, prm)
        P1, P2 = y[0:3], y[S : S + 3]
        p = diag[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3]
        vpay = diag[dyn.D_PAYLOAD_VEL : dyn.D_PAYLOAD_VEL + 3]
        Tp = diag[dyn.D_TENSION]
        F = [diag[dyn.D_CABLE1 : dyn.D_CABLE1 + 3], diag[dyn.D_CABLE2 : dyn.D_CABLE2 + 3]]
        K = knot_from_payload(P1, P2, p)
        # geometry: inextensible cables, massless knot => payload, knot and vehicles coplanar
        assert np.linalg.norm(K - P1) == pytest.approx(LQ, rel=1e-12)
        assert np.linalg.norm(K - P2) == pytest.approx(LQ, rel=1e-12)
        assert np.linalg.norm(p - K) == pytest.approx(L_LOW, rel=1e-12)
        assert abs(np.cross(P1 - K, P2 - K) @ (p - K)) < 1e-12
        # knot balance T_a u_a + T_b u_b + pull = 0 (u_i: unit knot -> vehicle i): solve the upper tensions
        u = np.column_stack([(P1 - K) / LQ, (P2 - K) / LQ])
        pull = Tp * (p - K) / L_LOW  # the lower cable pulls the knot towards the payload
        T_ab, *_ = np.linalg.lstsq(u, -pull, rcond=None)
        scale = abs(Tp) + MP * G
        np.testing.assert_allclose(u @ T_ab, -pull, atol=1e-12 * scale)  # coplanar: balance is solvable
        for i, P in enumerate((P1, P2)):
            expected = T_ab[i] * (K - P) / LQ  # force on vehicle i: along its cable towards the knot
            np.testing.assert_allclose(F[i], expected, atol=1e-12 * scale)
            if Tp > 0 and T_ab[i] > 1e-3 * Tp:
                assert F[i] @ (K - P) > 0.0
        np.testing.assert_allclose(-F[0] - F[1] + pull, 0.0, atol=1e-12 * scale)
        taut += Tp > 0 and min(T_ab) > 0
        # payload kinematics: v_p is the rate of p
        dpos = flow_derivative(y, prm, lambda _y, d: d[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3].copy())
        np.testing.assert_allclose(dpos, vpay, atol=1e-7 * (1 + np.linalg.norm(vpay)))
        # payload Newton: m_p a_p = m_p g e_z - K_p/2 |v_p| v_p + T_p (K - p)/l
        a_p = flow_derivative(y, prm, lambda _y, d: d[dyn.D_PAYLOAD_VEL : dyn.D_PAYLOAD_VEL + 3].copy())
        f_p = MP * G * EZ - 0.5 * vp.payload_drag_coeff_kg_m * np.linalg.norm(vpay) * vpay + Tp * (K - p) / L_LOW
        np.testing.assert_allclose(MP * a_p, f_p, atol=1e-8 * scale)
        # vehicle Newton: m_q a_i = thrust + gravity + drag + cable (zero when held)
        for i in range(2):
            a_i = flow_derivative(y, prm, lambda yy, _d, i=i: vehicle_vel(yy, i))
            V = vehicle_vel(y, i)
            f_i = thrust_force(y, i, kf) + MQ * G * EZ - 0.5 * vp.drag_coeff_kg_m * np.linalg.norm(V) * V + F[i]
            expect = np.zeros(3) if fixed else f_i / MQ
            np.testing.assert_allclose(a_i, expect, atol=1e-8 * (1 + np.linalg.norm(expect)))
            np.testing.assert_allclose(diag[dyn.D_ACC1 + 3 * i : dyn.D_ACC1 + 3 * i + 3], expect, atol=1e-12 * MQ * G)
    assert taut > 20  # most sampled states have all three cables in tension


# ------------------------------------------------------------------------------------------------
# 5. the paper's level-case equations


def test_paper_equations_16_to_18_match_the_plant_for_held_level_vehicles():
    """Held level vehicles: the plant's alpha'', beta'', T_p equal (16) with the Coriolis term, (17), (18)."""
    rng = np.random.default_rng(7)
    prm = param_vector(frictionless(), fix_quads=True)
    worst_printed = 0.0
    for _ in range(200):
        L = rng.uniform(0.5, 1.35)
        delta = rng.uniform(-math.pi, math.pi)
        swing = (rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(-3, 3), rng.uniform(-3, 3))
        P1, P2 = level_pair(rng.uniform(-5, 5, 3), L, delta)
        y = make_state(P1, P2, swing)
        dy, diag = evaluate(y, prm)
        dda, ddb, Tp = paper_swing(*swing, L, delta, coriolis16=True)
        scale = G / L_LOW
        assert dy[PL + 2] == pytest.approx(dda, abs=1e-10 * scale)
        assert dy[PL + 3] == pytest.approx(ddb, abs=1e-10 * scale)
        assert diag[dyn.D_TENSION] == pytest.approx(Tp, abs=1e-10 * MP * G)
        dda_printed, _, _ = paper_swing(*swing, L, delta, coriolis16=False)
        worst_printed = max(worst_printed, abs(dda_printed - dy[PL + 2]) / scale)
        # and the geometry of (12)-(15)
        _, payload = level_geometry(0.5 * (P1 + P2), L, delta, swing[0], swing[1])
        np.testing.assert_allclose(diag[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3], payload, atol=1e-12)
    assert worst_printed > 1e-2  # the printed (16) misses 2 alpha' beta' l sin(beta) / r


def test_printed_equation_16_violates_energy_conservation_and_the_corrected_one_does_not():
    """Held vehicles conserve payload energy: the printed (16) does not, (16) + Coriolis and the plant do."""
    L = 1.0
    x0 = (0.4, 0.4, 0.0, 0.0)
    dt, n = 1e-3, 5000
    scale = MP * G * (knot_depth(L) + L_LOW)
    e_printed = rk4_paper(x0, L, dt, n, coriolis16=False)
    e_fixed = rk4_paper(x0, L, dt, n, coriolis16=True)
    drift_printed = np.max(np.abs(e_printed - e_printed[0])) / scale
    drift_fixed = np.max(np.abs(e_fixed - e_fixed[0])) / scale
    assert drift_printed > 1e-3, f"printed (16) drift {drift_printed:.3e}"
    assert drift_fixed < 1e-6, f"corrected (16) drift {drift_fixed:.3e}"

    p = held_plant(frictionless(), *level_pair(np.zeros(3), L, 0.0), x0)
    e0 = payload_energy(p.payload_pos_ned, p.payload_vel_ned)
    drift_plant = 0.0
    for _ in range(n // 10):
        p.step(10)
        drift_plant = max(drift_plant, abs(payload_energy(p.payload_pos_ned, p.payload_vel_ned) - e0) / scale)
    assert drift_plant < 1e-6, f"plant drift {drift_plant:.3e}"


def test_paper_cable_forces_19_to_22_match_the_plant_for_held_level_vehicles():
    """Held level vehicles, alpha, beta != 0: the plant's cable forces on the vehicles equal (19)-(22)."""
    rng = np.random.default_rng(11)
    prm = param_vector(frictionless(), fix_quads=True)
    for _ in range(100):
        L = rng.uniform(0.5, 1.35)
        delta = rng.uniform(-math.pi, math.pi)
        swing = (rng.uniform(-1.2, 1.2), rng.uniform(-0.7, 0.7), rng.uniform(-2, 2), rng.uniform(-2, 2))
        P1, P2 = level_pair(rng.uniform(-5, 5, 3), L, delta)
        _, diag = evaluate(make_state(P1, P2, swing), prm)
        _, _, Tp = paper_swing(*swing, L, delta, coriolis16=True)
        v1, v2 = paper_cable_forces(Tp, swing[0], swing[1], L, delta)
        np.testing.assert_allclose(diag[dyn.D_CABLE1 : dyn.D_CABLE1 + 3], v1, atol=1e-10 * MP * G)
        np.testing.assert_allclose(diag[dyn.D_CABLE2 : dyn.D_CABLE2 + 3], v2, atol=1e-10 * MP * G)
    # the one printed case worth reading: hanging at rest, (19)-(22) give m_p g/2 up and tan(lambda/2) in
    v1, v2 = paper_cable_forces(MP * G, 0.0, 0.0, 1.0, 0.0)
    lateral = 0.5 * MP * G * math.tan(half_lambda(1.0))
    np.testing.assert_allclose(v1, [0.0, -lateral, 0.5 * MP * G], atol=1e-15)
    np.testing.assert_allclose(v2, [0.0, lateral, 0.5 * MP * G], atol=1e-15)


HEAVY_MQ = 1e12  # vehicles that the cable cannot move: their accelerations are prescribed by the thrust


def heavy_level_state(rng, ddelta, dddelta, rates):
    """Level vehicles of (almost) infinite mass flown by thrust along prescribed A_1, A_2 that keep L
    constant while the formation translates with A_Q and yaws with delta', delta''."""
    vp = frictionless()
    prm = param_vector(vp)
    prm[dyn.P_MQ] = prm[dyn.P_V2 + dyn.V_MQ] = HEAVY_MQ
    L = rng.uniform(0.6, 1.3)
    delta = rng.uniform(-math.pi, math.pi)
    O = rng.uniform(-3, 3, 3)
    x1, y1 = level_axes(delta)
    VQ = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0])
    AQ = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0])
    P1, P2 = level_pair(O, L, delta)
    rel_v = -0.5 * L * ddelta * x1  # d/dt (L/2 y1)
    rel_a = 0.5 * L * (-dddelta * x1 - ddelta**2 * y1)
    A = (AQ + rel_a, AQ - rel_a)
    V = (VQ + rel_v, VQ - rel_v)
    eul, rotor = [], []
    for i in range(2):
        thrust = HEAVY_MQ * (A[i] - G * EZ)
        eul.append(attitude_for_thrust(thrust, rng.uniform(-math.pi, math.pi)))
        rotor.append(math.sqrt(np.linalg.norm(thrust) / (4 * vp.rotor.thrust_coeff)))
    swing = (rng.uniform(-1.0, 1.0), rng.uniform(-0.7, 0.7), rates * rng.uniform(-3, 3), rates * rng.uniform(-3, 3))
    y = make_state(P1, P2, swing, tuple(eul), V, rotor=tuple(rotor))
    return y, prm, L, delta, A


def rel_velocity_level(alpha, beta, dalpha, dbeta, L, delta):
    """Payload velocity relative to the yawing frame L_1 (from (14)), in NED."""
    x1, y1 = level_axes(delta)
    r = knot_depth(L) + L_LOW * math.cos(beta)
    rd = -L_LOW * math.sin(beta) * dbeta
    sa, ca = math.sin(alpha), math.cos(alpha)
    return x1 * (rd * sa + r * ca * dalpha) + y1 * (-L_LOW * math.cos(beta) * dbeta) + EZ * (rd * ca - r * sa * dalpha)


@pytest.mark.parametrize("case", ["translating", "yawing_at_rest_in_frame", "yawing_and_swinging"])
def test_paper_equations_16_to_18_with_prescribed_vehicle_accelerations(case):
    """Level vehicles on prescribed A_1Q, A_2Q (constant L): payload swing and tension follow (16)-(18)."""

    # When the formation yaws while the payload swings, the printed brackets lack the Coriolis acceleration
    # 2 delta' e_z x v_rel of the rotating frame L_1 ((9) keeps only the centripetal and tangential parts).
    rng = np.random.default_rng({"translating": 1, "yawing_at_rest_in_frame": 2, "yawing_and_swinging": 3}[case])
    worst_printed = 0.0
    for _ in range(50):
        if case == "translating":
            ddelta, dddelta, rates = 0.0, rng.uniform(-2, 2), 1.0
        elif case == "yawing_at_rest_in_frame":
            ddelta, dddelta, rates = rng.uniform(-1.5, 1.5), rng.uniform(-2, 2), 0.0
        else:
            ddelta, dddelta, rates = rng.uniform(-1.5, 1.5), rng.uniform(-2, 2), 1.0
        y, prm, L, delta, A = heavy_level_state(rng, ddelta, dddelta, rates)
        dy, diag = evaluate(y, prm)
        A1 = diag[dyn.D_ACC1 : dyn.D_ACC1 + 3].copy()
        A2 = diag[dyn.D_ACC2 : dyn.D_ACC2 + 3].copy()
        np.testing.assert_allclose(A1, A[0], atol=1e-9)  # the prescription holds
        np.testing.assert_allclose(A2, A[1], atol=1e-9)
        swing = y[PL : PL + 4]
        coriolis = 2.0 * ddelta * np.cross(EZ, rel_velocity_level(*swing, L, delta))
        exact = paper_swing(*swing, L, delta, ddelta, dddelta, A1, A2, coriolis16=True, extra=coriolis)
        printed = paper_swing(*swing, L, delta, ddelta, dddelta, A1, A2, coriolis16=True)
        got = (dy[PL + 2], dy[PL + 3], diag[dyn.D_TENSION])
        scales = (G / L_LOW, G / L_LOW, MP * G)
        for g_, e_, s_ in zip(got, exact, scales, strict=True):
            assert g_ == pytest.approx(e_, abs=1e-8 * s_)
        off = max(abs(g_ - p_) / s_ for g_, p_, s_ in zip(got, printed, scales, strict=True))
        worst_printed = max(worst_printed, off)
    if case == "yawing_and_swinging":
        assert worst_printed > 1e-2  # (16)-(18) as printed miss the Coriolis terms of the delta rotation
    else:
        assert worst_printed < 1e-8  # no delta' x v_rel: the printed equations (with the (16) fix) are exact


# ------------------------------------------------------------------------------------------------
# 6. the full coupled system


def system_totals(y: np.ndarray, diag: np.ndarray, g: float) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Linear momentum, kinetic energy, angular momentum about the origin, potential energy."""
    V1, V2 = vehicle_vel(y, 0), vehicle_vel(y, 1)
    p = diag[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3]
    v = diag[dyn.D_PAYLOAD_VEL : dyn.D_PAYLOAD_VEL + 3]
    P1, P2 = y[0:3], y[S : S + 3]
    mom = MQ * (V1 + V2) + MP * v
    ke = 0.5 * MQ * (V1 @ V1 + V2 @ V2) + 0.5 * MP * (v @ v)
    ang = MQ * (np.cross(P1, V1) + np.cross(P2, V2)) + MP * np.cross(p, v)
    pe = -g * (MQ * (P1[2] + P2[2]) + MP * p[2])
    return mom, float(ke), ang, float(pe)


def test_free_system_without_gravity_conserves_momentum_energy_and_angular_momentum():
    """No gravity, thrust or drag: total linear and angular momentum and kinetic energy are constant."""
    prm = param_vector(frictionless())
    prm[dyn.P_G] = 0.0
    eul = ((0.05, -0.03, 0.4), (-0.02, 0.04, -0.7))
    y = make_state(
        (0.1, 0.5, 0.0),
        (-0.1, -0.5, 0.05),
        (0.2, 0.1, 2.0, 0.5),  # the payload circles the AB axis: centripetal tension
        eul,
        ((0.1, 0.2, 0.05), (-0.05, -0.2, 0.1)),  # vehicles initially separating
    )
    w = np.zeros(8)
    diag = np.zeros(dyn.DIAG_SIZE)
    dyn.rk4_steps(y, w, prm, 1e-3, 0, diag)
    mom0, ke0, ang0, _ = system_totals(y, diag, 0.0)
    mom_scale = math.sqrt(2.0 * (2 * MQ + MP) * ke0)  # |momentum| if all kinetic energy moved the total mass
    min_tp = math.inf
    worst = np.zeros(3)
    Ls = []
    for _ in range(300):  # 3 s
        tp, status = dyn.rk4_steps(y, w, prm, 1e-3, 10, diag)
        assert status == dyn.STATUS_OK
        min_tp = min(min_tp, tp)
        mom, ke, ang, _ = system_totals(y, diag, 0.0)
        worst = np.maximum(
            worst,
            [
                np.linalg.norm(mom - mom0) / mom_scale,
                abs(ke - ke0) / ke0,
                np.linalg.norm(ang - ang0) / np.linalg.norm(ang0),
            ],
        )
        Ls.append(np.linalg.norm(y[0:3] - y[S : S + 3]))
    assert min_tp > 0.05, "the cable must stay taut"
    assert max(Ls) - min(Ls) > 0.2  # the vehicles really were pulled around
    assert abs(y[PL]) > 2 * math.pi  # the payload went round
    assert worst[0] < 1e-6, f"momentum drift {worst[0]:.3e}"
    assert worst[1] < 1e-6, f"kinetic energy drift {worst[1]:.3e}"
    assert worst[2] < 1e-6, f"angular momentum drift {worst[2]:.3e}"


def test_work_energy_theorem_with_gravity_and_constant_thrust():
    """Constant thrust, no drag: the change of total mechanical energy equals the thrust's work."""
    vp = frictionless()
    prm = param_vector(vp)
    kf = vp.rotor.thrust_coeff
    O = np.array([0.0, 0.0, -5.0])
    L, delta = 1.0, 0.3
    P1, P2 = level_pair(O, L, delta)
    P2 = P2 + np.array([0.0, 0.0, 0.1])
    _, y1 = level_axes(delta)
    hover = (MQ + 0.5 * MP) * G
    lateral = 0.5 * MP * G * math.tan(half_lambda(L))  # cancels the cable's inward pull on average
    forward = np.array([0.3, -0.2, 0.0])
    thrusts = (
        -1.02 * hover * EZ + lateral * y1 + forward,
        -1.01 * hover * EZ - lateral * y1 + forward,
    )
    eul = (attitude_for_thrust(thrusts[0], 0.5), attitude_for_thrust(thrusts[1], -1.0))
    rotor = tuple(math.sqrt(np.linalg.norm(t) / (4 * kf)) for t in thrusts)
    y = make_state(P1, P2, (0.3, 0.2, 0.5, -0.8), eul, ((0.2, 0.0, -0.1), (0.1, 0.1, 0.0)), rotor=rotor)
    w = rotor_cmd(y)
    F = [thrust_force(y, i, kf) for i in range(2)]
    np.testing.assert_allclose(F[0], thrusts[0], rtol=1e-12)
    diag = np.zeros(dyn.DIAG_SIZE)
    dyn.rk4_steps(y, w, prm, 1e-3, 0, diag)
    y0 = y.copy()
    _, ke0, _, pe0 = system_totals(y, diag, G)
    min_tp, status = dyn.rk4_steps(y, w, prm, 1e-3, 3000, diag)  # 3 s
    assert status == dyn.STATUS_OK
    _, ke1, _, pe1 = system_totals(y, diag, G)
    # constant thrust vectors (attitude does not change: no torque, no body rates) => work = F . displacement
    np.testing.assert_allclose(y[dyn.EUL : dyn.EUL + 3], y0[dyn.EUL : dyn.EUL + 3], atol=1e-14)
    np.testing.assert_allclose(y[S + dyn.EUL : S + dyn.EUL + 3], y0[S + dyn.EUL : S + dyn.EUL + 3], atol=1e-14)
    work = sum(F[i] @ (y[S * i : S * i + 3] - y0[S * i : S * i + 3]) for i in range(2))
    dE = (ke1 + pe1) - (ke0 + pe0)
    assert min_tp > 0.0, "the cable must stay taut"
    assert abs(work) > 1.0  # a real exchange of energy
    assert abs(dE - work) / abs(work) < 1e-6, f"dE {dE:.9f} J vs work {work:.9f} J"


# ------------------------------------------------------------------------------------------------
# 7. slack, 8. release


def test_slack_cable_is_detected():
    """With the payload above the vehicles' axis and at rest, T_p = m_p g cos(alpha) < 0: the cable is slack."""
    P1, P2 = level_pair(HELD_O, 1.0, 0.0)
    p = held_plant(VP, P1, P2, (0.3, 0.0, 0.0, 0.0))
    p.step(100)
    assert p.slack_events == 0 and p.min_tension_n > 0.0

    p = held_plant(VP, P1, P2, (2.5, 0.0, 0.0, 0.0))
    assert p.tension_n == pytest.approx(MP * G * math.cos(2.5), rel=1e-12)
    p.step(1)
    assert p.slack_events == 1
    assert p.min_tension_n <= MP * G * math.cos(2.5) + 1e-12
    for _ in range(10):  # staying slack is one event, not one per step
        p.step(1)
    assert p.slack_events == 1


def test_release_removes_cable_forces_and_the_vehicle_climbs():
    """After release the cables carry nothing; hover thrust for m_q + m_p/2 lifts m_q at (m_p/2) g / m_q."""
    vp = frictionless(ideal=False)
    p = Plant(vp, (0.0, 0.0, -5.0), (0.0, -1.0, -5.0))
    for i in range(2):
        p.set_motor_commands(i, np.full(4, p.hover_command))
    p.step(10)
    assert p.tension_n > 0.9 * MP * G  # carrying before the release
    z0 = p.pos_ned(0)[2]
    vz0 = p.vel_ned(0, np.zeros(3))[2]
    p.release_payload()
    a_up = 0.5 * MP * G / MQ
    for i in range(2):
        assert np.all(p.cable_force_ned(i) == 0.0)
        assert p.accel_ned(i)[2] == pytest.approx(-a_up, rel=1e-9)
    n = 1000
    p.step(n)
    T = n * p.dt_s
    for i in range(2):
        assert np.all(p.cable_force_ned(i) == 0.0)
        assert p.accel_ned(i)[2] == pytest.approx(-a_up, rel=1e-9)
    assert p.vel_ned(0, np.zeros(3))[2] == pytest.approx(vz0 - a_up * T, abs=1e-9)
    assert p.pos_ned(0)[2] == pytest.approx(z0 + vz0 * T - 0.5 * a_up * T * T, abs=1e-9)


# ------------------------------------------------------------------------------------------------
# 9. integrator order


def test_rk4_converges_at_fourth_order_on_the_coupled_system():
    """Halving dt cuts the 1 s error (vs a dt/8 reference) of a swinging coupled state by ~2^4."""
    vp = replace(VP, rotor=replace(VP.rotor, model="ideal"))
    prm = param_vector(vp)
    kf = vp.rotor.thrust_coeff
    w1 = math.sqrt(1.02 * (MQ + 0.5 * MP) * G / (4 * kf))
    w2 = math.sqrt(0.99 * (MQ + 0.5 * MP) * G / (4 * kf))
    y0 = make_state(
        (0.0, 0.5, -3.0),
        (0.1, -0.5, -3.1),
        (0.4, 0.3, 1.0, -1.5),
        ((0.02, -0.01, 0.2), (-0.01, 0.02, -0.5)),
        ((0.5, 0.2, -0.1), (0.5, 0.2, -0.05)),
        ((0.05, -0.02, 0.1), (-0.04, 0.03, 0.0)),
        rotor=(w1 * np.array([1.0, 1.001, 0.999, 1.0]), w2 * np.array([1.0, 0.999, 1.0, 1.001])),
    )
    w = rotor_cmd(y0)
    diag = np.zeros(dyn.DIAG_SIZE)

    def run(dt):
        y = y0.copy()
        dyn.rk4_steps(y, w, prm, dt, int(round(1.0 / dt)), diag)
        return y

    h = 0.01
    ref = run(h / 8)
    e1 = np.max(np.abs(run(h) - ref))
    e2 = np.max(np.abs(run(h / 2) - ref))
    assert e2 > 1e-11  # well above round-off
    assert 12.0 < e1 / e2 < 20.0, f"error ratio {e1 / e2:.2f} (errors {e1:.3e}, {e2:.3e})"


def test_vehicles_pulled_to_the_cable_limit_raise_a_fault_not_nan() -> None:
    """At L -> 2 l_q the knot geometry is singular: the plant stops with PlantFault, its state finite."""
    from sim_plant.plant import PlantFault

    p = Plant(load_vehicle(), (0.0, 0.6, -5.0), (0.0, -0.6, -5.0))
    p.y[3:6] = (0.0, 0.5, 0.0)
    p.y[19:22] = (0.0, -0.5, 0.0)
    with pytest.raises(PlantFault, match="2 l_q"):
        for _ in range(2000):
            p.step(1)
    assert np.isfinite(p.y).all()
    assert np.linalg.norm(p.pos_ned(0) - p.pos_ned(1)) < 2 * load_vehicle().upper_cable_m


# ------------------------------------------------------------------------------------------------
# the model's domain: every singular geometry is a reported fault, never a division by zero or a NaN


def test_a_step_whose_rk_stage_crosses_the_cable_limit_is_refused_with_that_reason() -> None:
    """The vehicles 0.5 mm inside 2 l_q, separating at 1 m/s, with a 10 ms step: RK4's second stage is
    already beyond the limit (c = sqrt(l_q^2 - L^2/4) of a negative number) although the step starts
    inside. The step must be refused as the cable limit, with y untouched; a check of the step's ends
    alone let the NaN of that stage through and reported a non-finite state instead."""
    prm = param_vector(frictionless())
    half = LQ - 0.25e-3
    y = make_state((0.0, half, -5.0), (0.0, -half, -5.0), vel_ned=((0.0, 0.5, 0.0), (0.0, -0.5, 0.0)))
    y0 = y.copy()
    diag = np.zeros(dyn.DIAG_SIZE)
    _, status = dyn.rk4_steps(y, np.zeros(8), prm, 1e-2, 1, diag)
    assert status == dyn.STATUS_CABLE_LIMIT
    np.testing.assert_array_equal(y, y0)
    assert np.isfinite(diag).all()


@pytest.mark.parametrize(
    ("p2", "swing", "status"),
    [
        ((0.0, 0.0, -5.0), (0.0, 0.0, 0.0, 0.0), dyn.STATUS_COINCIDENT),  # both vehicles at one point
        ((0.0, 0.0, -4.5), (0.0, 0.0, 0.0, 0.0), dyn.STATUS_STACKED),  # vehicle 2 0.5 m below vehicle 1
        # L = 1 m: c = sqrt(l_q^2 - 1/4) = 0.4999 m, and beta with l cos(beta) = -c puts the payload on AB
        ((0.0, -1.0, -5.0), (0.0, math.acos(-math.sqrt(LQ**2 - 0.25) / L_LOW), 0.0, 0.0), dyn.STATUS_PAYLOAD_AT_KNOT),
    ],
)
def test_each_singular_geometry_is_its_own_status_and_the_plant_refuses_to_start_there(p2, swing, status) -> None:
    """payload_kinematics divides by L, by L cos(gamma) and by r = c + l cos(beta); at each of those zeros
    the kernel used to raise ZeroDivisionError (a plant server's loop died with it). Now each is a status
    with its own reason, y stays as it was, and a Plant cannot be built in such a state."""
    from sim_plant.plant import FAULT_REASONS

    prm = param_vector(frictionless())
    y = make_state((0.0, 0.0, -5.0), p2, swing=swing)
    y0 = y.copy()
    _, got = dyn.rk4_steps(y, np.zeros(8), prm, 1e-3, 5, np.zeros(dyn.DIAG_SIZE))
    assert got == status
    np.testing.assert_array_equal(y, y0)
    if swing == (0.0, 0.0, 0.0, 0.0):
        with pytest.raises(ValueError, match="outside the model's domain") as info:
            Plant(load_vehicle(), (0.0, 0.0, -5.0), p2)
        assert FAULT_REASONS[status] in str(info.value)


def test_after_the_release_the_vehicles_may_meet_and_part_freely() -> None:
    """Released, the cables carry no force: vehicles 2 l_q apart or at one point are no fault, only the
    (notional) payload position is undefined (NaN); the vehicles' states stay finite."""
    prm = param_vector(frictionless())
    prm[dyn.P_RELEASED] = 1.0
    for p2 in ((0.0, 0.0, -5.0), (0.0, -3.0, -5.0)):
        y = make_state((0.0, 0.0, -5.0), p2, vel_ned=((0.0, 0.3, 0.0), (0.0, -0.3, 0.0)))
        diag = np.zeros(dyn.DIAG_SIZE)
        _, status = dyn.rk4_steps(y, np.zeros(8), prm, 1e-3, 10, diag)
        assert status == dyn.STATUS_OK
        assert np.isfinite(y).all()
        assert y[1] == pytest.approx(0.003, abs=1e-9)  # vehicle 1 moved on at 0.3 m/s (free fall is along z)
    assert np.isnan(diag[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3]).all()
