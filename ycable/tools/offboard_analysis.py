"""The offboard case of the linear analysis: the cooperative position loop on an autopilot's attitude loop.

Around hover the offboard path of one channel is linear. Vehicle i's acceleration follows its
command u_i through the autopilot, ``a_i = G(s) u_i``: for x and y the command conversion (58)
theta_d = -u_x / g becomes an attitude setpoint that the autopilot follows with delay + 2nd order
(``a_x = -g theta``); for z the thrust (55) through delay + the motors' first order. The setpoint is
held for one period and the position sampled once per period: one more setpoint period of delay.

The control is (39) with the PD (42), the consensus term (46)-(47) and the UDE (54),
``u = u_t + u_c - f_hat`` with ``T f_hat' = a - u_t - u_c``; the lag-aware UDE
(:mod:`flightstack.autopilot_response`) integrates the model's delivered acceleration instead,
``T f_hat' = a - G_m u - f_hat``. Vehicle 2's tracking term is vehicle 1's (44), so with identical
vehicles the two loops separate into modes:

* vehicle 1's tracking error, closed by C(s) = k_p + k_d s;
* the relative error (vehicle 2 minus vehicle 1, the formation), by C(s) = 2 alpha + 2 beta s, which
  also waits for the peer's packet (``peer_delay_s``).

Broken at the autopilot's input, each mode's loop is (docs/offboard.md derives it)

    L(s) = G(s) [C(s) (T s + 1) / s^2 + 1] / (T s + 1 - G_m(s)),

with G_m = 1 for the plain UDE (then L = G [C (T s + 1) / (T s^3) + 1 / (T s)]) and G_m the model of
G for the lag-aware one. With the vehicle's linear drag c (``s^2 x = G u - c s x + d``) and c_m the
drag the lag-aware UDE expects (0 for the paper's),

    L(s) = G [C (T s + 1) + s^2 + c_m s] / ((s^2 + c s)(T s + 1 - G_m)).

This module computes each loop's crossover, phase margin, gain margins and delay margin on a
frequency grid with the delays exact, and the margins with the plant perturbed off the model;
closed-loop stability is checked on the roots of 1 + L with each delay
as a Pade approximant. Saturation (tilt, thrust limits) is outside the linear model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import factorial

import numpy as np

from flightstack.autopilot_response import delay_ticks
from ground.config import Gains
from ground.offboard_gains import AutopilotModel, OffboardGains

PADE_ORDER = 6
REJECTION_AT_RAD_S = (0.1, 0.3, 1.0)
FREQS_RAD_S = np.logspace(-2, 3, 40001)
MODES = ("vehicle 1 tracking", "relative (formation)")


@dataclass(frozen=True)
class Response:
    """exp(-delay s) times a 2nd order (natural_freq_rad_s, damping) or a 1st order (time_constant_s)."""

    delay_s: float
    natural_freq_rad_s: float | None = None
    damping: float | None = None
    time_constant_s: float | None = None

    def rational(self) -> tuple[np.ndarray, np.ndarray]:
        """Without its delay, as polynomial coefficients (highest power first)."""
        if self.natural_freq_rad_s is not None:
            w, z = self.natural_freq_rad_s, float(self.damping or 0.0)
            return np.array([w * w]), np.array([1.0, 2 * z * w, w * w])
        tau = float(self.time_constant_s or 0.0)
        return np.array([1.0]), (np.array([tau, 1.0]) if tau > 0 else np.array([1.0]))

    def at(self, s: np.ndarray) -> np.ndarray:
        num, den = self.rational()
        return np.polyval(num, s) / np.polyval(den, s) * np.exp(-self.delay_s * s)

    def with_pade(self) -> tuple[np.ndarray, np.ndarray]:
        num, den = self.rational()
        pn, pd = pade(self.delay_s, PADE_ORDER)
        return np.polymul(num, pn), np.polymul(den, pd)


UNITY = Response(0.0, time_constant_s=0.0)  # G_m of the plain UDE


@dataclass(frozen=True)
class Loop:
    """One mode of one channel: C = kp + kd s, the UDE (T, its model G_m) and the plant G."""

    channel: str
    mode: str
    kp: float
    kd: float
    t_ude_s: float
    plant: Response
    model: Response = UNITY
    drag_per_s: float = 0.0  # the vehicle's linear drag c: s^2 x = G u - c s x + d
    model_drag_per_s: float = 0.0  # the drag the lag-aware UDE expects (0 for the paper's UDE)

    def response(self, w_rad_s: np.ndarray) -> np.ndarray:
        """L(j w) = G [C (T s + 1) + s^2 + c_m s] / ((s^2 + c s)(T s + 1 - G_m))."""
        s = 1j * w_rad_s
        t, c = self.t_ude_s, self.kp + self.kd * s
        num = self.plant.at(s) * (c * (t * s + 1) + s**2 + self.model_drag_per_s * s)
        return num / ((s**2 + self.drag_per_s * s) * (t * s + 1 - self.model.at(s)))

    def closed_loop_poles(self) -> np.ndarray:
        """Roots of 1 + L(s) = 0 with each delay as a Pade approximant of order ``PADE_ORDER``."""
        ng, dg = self.plant.with_pade()
        nm, dm = self.model.with_pade()
        t = self.t_ude_s
        # L = (ng / dg) [(kd s + kp)(T s + 1) + s^2 + c_m s] dm / ((s^2 + c s) [(T s + 1) dm - nm])
        ctrl = np.polyadd(np.polymul([self.kd, self.kp], [t, 1.0]), [1.0, self.model_drag_per_s, 0.0])
        l_num = np.polymul(np.polymul(ng, ctrl), dm)
        l_den = np.polymul(np.polymul(dg, [1.0, self.drag_per_s, 0.0]), np.polysub(np.polymul([t, 1.0], dm), nm))
        return np.roots(np.polyadd(l_den, l_num))


@dataclass(frozen=True)
class Margins:
    crossover_rad_s: float  # the highest gain crossover
    phase_margin_deg: float  # the smallest over the gain crossovers
    delay_margin_s: float  # the smallest extra delay that destabilises: PM / crossover, over the crossovers
    gain_margin_up_db: float  # how much more gain (phase crossings above the crossover); inf if none
    gain_margin_down_db: float  # how much less gain (phase crossings below it); inf if none
    spectral_abscissa: float  # of the closed loop (Pade), 1/s: < 0 is stable

    @property
    def stable(self) -> bool:
        return self.spectral_abscissa < 0


def pade(delay_s: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Pade approximant of exp(-delay s): (numerator, denominator), highest power first."""
    if delay_s <= 0:
        return np.array([1.0]), np.array([1.0])
    n = order
    c = [
        factorial(2 * n - k) * factorial(n) / (factorial(2 * n) * factorial(k) * factorial(n - k)) for k in range(n + 1)
    ]
    num = np.array([c[k] * (-delay_s) ** k for k in range(n, -1, -1)])
    den = np.array([c[k] * delay_s**k for k in range(n, -1, -1)])
    return num, den


