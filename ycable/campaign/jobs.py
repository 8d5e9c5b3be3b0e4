"""A campaign's runs: what each one is (a :class:`Job`) and what it gives (one table row).

A job carries its loaded scenario, vehicle and gains, so a Dask worker on another machine needs the
package installed and nothing else (no config files, no paths). ``run_job`` never raises: a run that
fails is a row with its outcome and reason, never a missing row.
"""

from __future__ import annotations

import logging
import math
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from ground.campaign_config import Campaign
from ground.config import Gains, VehicleParams, load_gains, load_vehicle
from ground.config_file import CONFIG_DIR
from ground.scenario import Scenario, load_scenario
from ycable.harness.sim import Simulation
from ycable.outputs.result import RunResult, position_errors

# summary figures that are not a function of the seed (wall-clock time) stay out of the table: the table
# of a campaign is the same bit for bit whoever runs it; they go to timing.csv
WALL_CLOCK_KEYS = ("sim_wall_s", "real_time_factor")
NON_FIGURES = ("scenario", "rotor_model", "absent_columns", "plant_fault", "epsilon", "ude")


@dataclass(frozen=True)
class Job:
    key: str  # "eps=1|seed=17" or "noude|seed=17": the row's identity (resuming skips a key already in the table)
    case: str
    seed: int
    ude: bool
    epsilon: float | None
    drawn: tuple[tuple[str, Any], ...]
    scenario: Scenario
    vehicle: VehicleParams
    gains: Gains
    steady_from_s: float
    diverged_m: float


def case_label(ude: bool, epsilon: float | None) -> str:
    return f"eps={epsilon:g}" if ude else "noude"


def make_jobs(c: Campaign, config_dir: str | None = None) -> list[Job]:
    """Every run of the campaign, in table order (case, then seed); configs are loaded and checked here, so
    a bad drawn value is reported before anything runs."""
    base = CONFIG_DIR if config_dir is None else config_dir
    vehicle = load_vehicle(f"{base}/vehicle.toml")
    gains0 = load_gains(f"{base}/gains.toml")
    fixed = dict(c.fixed)
    per_seed = []
    for s in range(c.first_seed, c.first_seed + c.seeds):
        drawn = c.draw(s)
        sc = load_scenario(c.scenario, {**fixed, **drawn, "seed": c.disturbance_seed(s)})
        if c.duration_s is not None:
            sc = sc.with_duration(c.duration_s)
        per_seed.append((s, tuple(drawn.items()), sc))
    jobs = []
    for ude, eps in c.cases():
        gains = gains0.with_epsilon(eps) if eps is not None else gains0
        label = case_label(ude, eps)
        for s, drawn, sc in per_seed:
            jobs.append(Job(f"{label}|seed={s}", label, s, ude, eps, drawn, sc, vehicle, gains, c.steady_from_s,
                            c.diverged_m))  # fmt: skip
    return jobs


def _flat(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flat(f"{prefix}{k}.", v, out)
    elif isinstance(value, (list, tuple)):
        for j, v in enumerate(value):
            out[f"{prefix[:-1]}[{j}]"] = v
    else:
        out[prefix[:-1]] = value


def steady_figures(res: RunResult, steady_from_s: float) -> dict[str, float]:
    """The errors in the steady-state window t >= steady_from_s: the figures the campaign's questions use."""
    w = res.col("t_s") >= steady_from_s
    if not w.any():
        return {}
    L_err = (res.col("L_m") - res.col("L_d_m"))[w]
    n1, n2 = (np.linalg.norm(e[w], axis=1) for e in position_errors(res))
    return {
        "steady_formation_size_error_max_m": float(np.max(np.abs(L_err))),
        "steady_formation_size_error_rms_m": float(np.sqrt(np.mean(L_err**2))),
        "steady_formation_size_error_mean_m": float(np.mean(L_err)),
        "steady_position_error_max_m": float(max(np.max(n1), np.max(n2))),
        "steady_position_error_rms_m": float(np.sqrt(0.5 * (np.mean(n1**2) + np.mean(n2**2)))),
    }


def outcome(summary: dict[str, Any], diverged_m: float) -> tuple[str, str]:
    """(outcome, reason) of a finished run: fault > diverged > slack > ok."""
    if summary.get("plant_fault"):
        return "fault", str(summary["plant_fault"])
    if not summary.get("all_finite", True) or summary.get("nan_rejects", 0):
        return "diverged", "a logged value or a command was not finite"
    worst = max(float(summary["q1_position_error_max_m"]), float(summary["q2_position_error_max_m"]))
    if not worst <= diverged_m:
        return "diverged", f"position error {worst:.3g} m passed diverged_m = {diverged_m:g} m"
    if int(summary.get("slack_events", 0)) > 0:
        return "slack", f"the cable went slack {summary['slack_events']} time(s), {summary['slack_time_s']:.3g} s"
    return "ok", ""


@contextmanager
def quiet_flight_stacks() -> Iterator[None]:
    """The flight stacks' warnings (a lost peer packet, a hold) are counted in the row; thousands of runs
    must not print them (an error still shows)."""
    logger = logging.getLogger("flightstack")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def job_row(job: Job, outcome: str = "", reason: str = "") -> dict[str, Any]:
    """A row's identity and drawn values (and, for a run that never finished, its outcome and reason)."""
    row: dict[str, Any] = {"key": job.key, "case": job.case, "seed": job.seed, "ude": job.ude,
                           "epsilon": job.epsilon if job.epsilon is not None else math.nan}  # fmt: skip
    for k, v in job.drawn:
        _flat(f"draw.{k}.", v, row)
    if outcome:
        row.update(outcome=outcome, reason=reason)
    return row


def run_job(job: Job) -> tuple[dict[str, Any], float]:
    """One run -> (its table row, its wall time). Never raises: an exception is a ``fault`` row."""
    row = job_row(job)
    try:
        with quiet_flight_stacks():
            res = Simulation(job.scenario, job.vehicle, job.gains, ude_enabled=job.ude).run()
    except Exception as exc:  # a run that cannot be built or crashes is a result: a row, with the reason
        row.update(outcome="fault", reason=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(limit=3))
        return row, math.nan
    s = res.summary
    out, reason = outcome(s, job.diverged_m)
    row.update(outcome=out, reason=reason)
    for k, v in s.items():
        if k not in WALL_CLOCK_KEYS and k not in NON_FIGURES:
            _flat(f"{k}.", v, row)
    row.update(steady_figures(res, job.steady_from_s))
    return row, float(s["sim_wall_s"])
