"""Run a campaign's jobs: on a Dask cluster (local by default, or ``--scheduler ADDRESS``) or in this process.

Every job is independent and deterministic, so where it runs changes nothing in its row; the store
orders the table. Rows are kept as runs finish, so an interrupted campaign resumes where it stopped.
"""

from __future__ import annotations

import logging
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass

from ycable.campaign.jobs import Job, job_row, run_job
from ycable.campaign.store import ResultStore

log = logging.getLogger("ycable.campaign")


@dataclass
class RunStats:
    ran: int
    workers: int  # at the end of the campaign (a remote cluster's workers may come and go)
    worker_rss_mb: list[float]


def _bar(total: int, enabled: bool) -> Callable[[], None]:
    """A progress bar on stderr (tqdm); silent when stderr is not a terminal (logs, CI) or when not ``enabled``."""
    from tqdm import tqdm

    bar = tqdm(total=total, unit="run", file=sys.stderr, disable=None if enabled else True, dynamic_ncols=True)

    def step() -> None:
        bar.update(1)
        if bar.n == total:
            bar.close()

    return step


def run_in_process(todo: list[Job], store: ResultStore, progress: bool) -> RunStats:
    step = _bar(len(todo), progress)
    for job in todo:
        store.add(*run_job(job))
        step()
    return RunStats(len(todo), 1, [])


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def run_on_dask(todo: list[Job], store: ResultStore, scheduler: str | None, workers: int | None,
                progress: bool) -> RunStats:  # fmt: skip
    """Submit every job to the cluster and keep each row as it comes back."""
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        n = workers or os.cpu_count() or 1
        # one single-threaded process per core: a run is pure Python and numba, the GIL would serialise threads
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.ERROR)  # fmt: skip
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout="30s")
    try:
        if not client.scheduler_info()["workers"]:
            client.wait_for_workers(1, timeout=60)
        step = _bar(len(todo), progress)
        futures = client.map(run_job, todo, pure=False)
        job_of = dict(zip(futures, todo, strict=True))
        for fut in as_completed(futures):
            try:
                row, wall = fut.result()
            except Exception as exc:  # the worker died under it (run_job itself never raises): still a row
                log.error("%s: lost with its worker: %s", job_of[fut].key, exc)
                row, wall = job_row(job_of[fut], "fault", f"the Dask worker running it was lost: {exc}"), math.nan
            store.add(row, wall)
            step()
        rss = sorted(client.run(_rss_mb).values())
        return RunStats(len(todo), len(rss), rss)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
