"""Linearised closed loop of the x channel with the attitude cascade, for Remark 3's choice.

Remark 3 offers two ways to get the attitude reference derivatives eta_d', eta_d'' needed by (43)
and (45): set them to zero, or differentiate eta_d numerically. Around hover (psi = 0, F = m g) the
x channel of both vehicles with (42), (44), (46), (47), the UDEs (54) in x and theta, the command
conversion theta_d = -u_x / g of (58) and the attitude loop (43)/(45) is linear; its eigenvalues
decide which option the loop needs. ``python -m ycable.tools.linear_analysis`` prints them;
``--offboard`` prints the offboard path's margins on the autopilots' attitude loops instead
(:mod:`ycable.tools.offboard_analysis`).
"""

from __future__ import annotations

import argparse
from typing import Literal

import numpy as np

from ground.config import Gains, load_gains
from ground.offboard_config import load_offboard
from ground.offboard_gains import MODEL_NAMES, load_offboard_gains
from ycable.tools.offboard_analysis import loops, margins, table

Option = Literal["zero", "first", "full"]
OPTIONS: tuple[Option, ...] = ("zero", "first", "full")
# per-vehicle states: x, x', theta, theta', filtered theta_d and its rate, UDE estimates of x and theta
X, V, TH, W, TF, TFD, FX, FTH = range(8)
NV = 8


def closed_loop_matrix(gains: Gains, option: Option, ude: bool = True, g: float = 9.8) -> np.ndarray:
    """A of x' = A x for both vehicles' x channels (16 states: vehicle 1 then vehicle 2).

    option: "zero" sets eta_d' = eta_d'' = 0; "first" uses the command filter's eta_d' only; "full"
    uses eta_d' and eta_d'' (what the flight stack does). Filter states are frozen (decaying at the
    filter rate, uncoupled) under "zero" so that they add no spurious eigenvalue at the origin.
    """
    cx, cth = gains.channels["x"], gains.channels["theta"]
    w, z = gains.att_ref_freq_rad_s, gains.att_ref_damping
    n = 2 * NV
    A = np.zeros((n, n))

    def e(i: int, k: int) -> np.ndarray:
        row = np.zeros(n)
        row[NV * i + k] = 1.0
        return row

    u_t = [-cx.kp * e(0, X) - cx.kd * e(0, V), None]
    u_c = [
        cx.alpha * (e(1, X) - e(0, X)) + cx.beta * (e(1, V) - e(0, V)),  # (46)
        cx.alpha * (e(0, X) - e(1, X)) + cx.beta * (e(0, V) - e(1, V)),  # (47)
    ]
    u_t[1] = u_t[0]  # (44): u_2t = u_1t + Delta_2'' with a constant offset
    for i in range(2):
        o = NV * i
        u_x = u_t[i] + u_c[i] - (e(i, FX) if ude else 0.0)
        theta_d = -u_x / g
        acc_x = -g * e(i, TH)
        if option == "zero":
            ref, ref_rate, ref_acc = theta_d, 0.0 * theta_d, 0.0 * theta_d
            A[o + TF, o + TF] = A[o + TFD, o + TFD] = -w
        else:
            ref, ref_rate = e(i, TF), e(i, TFD)
            ref_acc = w * w * (theta_d - e(i, TF)) - 2 * z * w * e(i, TFD)
            A[o + TF] = e(i, TFD)
            A[o + TFD] = ref_acc
            if option == "first":
                ref_acc = 0.0 * ref_acc
        u_t_th = ref_acc + cth.kp * (ref - e(i, TH)) + cth.kd * (ref_rate - e(i, W))
        u_th = u_t_th - (e(i, FTH) if ude else 0.0)
        A[o + X] = e(i, V)
        A[o + V] = acc_x
        A[o + TH] = e(i, W)
        A[o + W] = u_th
        if ude:  # (54) differentiated: T f_hat' = xi'' - u_t - u_c
            A[o + FX] = (acc_x - u_t[i] - u_c[i]) / gains.ude_time_constant("x")
            A[o + FTH] = (u_th - u_t_th) / gains.ude_time_constant("theta")
        else:
            A[o + FX, o + FX] = A[o + FTH, o + FTH] = -1.0
    return A


def spectral_abscissa(A: np.ndarray) -> float:
    """Largest real part of the eigenvalues: < 0 means exponentially stable."""
    return float(np.max(np.linalg.eigvals(A).real))


def offboard_report() -> None:
    """The offboard path: Table 3 and the offboard gains on each autopilot model; stability over the epsilons."""
    gains, og, ocfg = load_gains(), load_offboard_gains(), load_offboard()
    hz, ticks = ocfg.setpoint_hz, ocfg.ude_min_ticks
    for name in MODEL_NAMES:
        print(f"{name}: {og.models[name].source}")
        print(f"  Table 3 gains (gains.toml), the paper's UDE, epsilon {gains.epsilon:g}, {hz:g} Hz setpoints:")
        print("\n".join(table(gains, og, name, hz, ticks, lag_aware=False)))
        kind = "lag-aware" if og.lag_aware else "the paper's"
        print(f"  offboard gains ({og.source}), {kind} UDE, epsilon {gains.epsilon:g}:")
        print("\n".join(table(og.apply(gains), og, name, hz, ticks, og.lag_aware)))
        worst = {
            eps: max(margins(lp).spectral_abscissa for lp in
                     loops(og.apply(gains.with_epsilon(eps)), og.models[name], hz, og.requirements.peer_delay_s, ticks,
                           og.lag_aware))
            for eps in og.requirements.epsilons
        }  # fmt: skip
        print("  offboard gains, slowest closed-loop pole over epsilon: "
              + ", ".join(f"{eps:g}: {a:+.2f} 1/s" for eps, a in worst.items()))  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--offboard", action="store_true", help="the offboard path on the autopilots' attitude loops")
    if parser.parse_args(argv).offboard:
        offboard_report()
        return
    gains = load_gains()
    print(f"x-channel cascade, Table 3 gains, command filter {gains.att_ref_freq_rad_s:g} rad/s")
    for eps in (0.5, 1.0, 2.0, 5.0):
        g = gains.with_epsilon(eps)
        row = ", ".join(f"{opt}: {spectral_abscissa(closed_loop_matrix(g, opt)):+.3f}" for opt in OPTIONS)
        print(f"  epsilon {eps:g}: max Re(lambda) [1/s]  {row}")
    row = ", ".join(f"{opt}: {spectral_abscissa(closed_loop_matrix(gains, opt, ude=False)):+.3f}" for opt in OPTIONS)
    print(f"  no UDE:      max Re(lambda) [1/s]  {row}")


if __name__ == "__main__":
    main()
