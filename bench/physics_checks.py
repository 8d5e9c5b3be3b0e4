"""Print the plant's physics figures: energy drift, swing periods, static forces, RK4 order.

Usage: .venv/bin/python bench/physics_checks.py
The same checks, with their limits, are asserted by tests/test_physics.py.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ground.config import load_vehicle
from sim_plant import dynamics as dyn
from sim_plant.plant import param_vector

P1, P2 = (0.0, 0.0, -1.0), (0.0, -1.0, -1.0)


def held_state(alpha: float, beta: float) -> np.ndarray:
    y = np.zeros(dyn.STATE_SIZE)
    y[0:3], y[dyn.QUAD_STRIDE : dyn.QUAD_STRIDE + 3] = P1, P2
    y[dyn.PAYLOAD], y[dyn.PAYLOAD + 1] = alpha, beta
    return y


def payload_energy(y: np.ndarray, prm: np.ndarray) -> float:
    d = np.zeros(dyn.DIAG_SIZE)
    dyn.rk4_steps(y.copy(), np.zeros(8), prm, 1e-3, 0, d)
    v, p = d[dyn.D_PAYLOAD_VEL : dyn.D_PAYLOAD_VEL + 3], d[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3]
    return 0.5 * prm[dyn.P_MP] * float(v @ v) - prm[dyn.P_MP] * prm[dyn.P_G] * p[2]


def period(prm: np.ndarray, index: int, dt: float = 1e-4, t_end: float = 10.0) -> float:
    """Mean period from interpolated upward zero crossings of the angle's rate."""
    y = held_state(0.01 if index == 0 else 0.0, 0.01 if index == 1 else 0.0)
    d = np.zeros(dyn.DIAG_SIZE)
    rate = dyn.PAYLOAD + 2 + index
    crossings, t, prev = [], 0.0, y[rate]
    for _ in range(int(t_end / dt)):
        dyn.rk4_steps(y, np.zeros(8), prm, dt, 1, d)
        t += dt
        if prev < 0.0 <= y[rate]:
            crossings.append(t - dt * y[rate] / (y[rate] - prev))
        prev = y[rate]
    return float(np.mean(np.diff(crossings)))


def main() -> None:
    vp = load_vehicle()
    vp = replace(vp, drag_coeff_kg_m=0.0, payload_drag_coeff_kg_m=0.0)
    prm = param_vector(vp, fix_quads=True)
    g, l, lq, mp = vp.gravity_m_s2, vp.lower_cable_m, vp.upper_cable_m, vp.payload_mass_kg
    L = math.dist(P1, P2)
    c = math.sqrt(lq * lq - L * L / 4)

    y = held_state(0.4, 0.4)
    e0 = payload_energy(y, prm)
    dyn.rk4_steps(y, np.zeros(8), prm, 1e-3, 10_000, np.zeros(dyn.DIAG_SIZE))
    print(f"energy drift, vehicles held, 0.4 rad swings, 10 s at 1 kHz: {(payload_energy(y, prm) - e0) / e0:.2e}")

    for name, idx, length in (("alpha", 0, c + l), ("beta", 1, l)):
        want = 2 * math.pi * math.sqrt(length / g)
        got = period(prm, idx)
        print(f"{name} small-swing period: {got:.7f} s, 2 pi sqrt(len/g) = {want:.7f} s, error {got / want - 1:+.1e}")

    d = np.zeros(dyn.DIAG_SIZE)
    dyn.rk4_steps(held_state(0.0, 0.0), np.zeros(8), prm, 1e-3, 0, d)
    half = math.asin(0.5 * L / lq)
    lateral = abs(d[dyn.D_CABLE1 + 1])
    print(f"static: T_p = {d[dyn.D_TENSION]:.6f} N (m_p g = {mp * g:.6f}); lateral force per vehicle "
          f"{lateral:.6f} N (m_p g/2 tan(lambda/2) = {mp * g / 2 * math.tan(half):.6f})")  # fmt: skip

    free = param_vector(vp)
    y0 = held_state(0.3, -0.2)
    y0[dyn.ROTOR : dyn.ROTOR + 4] = y0[dyn.QUAD_STRIDE + dyn.ROTOR : dyn.QUAD_STRIDE + dyn.ROTOR + 4] = 630.0
    w = np.full(8, 630.0)

    def run(dt: float) -> np.ndarray:
        y = y0.copy()
        dyn.rk4_steps(y, w, free, dt, int(round(1.0 / dt)), np.zeros(dyn.DIAG_SIZE))
        return y

    ref = run(0.01 / 8)
    e1, e2 = np.linalg.norm(run(0.01) - ref), np.linalg.norm(run(0.005) - ref)
    print(f"RK4 order: error ratio when dt halves (coupled swinging state, 1 s): {e1 / e2:.1f} (16 for 4th order)")


if __name__ == "__main__":
    main()
