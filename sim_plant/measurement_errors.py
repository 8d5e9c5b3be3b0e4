"""What the flight stacks measure when the measurement is not perfect: noise, bias and delay.

One :class:`MeasurementErrors` per vehicle turns the plant's true state of tick k into the estimate
the flight stack gets, the same in the in-process harness and in the SITL plant server (which puts
it in ODOMETRY and HIL_SENSOR's gyro). Layout of a state row: position NED [m], velocity NED [m/s],
Euler angles phi, theta, psi [rad], body rates [rad/s].

- delay: the estimate of tick k is built on the true state of tick k - d (d = delay_s at the
  attitude rate; before tick d, on tick 0's);
- noise: per component, white (corr_s = 0) or a first-order Gauss-Markov process with correlation
  time corr_s, exactly discretised, started stationary: its 1 sigma is the set value either way;
- bias: constant per run, the set bias plus a per-vehicle draw N(0, bias_sigma^2) (position, attitude).

The draws come from a generator seeded by (seed, vehicle), in blocks, so they depend on the tick
only: asking for tick k twice (a reset and the first tick) gives the same estimate.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground.disturbances import MeasurementErrors as Spec

STATE_ROW = 12
POS, VEL, ATT, RATE = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
BLOCK_TICKS = 4096


class MeasurementErrors:
    """One vehicle's measurement errors; ``apply(k, row)`` turns tick k's true row into its estimate."""

    def __init__(self, spec: Spec, seed: int, vehicle_index: int, dt_s: float, delay_ticks: int) -> None:
        self.spec = spec
        self.delay = delay_ticks
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6D656173, vehicle_index]))  # "meas"
        self.sigma = np.repeat([spec.pos_noise_m, spec.vel_noise_m_s, spec.att_noise_rad, spec.rate_noise_rad_s], 3)
        bias = np.concatenate([spec.pos_bias_m, spec.vel_bias_m_s, spec.att_bias_rad, spec.rate_bias_rad_s])
        drawn = self.rng.standard_normal(6)  # always drawn: the noise that follows is the same with or without it
        bias[POS] += spec.pos_bias_sigma_m * drawn[:3]
        bias[ATT] += spec.att_bias_sigma_rad * drawn[3:]
        self.bias = bias
        self.a = math.exp(-dt_s / spec.corr_s) if spec.corr_s > 0 else 0.0
        self.b = math.sqrt(1.0 - self.a * self.a)
        self.noise = self.sigma * self.rng.standard_normal(STATE_ROW)  # stationary start
        self.history = np.zeros((delay_ticks + 1, STATE_ROW))  # ring of true rows, tick k at k % (d + 1)
        self._draws = np.zeros((BLOCK_TICKS, STATE_ROW))
        self._k0 = -BLOCK_TICKS
        self.last = np.full(1, -1, dtype=np.int64)  # the last tick estimated (an array: compiled callers keep it)
        self.out = np.zeros(STATE_ROW)
        self._zero = np.zeros(STATE_ROW)

    @property
    def k(self) -> int:
        """The last tick estimated (-1: none yet)."""
        return int(self.last[0])

    def apply(self, k: int, truth: np.ndarray) -> np.ndarray:
        """Tick k's estimate from its true row (a view; ticks in order, a repeated tick returns the same)."""
        if k == self.k:
            return self.out
        if k != self.k + 1:
            raise RuntimeError(f"measurement asked for tick {k} after tick {self.k}: ticks come in order")
        self.draw_block(k)
        self.step(k, truth)
        return self.out

    @property
    def block_start(self) -> int:
        """The tick of the current block's first row of draws (draw_block must run at its BLOCK_TICKS-th)."""
        return self._k0

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray, float, float]:  # fmt: skip
        """What tick_estimate reads and writes (history, last, bias, noise, sigma, draws, zero, out, a, b), for a
        compiled caller that draws its blocks through draw_block (ycable.harness.sim_loop)."""
        return (self.history, self.last, self.bias, self.noise, self.sigma, self._draws, self._zero, self.out,
                float(self.a), float(self.b))  # fmt: skip

    def draw_block(self, k: int) -> None:
        """Draw the next block of noise if tick k (> 0) is past the current one (the draws depend on k only)."""
        if k > 0 and k >= self._k0 + BLOCK_TICKS:
            self._k0 = k
            self.rng.standard_normal(out=self._draws)

    def step(self, k: int, truth: np.ndarray) -> None:
        """Tick k's estimate into ``out`` (k the next tick; its draws drawn), in one compiled call."""
        tick_estimate(self.history, self.last, k, self._k0, truth, self.bias, self.noise, self.a, self.b, self.sigma,
                      self._draws, self._zero, self.out)  # fmt: skip


@njit(cache=True)
def tick_estimate(history: np.ndarray, last: np.ndarray, k: int, k0: int, truth: np.ndarray, bias: np.ndarray,
                  noise: np.ndarray, a: float, b: float, sigma: np.ndarray, draws: np.ndarray, zero: np.ndarray,
                  out: np.ndarray) -> None:  # fmt: skip
    """MeasurementErrors.step: tick k's estimate (nothing if tick k is the one ``last`` holds), its draws
    row k - k0 of ``draws`` (tick 0: none, the noise starts stationary); the in-process harness's compiled
    loop calls this same function."""
    if k == last[0]:
        return
    last[0] = k
    if k == 0:
        history[:] = truth  # before tick d the estimate shows tick 0
    estimate(history, k, truth, bias, noise, a, b, sigma, draws[k - k0] if k > 0 else zero, out)


@njit(cache=True)
def estimate(history: np.ndarray, k: int, truth: np.ndarray, bias: np.ndarray, noise: np.ndarray, a: float,
             b: float, sigma: np.ndarray, draw: np.ndarray, out: np.ndarray) -> None:  # fmt: skip
    """One tick: keep the true row, advance the noise (not at tick 0: it starts stationary), and write the
    estimate = the row of d ticks ago + bias + noise, its yaw wrapped (compiled: two calls per tick)."""
    depth = history.shape[0]
    history[k % depth, :] = truth
    old = (k - (depth - 1)) % depth  # before tick d this slot still holds tick 0
    for j in range(STATE_ROW):
        if k > 0:
            noise[j] = a * noise[j] + b * sigma[j] * draw[j]
        out[j] = history[old, j] + bias[j] + noise[j]
    out[8] = math.atan2(math.sin(out[8]), math.cos(out[8]))
