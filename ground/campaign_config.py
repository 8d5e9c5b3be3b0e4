"""Campaign files (``configs/campaigns/*.toml``): a Monte Carlo study of one scenario's robustness.

A campaign crosses cases (the UDE with each epsilon, and without it) with ``seeds`` draws of the
disturbances. For seed s every case sees the same drawn values and the same turbulence and noise
(common random numbers: a difference between cases is the controller's, not the draw's).

    name = "wind"
    scenario = "scenario4"
    seeds = 200                     # seeds 0 .. 199
    epsilons = [0.5, 1, 2, 5]
    without_ude = true              # also each seed with the UDE off
    steady_from_s = 20.0            # the steady-state window of the error figures starts here
    [disturbances]                  # the same for every run: dotted keys of a scenario's [disturbances]
    "measurement.pos_noise_m" = 0.002
    [draws]                         # drawn per seed; a list low/high draws a vector component-wise
    "wind.mean_ned_m_s" = {dist = "uniform", low = [0, 0, 0], high = [6, 0, 0]}
    "mismatch.payload_mass" = {dist = "normal", mean = 1.0, sigma = 0.2, low = 0.3, high = 3.0}
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.config_file import CONFIG_DIR, Table, read_toml, resolve_named

CAMPAIGN_DIR = CONFIG_DIR / "campaigns"
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice")


@dataclass(frozen=True)
class Draw:
    """One drawn key: a scalar, or a vector when ``low``/``high`` (or ``mean``/``sigma``) are lists."""

    key: str
    dist: str
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    mean: tuple[float, ...] = ()
    sigma: tuple[float, ...] = ()
    values: tuple[Any, ...] = ()  # choice
    vector: bool = False

    def sample(self, rng: np.random.Generator) -> Any:
        """One value; a normal draw outside [low, high] is drawn again (truncated, not clipped)."""
        if self.dist == "choice":
            return self.values[int(rng.integers(len(self.values)))]
        if self.dist == "uniform":
            v = rng.uniform(self.low, self.high)
        elif self.dist == "loguniform":
            v = np.exp(rng.uniform(np.log(self.low), np.log(self.high)))
        else:
            v = np.empty(len(self.mean))
            for j, (m, s) in enumerate(zip(self.mean, self.sigma, strict=True)):
                lo = self.low[j] if self.low else -math.inf
                hi = self.high[j] if self.high else math.inf
                for _ in range(1000):
                    v[j] = rng.normal(m, s)
                    if lo <= v[j] <= hi:
                        break
                else:
                    raise ValueError(f"draws.{self.key}: 1000 normal draws all fell outside [{lo:g}, {hi:g}]")
        values = [float(x) for x in np.atleast_1d(v)]
        return values if self.vector else values[0]


@dataclass(frozen=True)
class Campaign:
    name: str
    scenario: str  # a scenario name or path (resolved against the campaign file's folder)
    seeds: int
    first_seed: int
    epsilons: tuple[float, ...]
    without_ude: bool
    steady_from_s: float
    duration_s: float | None
    diverged_m: float  # a run whose position error passes this has diverged
    fixed: tuple[tuple[str, Any], ...]  # dotted [disturbances] keys set for every run
    draws: tuple[Draw, ...]
    seed: int  # the campaign's own seed: the draws of seed s come from (seed, s)
    source: str

    def cases(self) -> list[tuple[bool, float | None]]:
        """(ude, epsilon) of each case: the UDE at each epsilon, then without it."""
        out: list[tuple[bool, float | None]] = [(True, e) for e in self.epsilons]
        if self.without_ude:
            out.append((False, None))
        return out

    def draw(self, s: int) -> dict[str, Any]:
        """Seed s's drawn values (keys in file order), the same for every case."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, s]))
        return {d.key: d.sample(rng) for d in self.draws}

    def disturbance_seed(self, s: int) -> int:
        """The seed of run s's turbulence and measurement noise (``[disturbances] seed``)."""
        return int(np.random.SeedSequence([self.seed, s, 1]).generate_state(1)[0])

    def fingerprint(self) -> str:
        """What a results folder was made by: a changed file must not resume into an old table."""
        text = json.dumps(
            {k: v for k, v in self.__dict__.items() if k not in ("source", "seeds")}, default=repr, sort_keys=True
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def resolve_campaign_path(name_or_path: str) -> Path:
    """``wind`` names a file in configs/campaigns; anything else is a path."""
    return resolve_named(name_or_path, CAMPAIGN_DIR, "campaign")


def _flatten(t: Table, prefix: str = "") -> list[tuple[str, Any]]:
    """A [disturbances] table of nested tables and dotted keys as (dotted key, value) pairs."""
    out: list[tuple[str, Any]] = []
    for k in list(t.data):
        v = t.raw(k)
        if isinstance(v, dict):
            out += _flatten(t.table(k), f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _numbers(t: Table, name: str) -> tuple[tuple[float, ...], bool]:
    """A number or a list of numbers; (values, whether it was a list)."""
    raw = t.raw(name)
    if isinstance(raw, list):
        return t.vector(name, len(raw)), True
    return (t.number(name),), False


def _load_draw(key: str, t: Table) -> Draw:
    dist = t.string("dist", choices=DISTRIBUTIONS)
    if dist == "choice":
        values = t.raw("values")
        if not isinstance(values, list) or not values:
            raise t.error("values", "must be a non-empty list")
        t.done()
        return Draw(key, dist, values=tuple(values), vector=isinstance(values[0], list))
    if dist in ("uniform", "loguniform"):
        low, vl = _numbers(t, "low")
        high, vh = _numbers(t, "high")
        if len(low) != len(high) or vl != vh:
            raise t.error("high", "must have the shape of low")
        if any(not h >= lo for lo, h in zip(low, high, strict=True)):
            raise t.error("high", "must be >= low")
        if dist == "loguniform" and min(low) <= 0:
            raise t.error("low", "must be > 0 for a loguniform draw")
        t.done()
        return Draw(key, dist, low=low, high=high, vector=vl)
    mean, vm = _numbers(t, "mean")
    sigma, vs = _numbers(t, "sigma")
    if len(mean) != len(sigma) or vm != vs or min(sigma) < 0:
        raise t.error("sigma", "must be >= 0 and have the shape of mean")
    low = high = ()
    if t.has("low"):
        low, _ = _numbers(t, "low")
    if t.has("high"):
        high, _ = _numbers(t, "high")
    for name, b in (("low", low), ("high", high)):
        if b and len(b) != len(mean):
            raise t.error(name, "must have the shape of mean")
    t.done()
    return Draw(key, dist, low=low, high=high, mean=mean, sigma=sigma, vector=vm)


def load_campaign(name_or_path: str) -> Campaign:
    path = resolve_campaign_path(name_or_path)
    root = Table(read_toml(path), path)
    scen = root.string("scenario")
    local = path.parent / scen
    if local.suffix == ".toml" and local.is_file():
        scen = str(local)
    eps = root.numbers("epsilons") if root.has("epsilons") else ()
    if any(e <= 0 for e in eps) or len(set(eps)) != len(eps):
        raise root.error("epsilons", "must be distinct and > 0")
    without = root.boolean("without_ude", False)
    if not eps and not without:
        raise root.error("epsilons", "no case: give epsilons, or without_ude = true")
    fixed = _flatten(root.table("disturbances", required=False))
    draws = []
    dt = root.table("draws", required=False)
    for key in list(dt.data):
        if any(not p.isidentifier() for p in key.split(".")):
            raise dt.error(key, 'must be a dotted key of [disturbances] (quote it: "wind.w20_m_s")')
        draws.append(_load_draw(key, dt.table(key)))
    dt.done()
    if {d.key for d in draws} & {k for k, _ in fixed}:
        raise dt.error(sorted({d.key for d in draws} & {k for k, _ in fixed})[0], "is also set in [disturbances]")
    if "seed" in {d.key for d in draws} | {k for k, _ in fixed}:
        raise root.error("disturbances.seed", "is the campaign's: each run's seed comes from the campaign seed")
    c = Campaign(
        name=root.string("name"),
        scenario=scen,
        seeds=root.integer("seeds", 1, 1_000_000),
        first_seed=root.integer("first_seed", 0, 2**31, 0),
        epsilons=tuple(eps),
        without_ude=without,
        steady_from_s=root.number("steady_from_s", 0.0, ge=0),
        duration_s=root.number("duration_s", gt=0) if root.has("duration_s") else None,
        diverged_m=root.number("diverged_m", 1.0, gt=0),
        fixed=tuple(fixed),
        draws=tuple(draws),
        seed=root.integer("seed", 0, 2**63 - 1, 0),
        source=str(path),
    )
    root.done()
    return c
