"""``ycable campaign FILE.toml``: a Monte Carlo robustness campaign, on Dask, resumable, one table."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from ground.campaign_config import load_campaign
from ycable.campaign.figures import plot_campaign
from ycable.campaign.jobs import make_jobs
from ycable.campaign.report import Table, case_table
from ycable.campaign.runner import run_in_process, run_on_dask
from ycable.campaign.store import FolderError, ResultStore
from ycable.cli.common import DEFAULT_RUNS_DIR, EXIT_OK, UsageError, eprint, user_input
from ycable.tools.argtypes import positive_int


def cmd_campaign(args: argparse.Namespace) -> int:
    with user_input():
        campaign = load_campaign(args.campaign)
        if args.seeds is not None:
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
    table = Table(store.table(keys))
    figures = [] if args.no_plots else plot_campaign(table, out)
    print(case_table(table))
    print(f"table: {parquet}, {csv_path}")
    if figures:
        print("figures: " + ", ".join(str(p) for p in figures))
    return EXIT_OK


def register_campaign(sub: Any) -> None:
    p = sub.add_parser("campaign", help="a Monte Carlo robustness campaign (configs/campaigns/) on Dask")
    p.add_argument("campaign", metavar="FILE", help="campaign name (configs/campaigns/NAME.toml) or a TOML path")
    p.add_argument("--out", metavar="DIR", help="results folder (default runs/campaign-<name>); resumes into it")
    p.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (tcp://host:8786)")
    p.add_argument(
        "--workers", type=positive_int, metavar="N", help="local cluster's worker processes (default: cores)"
    )
    p.add_argument("--in-process", action="store_true", help="run every job here, one after the other (no Dask)")
    p.add_argument("--seeds", type=positive_int, metavar="N", help="override the file's seed count (a quick look)")
    p.add_argument("--config-dir", metavar="DIR", help="folder with vehicle.toml and gains.toml")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_campaign)