def margins(loop: Loop, w_rad_s: np.ndarray = FREQS_RAD_S) -> Margins:
    """The loop's margins on the grid ``w_rad_s`` (module docstring)."""
    lw = loop.response(w_rad_s)
    mag_db = 20 * np.log10(np.abs(lw))
    phase = np.unwrap(np.angle(lw))
    cross = np.nonzero(np.diff(np.sign(mag_db)) != 0)[0]
    pms, dms = [], []
    for i in cross:
        pm = math.degrees(float(phase[i])) + 180.0
        pm = (pm + 180.0) % 360.0 - 180.0  # the distance to the nearest -180 (mod 360)
        pms.append(pm)
        dms.append(math.radians(pm) / float(w_rad_s[i]) if pm > 0 else 0.0)
    wc = float(w_rad_s[cross[-1]]) if len(cross) else math.nan
    k = np.floor((np.degrees(phase) + 180.0) / 360.0)  # which -180 + 360 k band the phase is in
    phase_cross = np.nonzero(np.diff(k) != 0)[0]
    up = [-float(mag_db[i]) for i in phase_cross if w_rad_s[i] > wc]
    down = [float(mag_db[i]) for i in phase_cross if w_rad_s[i] < wc]
    poles = loop.closed_loop_poles()
    return Margins(
        crossover_rad_s=wc,
        phase_margin_deg=min(pms) if pms else math.nan,
        delay_margin_s=min(dms) if dms else math.nan,
        gain_margin_up_db=min(up) if up else math.inf,
        gain_margin_down_db=min(down) if down else math.inf,
        spectral_abscissa=float(np.max(poles.real)),
    )


