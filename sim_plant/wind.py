"""The air's velocity at the formation: a steady wind, Dryden turbulence and discrete 1-cosine gusts.

Dryden (MIL-F-8785C, the forms MIL-HDBK-1797 repeats with L_v = L_u / 2), low altitude (10-1000 ft),
the turbulence axes u along the mean wind, v to its right, w down:

    H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u/V) s)
    H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v/V) s) / (1 + (L_v/V) s)^2      (w alike)
    L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2,  sigma_w = 0.1 W20,
    sigma_u / sigma_w = sigma_v / sigma_w = 1 / (0.177 + 0.000823 h)^0.4                 (h in ft)

Each filter is discretised exactly (zero-order hold of the state transition, the noise covariance by
Van Loan's integral), and its state starts drawn from the stationary distribution: the sampled
sequence has the continuous process's autocovariance at every lag, for any step, and no start-up
transient. One sample of the whole field is taken per plant tick and held over the tick's RK4
sub-steps; the formation (~1 m) is small against the scale lengths (>= 3 m), so both vehicles and
the payload see the same wind (docs/model.md, "Wind").
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.linalg import cholesky, expm, solve_continuous_lyapunov

from ground.disturbances import FT_M, MAX_ALTITUDE_M, MIN_ALTITUDE_M, Gust, Wind


def low_altitude_parameters(w20_m_s: float, altitude_m: float) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """(sigma_u, sigma_v, sigma_w) [m/s] and (L_u, L_v, L_w) [m] of the low-altitude model at ``altitude_m``."""
    h_ft = min(max(altitude_m, MIN_ALTITUDE_M), MAX_ALTITUDE_M) / FT_M
    base = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_m_s
    sigma_uv = sigma_w / base**0.4
    l_uv = h_ft / base**1.2 * FT_M
    return (sigma_uv, sigma_uv, sigma_w), (l_uv, l_uv, h_ft * FT_M)


def first_order_psd(omega: np.ndarray, sigma: float, length_m: float, airspeed: float) -> np.ndarray:
    """The one-sided PSD [(m/s)^2 / (rad/s)] of the longitudinal form: its integral over omega > 0 is sigma^2."""
    tau = length_m / airspeed
    return sigma**2 * 2.0 * tau / math.pi / (1.0 + (tau * omega) ** 2)


def second_order_psd(omega: np.ndarray, sigma: float, length_m: float, airspeed: float) -> np.ndarray:
    """The one-sided PSD of the lateral and vertical forms (integral over omega > 0: sigma^2)."""
    tau = length_m / airspeed
    x2 = (tau * omega) ** 2
    return sigma**2 * tau / math.pi * (1.0 + 3.0 * x2) / (1.0 + x2) ** 2


class ShapingFilter:
    """One Dryden component as an exactly discretised linear filter driven by unit normal draws."""

    def __init__(self, order: int, sigma: float, length_m: float, airspeed: float, dt_s: float) -> None:
        tau = length_m / airspeed
        if order == 1:
            a = np.array([[-1.0 / tau]])
            c = np.array([1.0])
        else:  # (1 + sqrt(3) tau s) / (1 + tau s)^2 in controllable canonical form
            a = np.array([[0.0, 1.0], [-1.0 / tau**2, -2.0 / tau]])
            c = np.array([1.0 / tau**2, math.sqrt(3.0) / tau])
        n = a.shape[0]
        b = np.zeros((n, 1))
        b[-1, 0] = 1.0
        p_inf = solve_continuous_lyapunov(a, -b @ b.T)
        self.c = c * (sigma / math.sqrt(float(c @ p_inf @ c)))  # the output's stationary variance is sigma^2
        # Van Loan: expm([[-A, BB'], [0, A']] dt) holds Ad and the discrete noise covariance
        m = np.zeros((2 * n, 2 * n))
        m[:n, :n] = -a
        m[:n, n:] = b @ b.T
        m[n:, n:] = a.T
        em = expm(m * dt_s)
        self.ad = em[n:, n:].T
        qd = self.ad @ em[:n, n:]
        self.ld = cholesky(0.5 * (qd + qd.T), lower=True)
        self.l_inf = cholesky(p_inf, lower=True)
        self.order = n

    def start(self, draw: np.ndarray) -> np.ndarray:
        """A state from the stationary distribution (``draw``: ``order`` unit normals)."""
        return self.l_inf @ draw


@njit(cache=True)
def filter_series(
    ad: np.ndarray, ld: np.ndarray, c: np.ndarray, x: np.ndarray, draws: np.ndarray, out: np.ndarray
) -> None:
    """Advance state ``x`` (in place) over draws' rows; out[k] = c x_k before step k (the held sample)."""
    n = x.shape[0]
    nxt = np.empty(n)
    for k in range(draws.shape[0]):
        y = 0.0
        for i in range(n):
            y += c[i] * x[i]
        out[k] = y
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += ad[i, j] * x[j] + ld[i, j] * draws[k, j]
            nxt[i] = s
        for i in range(n):
            x[i] = nxt[i]


