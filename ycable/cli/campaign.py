"""``ycable campaign FILE.toml``: a Monte Carlo robustness campaign, on Dask, resumable, one table."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from ground.campaign_config import load_campaign
from ycable.campaign.figures import plot_campaign
from ycable.campaign.jobs import OUTCOMES, make_jobs
from ycable.campaign.runner import run_in_process, run_on_dask
from ycable.campaign.store import FolderError, ResultStore
from ycable.cli.common import DEFAULT_RUNS_DIR, EXIT_OK, UsageError, eprint, user_input


def cmd_campaign(args: argparse.Namespace) -> int:
    with user_input():
        campaign = load_campaign(args.campaign)
        if args.seeds is not None:
            from dataclasses import replace

            campaign = replace(campaign, seeds=args.seeds)
        jobs = make_jobs(campaign, args.config_dir)
    out = Path(args.out) if args.out else DEFAULT_RUNS_DIR / f"campaign-{campaign.name}"
    try:
        store = ResultStore(out, campaign)
    except FolderError as exc:
        raise UsageError(str(exc)) from exc
    done = store.done()
    todo = [j for j in jobs if j.key not in done]
    eprint(f"campaign {campaign.name}: {len(jobs)} runs ({len(campaign.cases())} cases x {campaign.seeds} seeds), "
           f"{len(jobs) - len(todo)} already in {out}, {len(todo)} to run")  # fmt: skip
    progress = not args.no_progress
    if todo:
        if args.in_process:
            stats = run_in_process(todo, store, progress)
        else:
            stats = run_on_dask(todo, store, args.scheduler, args.workers, progress)
            eprint(f"ran on {stats.workers} Dask worker(s); worker memory (RSS) "
                   + ", ".join(f"{m:.0f} MiB" for m in stats.worker_rss_mb))  # fmt: skip
    keys = [j.key for j in jobs]
    parquet, csv_path = store.write_table(keys)
    table = store.table(keys)
    figures = [] if args.no_plots else plot_campaign(table, out)
    print(summary_text(table))
    print(f"table: {parquet}, {csv_path}")
    if figures:
        print("figures: " + ", ".join(str(p) for p in figures))
    return EXIT_OK


def _pct(v: np.ndarray, q: float) -> str:
    v = v[np.isfinite(v)]
    return f"{np.percentile(v, q) * 100:.2f}" if v.size else "-"


def summary_text(table: Any) -> str:
    """Per case: outcomes, and the steady errors' median and 95th percentile [cm]."""
    case = np.array(table.column("case").to_pylist())
    outcome = np.array(table.column("outcome").to_pylist())
    cols = {n: np.array([math.nan if v is None else v for v in table.column(n).to_pylist()], dtype=float)
            for n in ("steady_formation_size_error_max_m", "steady_position_error_max_m")
            if n in table.column_names}  # fmt: skip
    head = f"{'case':>10} {'runs':>5} " + " ".join(f"{o:>8}" for o in OUTCOMES)
    head += "   L err max cm (median / p95)   pos err max cm (median / p95)"
    lines = [head]
    seen: list[str] = []
    for c in case:
        if c not in seen:
            seen.append(c)
    for c in seen:
        m = case == c
        counts = " ".join(f"{int(np.sum(outcome[m] == o)):>8}" for o in OUTCOMES)
        errs = []
        for n in ("steady_formation_size_error_max_m", "steady_position_error_max_m"):
            v = cols.get(n, np.array([]))[m] if n in cols else np.array([])
            errs.append(f"{_pct(v, 50):>12} / {_pct(v, 95):<10}")
        lines.append(f"{c:>10} {int(m.sum()):>5} {counts}   {errs[0]}      {errs[1]}")
    return "\n".join(lines)


def register_campaign(sub: Any) -> None:
    p = sub.add_parser("campaign", help="a Monte Carlo robustness campaign (configs/campaigns/) on Dask")
    p.add_argument("campaign", metavar="FILE", help="campaign name (configs/campaigns/NAME.toml) or a TOML path")
    p.add_argument("--out", metavar="DIR", help="results folder (default runs/campaign-<name>); resumes into it")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://host:8786)")
    p.add_argument("--workers", type=int, metavar="N", help="local cluster's worker processes (default: cores)")
    p.add_argument("--in-process", action="store_true", help="run every job here, one after the other (no Dask)")
    p.add_argument("--seeds", type=int, metavar="N", help="override the file's seed count (a quick look)")
    p.add_argument("--config-dir", metavar="DIR", help="folder with vehicle.toml and gains.toml")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_campaign)
