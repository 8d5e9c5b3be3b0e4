"""Attitude step and frequency response: the pattern, the figures, the model fit, and the stand-in's flight.

The analysis half (``step_figures``, ``sine_fit``, ``fit_model`` ...) is what
``bench/px4_attitude_response.py`` computes on a real PX4 flight; the flight half
(:func:`fly_standin`) flies the same pattern in process on a simulated vehicle (the plant and the
vehicle's own attitude loop, :class:`~sim_plant.onboard_controller.OnboardController`, no sockets)
and :func:`summarize` reduces either to the figures ``tests/data/px4_attitude_reference.toml`` holds.

    python -m ycable.tools.attitude_response [--autopilot px4|ardupilot] [--legacy] [--fit]

prints the stand-in's figures beside real PX4's (the reference file). ``--legacy`` flies the
project's own attitude law instead (the stand-in before it modelled PX4's loop).
"""

from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter

REFERENCE_FILE = Path(__file__).resolve().parents[2] / "tests" / "data" / "px4_attitude_reference.toml"

# --- the pattern (the real flight's, bench/px4_attitude_response.py) -------------------------------------
STEP_AMPLITUDES_DEG = (5.0, 10.0)
STEP_HOLD_S = 1.0
SINE_AMPLITUDE_DEG = 4.0
SINE_FREQS_HZ = (0.5, 1.0, 2.0, 4.0)
SINE_CYCLES = {0.5: 4, 1.0: 6, 2.0: 10, 4.0: 16}  # the 4 Hz response (~0.5 deg) is near the hover wander
SETPOINT_HZ = 100.0

# --- the analysis --------------------------------------------------------------------------------------
PRE_STEP_S = 0.2  # baseline window before a step
FINAL_FRACTION = 0.3  # steady state: the mean over the last 30 % of the hold
FIT_DT_S = 0.0005
FIT_DELAYS_S = np.arange(0.0, 0.1001, 0.002)  # coarse grid of the delay, then +-2 ms around the best at FIT_DT_S


@dataclass
class Block:
    name: str
    kind: str  # "step" or "sine"
    axis: str  # "roll" or "pitch"
    amplitude_deg: float
    freq_hz: float = 0.0
    t0_host_s: float = math.nan  # the pattern itself, after recentering and level
    t1_host_s: float = math.nan

    def angle_deg(self, t_s: float) -> tuple[float, bool]:
        """The commanded angle ``t_s`` into the pattern, and whether the pattern is still running."""
        if self.kind == "step":
            seq = (0.0, 1.0, 0.0, -1.0, 0.0)
            k = int(t_s // STEP_HOLD_S)
            return (self.amplitude_deg * seq[k], True) if k < len(seq) else (0.0, False)
        dur = SINE_CYCLES[self.freq_hz] / self.freq_hz
        if t_s >= dur:
            return 0.0, False
        return self.amplitude_deg * math.sin(2 * math.pi * self.freq_hz * t_s), True


def flight_plan() -> list[Block]:
    blocks = [Block(f"{ax} steps {a:g} deg", "step", ax, a) for ax in ("roll", "pitch") for a in STEP_AMPLITUDES_DEG]
    blocks += [Block(f"roll sine {f:g} Hz", "sine", "roll", SINE_AMPLITUDE_DEG, f) for f in SINE_FREQS_HZ]
    return blocks


def crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """First time ``y`` reaches ``level`` (linear interpolation between samples); NaN if never."""
    idx = np.nonzero(y >= level)[0]
    if len(idx) == 0:
        return math.nan
    k = idx[0]
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) * (t[k] - t[k - 1]) / (y[k] - y[k - 1]))


@dataclass
class StepFigures:
    axis: str
    from_deg: float
    to_deg: float
    delay_s: float
    rise_s: float
    overshoot_pct: float
    settle_s: float
    settle5_s: float
    ss_error_deg: float