def gust_fraction(g: Gust, t_s: np.ndarray) -> np.ndarray:
    """The 1-cosine gust's fraction of its amplitude at times t: 0 -> 1 over rise, hold, 1 -> 0 over rise."""
    u = np.asarray(t_s, dtype=float) - g.start_s
    rise = 0.5 * (1.0 - np.cos(np.pi * u / g.rise_s))
    fall = 0.5 * (1.0 + np.cos(np.pi * (u - g.rise_s - g.hold_s) / g.rise_s))
    out = np.where(u < g.rise_s, rise, np.where(u <= g.rise_s + g.hold_s, 1.0, fall))
    return np.where((u <= 0.0) | (u >= 2.0 * g.rise_s + g.hold_s), 0.0, out)


BLOCK_TICKS = 4096  # the field is computed this many ticks at a time (fixed: it fixes the draws' order)


class WindField:
    """The wind of one run: ``sample(k)`` is tick k's air velocity (NED, m/s); ticks are asked in order.

    The field is computed in blocks of BLOCK_TICKS ticks (one compiled pass per component), so a tick
    costs a lookup; the seeded draws, and so the run, do not depend on how the plant is stepped."""

    def __init__(self, wind: Wind, start_altitude_m: float, seed: int, dt_s: float) -> None:
        self.wind = wind
        self.dt_s = dt_s
        self.mean = np.asarray(wind.mean_ned_m_s, dtype=float)
        heading = math.atan2(self.mean[1], self.mean[0]) if math.hypot(self.mean[0], self.mean[1]) > 1e-9 else 0.0
        ch, sh = math.cos(heading), math.sin(heading)
        self.axes = np.array([[ch, -sh, 0.0], [sh, ch, 0.0], [0.0, 0.0, 1.0]])  # columns: u, v, w in NED
        self.filters: list[ShapingFilter] = []
        self.airspeed = wind.airspeed_m_s if wind.airspeed_m_s is not None else float(np.linalg.norm(self.mean))
        self.altitude_m = wind.altitude_m if wind.altitude_m is not None else start_altitude_m
        self.sigmas, self.lengths = low_altitude_parameters(wind.w20_m_s, self.altitude_m)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x77696E64]))  # "wind"
        self.states: list[np.ndarray] = []
        if wind.turbulent:
            for order, sigma, length in zip((1, 2, 2), self.sigmas, self.lengths, strict=True):
                f = ShapingFilter(order, sigma, length, self.airspeed, dt_s)
                self.filters.append(f)
                self.states.append(f.start(self.rng.standard_normal(f.order)))
        self._block = np.zeros((BLOCK_TICKS, 3))
        self._turb = np.zeros((BLOCK_TICKS, 3))
        self._k0 = -BLOCK_TICKS

    def sample(self, k: int) -> np.ndarray:
        """Tick k's wind (a view: read it before the next call). Ticks must not go back past a block."""
        if not self._k0 <= k < self._k0 + BLOCK_TICKS:
            if k != self._k0 + BLOCK_TICKS:
                raise RuntimeError(f"wind sampled at tick {k}: ticks come in order (block from {self._k0})")
            self._fill(k)
        return self._block[k - self._k0]

    def block(self, k: int) -> tuple[np.ndarray, int]:
        """The block of ticks that holds tick k (computed if k starts the next one) and its first tick, for a
        compiled stepper that reads tick j's wind at row j - first (ycable.harness.sim_loop)."""
        self.sample(k)
        return self._block, self._k0

    def _fill(self, k0: int) -> None:
        self._k0 = k0
        blk = self._block
        blk[:] = self.mean
        if self.filters:
            for j, (f, x) in enumerate(zip(self.filters, self.states, strict=True)):
                filter_series(f.ad, f.ld, f.c, x, self.rng.standard_normal((BLOCK_TICKS, f.order)), self._turb[:, j])
            blk += self._turb @ self.axes.T
        t = (k0 + np.arange(BLOCK_TICKS)) * self.dt_s
        for g in self.wind.gusts:
            blk += np.outer(gust_fraction(g, t), g.amplitude_ned_m_s)

    def turbulence_series(self, n: int, seed: int) -> np.ndarray:
        """n ticks of the turbulence alone in its (u, v, w) axes, from its own generator (for checks of the
        model over long samples, compiled; ``sample``'s sequence is untouched)."""
        rng = np.random.default_rng(seed)
        out = np.zeros((n, 3))
        for j, f in enumerate(self.filters):
            x = f.start(rng.standard_normal(f.order))
            filter_series(f.ad, f.ld, f.c, x, rng.standard_normal((n, f.order)), out[:, j])
        return out
