"""A campaign's aggregate throughput on this machine against one run's real-time factor, and the same
campaign through a scheduler and two worker processes started as on a cluster.

Usage: .venv/bin/python bench/campaign_throughput.py [--campaign wind] [--seeds 20] [--workers 2]

Prints:
- one run's real-time factor: the campaign's runs one after the other in this process (simulated seconds
  of all runs / wall seconds: the runs' costs differ, so the campaign's own mix is the fair single-run
  figure), and the first job alone for reference;
- the campaign on a local Dask cluster (``--workers`` processes): its aggregate real-time factor, with and
  without the cluster's start-up, and the ratio to one run's; each worker's memory (RSS) at the end;
  whether its table is the one-process table bit for bit;
- the same campaign through ``dask scheduler`` + two ``dask worker`` processes: its wall time, and
  whether its table is the local cluster's bit for bit.
Run it on a quiet machine: the figures are wall-clock figures.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from ground.campaign_config import load_campaign
from ycable.campaign.jobs import make_jobs, run_job
from ycable.campaign.runner import run_in_process, run_on_dask
from ycable.campaign.store import ResultStore
from ycable.launcher.children import free_ports


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--campaign", default="wind")
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    c = replace(load_campaign(args.campaign), seeds=args.seeds)
    jobs = make_jobs(c)
    keys = [j.key for j in jobs]
    sim_s = sum(j.scenario.duration_s for j in jobs)
    print(f"campaign {c.name}: {len(jobs)} runs of {jobs[0].scenario.duration_s:g} s ({sim_s:g} s simulated), "
          f"{os.cpu_count()} cores")  # fmt: skip

    run_job(jobs[0])  # numba's cache loaded, the first-call costs paid
    walls = [run_job(jobs[0])[1] for _ in range(3)]
    print(f"the first job alone (best of 3): {min(walls):.3f} s wall, real-time factor "
          f"{jobs[0].scenario.duration_s / min(walls):.1f}x")  # fmt: skip

    tmp = Path(tempfile.mkdtemp(prefix="ycable-campaign-bench-"))
    # one run's real-time factor, over the campaign's own runs (their costs differ: turbulence, faults):
    # every run in this process, one after the other
    one = ResultStore(tmp / "one", c)
    t0 = time.perf_counter()
    run_in_process(jobs, one, progress=False)
    t_one = time.perf_counter() - t0
    one.write_table(keys)
    single = sim_s / t_one
    print(f"one process, one run after the other: {t_one:.1f} s wall, real-time factor {single:.1f}x")

    from dask.distributed import Client, LocalCluster

    t0 = time.perf_counter()
    local = ResultStore(tmp / "local", c)
    cluster = LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)  # fmt: skip
    t1 = time.perf_counter()
    stats = run_on_dask(jobs, local, cluster.scheduler_address, None, progress=False)
    t2 = time.perf_counter()
    cluster.close()
    local.write_table(keys)
    agg = sim_s / (t2 - t1)
    agg_all = sim_s / (t2 - t0)
    print(f"local cluster, {stats.workers} workers: {t2 - t1:.1f} s wall for the runs ({t1 - t0:.1f} s start-up)")
    print(f"  aggregate real-time factor {agg:.1f}x = {agg / single:.2f} x one run's "
          f"(with the start-up: {agg_all:.1f}x = {agg_all / single:.2f} x)")  # fmt: skip
    print("  worker memory (RSS): " + ", ".join(f"{m:.0f} MiB" for m in stats.worker_rss_mb))
    same1 = all((tmp / "local" / f).read_bytes() == (tmp / "one" / f).read_bytes()
                for f in ("table.csv", "table.parquet"))  # fmt: skip
    print(f"  table identical to the one-process table: {same1}")

    port = free_ports(1)[0]
    address = f"tcp://127.0.0.1:{port}"
    exe = str(Path(sys.executable).parent / "dask")
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [subprocess.Popen([exe, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
                              **quiet)]  # fmt: skip
    try:
        time.sleep(1.0)
        for _ in range(2):
            procs.append(subprocess.Popen([exe, "worker", address, "--nworkers", "1", "--nthreads", "1",
                                           "--no-dashboard"], **quiet))  # fmt: skip
        with Client(address, timeout="30s") as cl:
            cl.wait_for_workers(2, timeout=120)
        remote = ResultStore(tmp / "cluster", c)
        t3 = time.perf_counter()
        rstats = run_on_dask(jobs, remote, address, None, progress=False)
        t4 = time.perf_counter()
        remote.write_table(keys)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)
    same = all((tmp / "local" / f).read_bytes() == (tmp / "cluster" / f).read_bytes()
               for f in ("table.csv", "table.parquet"))  # fmt: skip
    print(f"scheduler + 2 worker processes: {rstats.workers} workers, {t4 - t3:.1f} s wall, aggregate "
          f"{sim_s / (t4 - t3):.1f}x; table identical to the local cluster's: {same}")  # fmt: skip
    print(f"tables in {tmp}")


if __name__ == "__main__":
    main()