def step_figures(axis: str, t_cmd: float, s0: float, s1: float, t_end: float, t_m: np.ndarray,
                 a_m: np.ndarray) -> StepFigures:  # fmt: skip
    """The figures of one commanded step ``s0`` -> ``s1`` [rad] sent at PX4 time ``t_cmd``, held until ``t_end``."""
    pre = (t_m >= t_cmd - PRE_STEP_S) & (t_m < t_cmd)
    win = (t_m >= t_cmd) & (t_m < t_end)
    base = float(a_m[pre].mean()) if pre.any() else s0
    t, y = t_m[win] - t_cmd, (a_m[win] - base) / (s1 - s0)  # 0 -> 1
    n_final = max(3, int(FINAL_FRACTION * len(y)))
    y_final = float(y[-n_final:].mean())
    delay = crossing(t, y, 0.05)
    rise = crossing(t, y, 0.9 * y_final) - crossing(t, y, 0.1 * y_final)
    overshoot = max(0.0, 100.0 * (float(y.max()) - y_final) / y_final)
    ss_err = math.degrees(s1 - float(a_m[win][-n_final:].mean()))
    return StepFigures(axis, math.degrees(s0), math.degrees(s1), delay, rise, overshoot, settling(t, y, y_final, 0.02),
                       settling(t, y, y_final, 0.05), ss_err)  # fmt: skip


def settling(t: np.ndarray, y: np.ndarray, y_final: float, band: float) -> float:
    """Time after which ``y`` stays within ``band`` (of the step) of ``y_final``; NaN if it ends outside."""
    out = np.nonzero(np.abs(y - y_final) > band)[0]
    if not len(out):
        return 0.0
    return float(t[out[-1] + 1]) if out[-1] + 1 < len(t) else math.nan


def sine_fit(t: np.ndarray, y: np.ndarray, f_hz: float) -> complex:
    """Least-squares phasor of ``y`` at ``f_hz``: y ~ c + Re(P exp(j w t)) with P = a - j b for a cos + b sin."""
    w = 2 * math.pi * f_hz
    A = np.column_stack([np.ones_like(t), np.cos(w * t), np.sin(w * t)])
    c = np.linalg.lstsq(A, y, rcond=None)[0]
    return complex(c[1], -c[2])


def model_response(t_grid: np.ndarray, u_grid: np.ndarray, y0: float, wn: float, zeta: float) -> np.ndarray:
    """y of wn^2 / (s^2 + 2 zeta wn s + wn^2) to the input samples ``u_grid`` (ZOH), at rest at ``y0``."""
    dt = float(t_grid[1] - t_grid[0])
    b, a, _ = cont2discrete(([wn * wn], [1.0, 2 * zeta * wn, wn * wn]), dt, method="zoh")
    return y0 + lfilter(np.ravel(b), a, u_grid - y0)


@dataclass
class ModelFit:
    axis: str
    delay_s: float
    wn_rad_s: float
    zeta: float
    rms_deg: float
    n_samples: int

    def response(self, f_hz: float) -> complex:
        w = 2 * math.pi * f_hz
        return (
            self.wn_rad_s**2
            / (self.wn_rad_s**2 - w * w + 2j * self.zeta * self.wn_rad_s * w)
            * np.exp(-1j * w * self.delay_s)
        )


def fit_model(axis: str, segments: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]) -> ModelFit:
    """Delay + second order fitted to ``segments`` (setpoint times/values, measured times/values, PX4 s, rad).

    For each delay on a grid (2 ms, then 0.5 ms around the best), natural frequency and damping by
    least squares; the best of all.
    The command is zero-order held at its (mapped) send times and delayed on a 0.5 ms grid.
    """
    prepared = []
    for t_sp, u_sp, t_m, y_m in segments:
        t0, t1 = t_m[0], t_m[-1]
        grid = np.arange(t0, t1 + FIT_DT_S, FIT_DT_S)
        prepared.append((grid, t_sp, u_sp, t_m, y_m))

    def residuals(x: np.ndarray, delay: float) -> np.ndarray:
        wn, zeta = x
        out = []
        for grid, t_sp, u_sp, t_m, y_m in prepared:
            k = np.searchsorted(t_sp, grid - delay, side="right") - 1
            u = np.where(k >= 0, u_sp[np.clip(k, 0, None)], u_sp[0])
            y = model_response(grid, u, float(y_m[0]), wn, zeta)
            out.append(np.interp(t_m, grid, y) - y_m)
        return np.concatenate(out)

    def best_of(delays: np.ndarray, x0: np.ndarray) -> tuple[float, float, np.ndarray]:
        best = (math.inf, math.nan, x0)
        for delay in delays:
            r = least_squares(residuals, x0, args=(float(delay),), bounds=([1.0, 0.05], [200.0, 5.0]))
            cost = float(np.mean(r.fun**2))
            if cost < best[0]:
                best, x0 = (cost, float(delay), r.x), r.x
        return best

    _, coarse, x_c = best_of(FIT_DELAYS_S, np.array([20.0, 0.7]))
    fine = np.arange(max(0.0, coarse - 0.002), coarse + 0.00201, FIT_DT_S)
    cost, delay, (wn, zeta) = best_of(fine, x_c)
    n = sum(len(s[2]) for s in segments)
    return ModelFit(axis, delay, float(wn), float(zeta), math.degrees(math.sqrt(cost)), n)