@dataclass(frozen=True)
class Perturbation:
    """The real autopilot off its model: more (or less) delay, another natural frequency and damping."""

    delay_s: float = 0.0
    freq_scale: float = 1.0
    damping_delta: float = 0.0
    drag_scale: float = 1.0

    def __str__(self) -> str:
        return (f"delay {1e3 * self.delay_s:+.0f} ms, w_n x{self.freq_scale:g}, zeta {self.damping_delta:+g}, "
                f"drag x{self.drag_scale:g}")  # fmt: skip


NOMINAL = Perturbation()


def perturbations(og: OffboardGains) -> list[Perturbation]:
    """The corners of the model error the requirements name (delay, natural frequency, damping)."""
    r = og.requirements
    return [Perturbation(delay_s=d) for d in (-r.robust_delay_s, r.robust_delay_s)] + [
        Perturbation(freq_scale=1.0 + f) for f in (-r.robust_freq_fraction, r.robust_freq_fraction)
    ] + [Perturbation(damping_delta=z) for z in (-r.robust_damping, r.robust_damping)] + [
        Perturbation(drag_scale=k) for k in (0.0, 2.0)
    ]  # fmt: skip


def loops(gains: Gains, model: AutopilotModel, setpoint_hz: float, peer_delay_s: float, ude_min_ticks: float = 0.0,
          lag_aware: bool = False, error: Perturbation = NOMINAL) -> list[Loop]:  # fmt: skip
    """The four loops (x and z channels; y is x's twin) of ``gains`` on ``model`` at ``setpoint_hz``.

    T is epsilon T*, raised to ``ude_min_ticks`` setpoint periods as the offboard loop raises it. The
    plant is ``model`` moved by ``error`` plus one setpoint period of delay (hold and sample); the
    lag-aware UDE's G_m is ``model`` as :class:`~flightstack.autopilot_response.AutopilotResponse`
    applies it (its delay in whole ticks).
    """
    dt = 1.0 / setpoint_hz
    out = []
    for channel in ("x", "z"):
        ch = gains.channels[channel]
        t_ude = max(gains.ude_time_constant(channel), ude_min_ticks * dt)
        if channel == "x":
            w, z = model.attitude_natural_freq_rad_s, model.attitude_damping
            d = model.attitude_delay_s + model.estimate_delay_s  # the estimate's lag is in the loop too
            nominal = Response(delay_ticks(d, dt) * dt, natural_freq_rad_s=w, damping=z)
            plant = Response(d + dt + error.delay_s, natural_freq_rad_s=w * error.freq_scale,
                             damping=max(0.05, z + error.damping_delta))  # fmt: skip
        else:
            tau, d = model.thrust_time_constant_s, model.thrust_delay_s + model.estimate_delay_s
            nominal = Response(delay_ticks(d, dt) * dt, time_constant_s=tau)
            plant = Response(d + dt + error.delay_s, time_constant_s=tau / error.freq_scale)
        g_m = nominal if lag_aware else UNITY
        drag, drag_m = model.drag_per_s * error.drag_scale, (model.drag_per_s if lag_aware else 0.0)
        out.append(Loop(channel, MODES[0], ch.kp, ch.kd, t_ude, plant, g_m, drag, drag_m))
        peer = Response(plant.delay_s + peer_delay_s, plant.natural_freq_rad_s, plant.damping, plant.time_constant_s)
        out.append(Loop(channel, MODES[1], 2 * ch.alpha, 2 * ch.beta, t_ude, peer, g_m, drag, drag_m))
    return out