def fmt(x: float, scale: float = 1.0, width: int = 7, prec: int = 1) -> str:
    return f"{'n/a':>{width}}" if not math.isfinite(x) else f"{x * scale:{width}.{prec}f}"


# ================================================================================================
# the stand-in: the same pattern flown in process (plant + the vehicle's own attitude loop)
# ================================================================================================
ALT_KP, ALT_KD = 1.0, 1.5  # the real bench's altitude hold in the thrust [1/s^2, 1/s]
LEVEL_S = 1.5  # level hover before each block (the real bench: recenter, then 1.5 s level)
START_NED_M = ((0.0, 0.0, -5.0), (0.0, 1.0, -5.0))  # vehicle 0 flies; the payload is released at t = 0


@dataclass
class Response:
    """The figures the reference holds: step medians per axis and the roll sinusoids' gain and lag."""

    steps: list[StepFigures]
    sines: list[tuple[float, float, float]]  # f_hz, gain_db, phase_lag_deg

    def median(self, axis: str, name: str) -> float:
        return float(np.nanmedian([getattr(s, name) for s in self.steps if s.axis == axis]))


def fly_block(block: Block, autopilot: str = "px4") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fly one block on a fresh plant; (setpoint intake times, commanded angle [rad], measured angle [rad]) per tick.

    Vehicle 0 alone (the payload released, as the real bench flies one vehicle without one), at rest
    and level at the start; setpoints at 100 Hz, each taken in at the first 4 ms tick at or after
    its send time (the real bench's time zero is PX4's receipt); the thrust from the real bench's
    altitude hold. The angle is sampled at each tick, before the tick's control.
    """
    from ground.config import load_gains, load_vehicle
    from sim_plant.onboard_controller import OnboardController
    from sim_plant.plant import Plant

    vehicle, gains = load_vehicle(), load_gains()
    plant = Plant(vehicle, START_NED_M[0], START_NED_M[1], 1000.0)
    plant.release_payload()
    substeps = int(round(1000.0 / gains.attitude_hz))
    ctl = OnboardController(plant, 0, vehicle, gains, autopilot=autopilot)
    ctl.measure()
    ctl.reset()
    hover = vehicle.mass_kg * vehicle.gravity_m_s2 / vehicle.max_thrust_n
    z_sp, yaw_sp = float(ctl.pos_ned_m[2]), float(ctl.euler_rad[2])
    axis = 0 if block.axis == "roll" else 1
    other = np.full(4, plant.hover_command)
    duration = LEVEL_S + (5 * STEP_HOLD_S if block.kind == "step" else SINE_CYCLES[block.freq_hz] / block.freq_hz) + 0.5
    n = int(round(duration * gains.attitude_hz))
    t_out, cmd_out, y_out = np.zeros(n), np.zeros(n), np.zeros(n)
    sp = np.zeros(3)
    next_sp_s = 0.0
    for k in range(n):
        t = k / gains.attitude_hz
        ctl.measure()
        if t >= next_sp_s - 1e-9:  # a new setpoint arrives
            angle = 0.0 if t < LEVEL_S else math.radians(block.angle_deg(next_sp_s - LEVEL_S)[0])
            sp[:] = (0.0, 0.0, yaw_sp)
            sp[axis] = angle
            ez, vz = float(ctl.pos_ned_m[2]) - z_sp, float(ctl.vel_ned_m_s[2])
            thrust = (
                hover * (1.0 + (ALT_KP * ez + ALT_KD * vz) / vehicle.gravity_m_s2) / (math.cos(sp[0]) * math.cos(sp[1]))
            )
            thrust_n = min(0.85, max(0.15, thrust)) * vehicle.max_thrust_n
            next_sp_s += 1.0 / SETPOINT_HZ
        t_out[k], cmd_out[k], y_out[k] = t - LEVEL_S, sp[axis], ctl.euler_rad[axis]
        ctl.fly_attitude(sp, thrust_n)
        plant.set_motor_commands(0, ctl.motors)
        plant.set_motor_commands(1, other)
        plant.step(substeps)
    return t_out, cmd_out, y_out


def response_of(autopilot: str = "px4", freqs_hz: tuple[float, ...] = SINE_FREQS_HZ,
                flown: dict[str, tuple[np.ndarray, ...]] | None = None) -> Response:  # fmt: skip
    """Fly the real bench's pattern (steps of 5 and 10 deg in roll and pitch, roll sinusoids) and reduce it.

    ``flown`` (optional) receives each block's time series, by block name (for a model fit).
    """
    steps: list[StepFigures] = []
    sines: list[tuple[float, float, float]] = []
    for block in flight_plan():
        if block.kind == "sine" and block.freq_hz not in freqs_hz:
            continue
        t, u, y = fly_block(block, autopilot)
        if flown is not None:
            flown[block.name] = (t, u, y)
        if block.kind == "step":
            change = np.nonzero(np.abs(np.diff(u)) > 1e-9)[0] + 1
            bounds = [*change.tolist(), len(u)]
            for j, c in enumerate(change):
                t_next = t[bounds[j + 1]] if bounds[j + 1] < len(u) else t[-1]
                steps.append(step_figures(block.axis, float(t[c]), float(u[c - 1]), float(u[c]), float(t_next), t, y))
        else:
            f = block.freq_hz
            sel = (t >= 1.0 / f) & (t <= SINE_CYCLES[f] / f)
            h = sine_fit(t[sel], y[sel], f) / sine_fit(t[sel], u[sel], f)
            sines.append((f, 20 * math.log10(abs(h)), (-math.degrees(float(np.angle(h)))) % 360.0))
    return Response(steps, sines)


def load_reference(path: Path = REFERENCE_FILE) -> dict[str, object]:
    """The real-PX4 figures (tests/data/px4_attitude_reference.toml)."""
    with path.open("rb") as fh:
        return tomllib.load(fh)


def main() -> None:
    ap = argparse.ArgumentParser(description="The stand-in's attitude response beside real PX4's")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot", "legacy"), default="px4")
    ap.add_argument("--fit", action="store_true", help="also fit delay + second order to the step blocks")
    args = ap.parse_args()
    ref = load_reference()
    flown: dict[str, tuple[np.ndarray, ...]] = {}
    r = response_of(args.autopilot, flown=flown)
    print(f"stand-in ({args.autopilot}) vs real PX4 ({ref['source']['command']})")
    for axis in ("roll", "pitch"):
        rs = ref["steps"][axis]  # type: ignore[index]
        print(f"  {axis:5s} delay 5 % {1e3 * r.median(axis, 'delay_s'):6.1f} ms (PX4 {rs['delay_ms']:g}), "
              f"rise {1e3 * r.median(axis, 'rise_s'):6.1f} ms (PX4 {rs['rise_ms']:g}), "
              f"overshoot {r.median(axis, 'overshoot_pct'):5.1f} % (PX4 {rs['overshoot_pct']:g}), "
              f"settling 5 % {1e3 * r.median(axis, 'settle5_s'):5.0f} ms (PX4 {rs['settle5_ms']:g})")  # fmt: skip
    ref_sines = {s["freq_hz"]: s for s in ref["sines"]}  # type: ignore[index, union-attr]
    for f, g, lag in r.sines:
        rs = ref_sines.get(f, {})
        print(f"  roll {f:g} Hz: gain {g:+6.2f} dB (PX4 {rs.get('gain_db', math.nan):+.2f}), "
              f"lag {lag:6.1f} deg (PX4 {rs.get('phase_lag_deg', math.nan):.1f})")  # fmt: skip
    if args.fit:
        for axis in ("roll", "pitch"):
            segs = [(t, u, t, y) for name, (t, u, y) in flown.items() if name.startswith(f"{axis} steps")]
            m = fit_model(axis, segs)
            print(f"  fit {axis}: tau {1e3 * m.delay_s:.1f} ms, wn {m.wn_rad_s:.2f} rad/s, zeta {m.zeta:.3f} "
                  f"(rms {m.rms_deg:.3f} deg)")  # fmt: skip


if __name__ == "__main__":
    main()