def shortfalls(m: Margins, og: OffboardGains, perturbed: bool = False) -> list[str]:
    """What ``m`` lacks of the requirements ([] when it meets them all); ``perturbed``: the weaker ones that
    hold with the plant off its model."""
    r = og.requirements
    pm_min = r.robust_phase_margin_deg if perturbed else r.phase_margin_deg
    gm_min = r.robust_gain_margin_db if perturbed else r.gain_margin_db
    dm_min = r.robust_delay_margin_s if perturbed else r.delay_margin_s
    out = []
    if not m.stable:
        out.append(f"unstable (max Re {m.spectral_abscissa:+.2f} 1/s)")
    if not m.phase_margin_deg >= pm_min:
        out.append(f"phase margin {m.phase_margin_deg:.1f} < {pm_min:g} deg")
    if not m.gain_margin_up_db >= gm_min:
        out.append(f"gain margin {m.gain_margin_up_db:.1f} < {gm_min:g} dB")
    if not m.gain_margin_down_db >= gm_min:
        out.append(f"gain reduction margin {m.gain_margin_down_db:.1f} < {gm_min:g} dB")
    if not m.delay_margin_s >= dm_min:
        out.append(f"delay margin {1e3 * m.delay_margin_s:.0f} < {1e3 * dm_min:.0f} ms")
    return out


def disturbance_rejection(loop: Loop, w_rad_s: np.ndarray) -> np.ndarray:
    """|x / d|(j w) [m per m/s^2]: the error an acceleration disturbance d leaves, 1 / |(s^2 + c s)(1 + L)|."""
    s = 1j * w_rad_s
    return np.abs(1.0 / ((s**2 + loop.drag_per_s * s) * (1.0 + loop.response(w_rad_s))))


def table(gains: Gains, og: OffboardGains, model_name: str, setpoint_hz: float, ude_min_ticks: float,
          lag_aware: bool) -> list[str]:  # fmt: skip
    """Printable lines: each loop's margins for ``gains`` on the named model, its disturbance rejection, and
    the worst margins over the model errors of the requirements."""
    model, peer_s = og.models[model_name], og.requirements.peer_delay_s
    nominal = loops(gains, model, setpoint_hz, peer_s, ude_min_ticks, lag_aware)
    off = [loops(gains, model, setpoint_hz, peer_s, ude_min_ticks, lag_aware, e) for e in perturbations(og)]
    w = np.array(REJECTION_AT_RAD_S)
    lines = []
    for i, loop in enumerate(nominal):
        m = margins(loop)
        verdict = "; ".join(shortfalls(m, og)) or "meets the requirements"
        rej = ", ".join(f"{r * 100:.1f}" for r in disturbance_rejection(loop, w))
        lines.append(
            f"  {loop.channel} {loop.mode:<21} C = {loop.kp:g} + {loop.kd:g} s, T = {1e3 * loop.t_ude_s:.0f} ms: "
            f"crossover {m.crossover_rad_s:.2f} rad/s, PM {m.phase_margin_deg:+.1f} deg, "
            f"GM +{m.gain_margin_up_db:.1f}/-{m.gain_margin_down_db:.1f} dB, delay margin "
            f"{1e3 * m.delay_margin_s:.0f} ms, max Re {m.spectral_abscissa:+.2f} 1/s -> {verdict}"
        )
        lines.append(f"      error per 1 m/s^2 of disturbance at {', '.join(f'{x:g}' for x in w)} rad/s: {rej} cm")
        worst = min((margins(o[i]) for o in off), key=lambda mm: mm.phase_margin_deg)
        problems = [p for o in off for p in shortfalls(margins(o[i]), og, perturbed=True)]
        lines.append(f"      model off by the requirements' errors: worst PM {worst.phase_margin_deg:+.1f} deg -> "
                     + ("; ".join(sorted(set(problems))) or "meets the weaker requirements"))  # fmt: skip
    return lines
