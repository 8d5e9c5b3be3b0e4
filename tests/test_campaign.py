"""``ycable campaign``: the draws, the table, resuming, failed runs as rows, and the same table whether the
runs go in this process, on a local Dask cluster or on a scheduler and two workers started as processes."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from ground.campaign_config import load_campaign
from ground.config import load_gains, load_vehicle
from ground.config_file import ConfigError
from ground.scenario import load_scenario
from ycable.campaign.jobs import WALL_CLOCK_KEYS, make_jobs
from ycable.campaign.runner import run_in_process, run_on_dask
from ycable.campaign.store import FolderError, ResultStore
from ycable.cli import main
from ycable.harness.sim import Simulation

SMALL = """
name = "small"
scenario = "scenario4"
duration_s = 2.0
steady_from_s = 1.0
seeds = {seeds}
epsilons = [1.0, 2.0]
without_ude = true
[disturbances]
"measurement.pos_noise_m" = 0.001
[draws]
"wind.speed_m_s" = {{dist = "uniform", low = 1.0, high = 3.0}}
"wind.from_deg" = {{dist = "uniform", low = 0.0, high = 360.0}}
"wind.w20_m_s" = {{dist = "uniform", low = 0.0, high = 5.0}}
"mismatch.payload_mass" = {{dist = "normal", mean = 1.0, sigma = 0.5, low = 0.8, high = 1.2}}
"""


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def run_campaign(path: Path, out: Path, *extra: str) -> int:
    return main(["campaign", str(path), "--out", str(out), "--no-plots", "--no-progress", *extra])


def test_every_case_of_a_seed_sees_the_same_draw_and_the_draws_respect_their_bounds(tmp_path: Path) -> None:
    c = load_campaign(str(write(tmp_path, SMALL.format(seeds=40))))
    jobs = make_jobs(c)
    assert len(jobs) == 3 * 40
    by_seed: dict[int, set] = {}
    for j in jobs:
        by_seed.setdefault(j.seed, set()).add((j.drawn, j.scenario.disturbances))
    assert all(len(v) == 1 for v in by_seed.values())  # common random numbers across the cases
    masses = [dict(j.drawn)["mismatch.payload_mass"] for j in jobs[:40]]
    assert all(0.8 <= m <= 1.2 for m in masses) and len(set(masses)) == 40  # truncated, not clipped
    seeds = {j.scenario.disturbances.seed for j in jobs}
    assert len(seeds) == 40
    first = jobs[0].scenario.disturbances
    assert first.measurement.pos_noise_m == 0.001  # the fixed table reaches every run
    assert first.wind.w20_m_s == dict(jobs[0].drawn)["wind.w20_m_s"]
    assert c.draw(3) == load_campaign(str(tmp_path / "c.toml")).draw(3)  # a function of (campaign seed, seed)


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (("seeds = {seeds}", "seeds = 0"), "seeds"),
        (("epsilons = [1.0, 2.0]", "epsilons = [1.0, -2.0]"), "epsilons"),
        (('dist = "uniform", low = 1.0', 'dist = "gamma", low = 1.0'), "draws.wind.speed_m_s.dist"),
        (("high = 3.0}}", "high = 0.5}}"), "draws.wind.speed_m_s.high"),
        (('"wind.w20_m_s"', '"wind.gust"'), "disturbances.wind.gust"),
        (("without_ude = true", "without_ude = true\ncolour = 1"), "colour"),
    ],
)
def test_a_bad_campaign_file_names_the_file_and_the_key(tmp_path: Path, edit: tuple[str, str], key: str) -> None:
    path = write(tmp_path, SMALL.replace(*edit).format(seeds=2))
    with pytest.raises(ConfigError) as info:
        make_jobs(load_campaign(str(path)))
    assert info.value.key == key
    assert run_campaign(path, tmp_path / "out") == 2


def test_the_no_disturbance_campaign_reproduces_the_scenario_figures_exactly(tmp_path: Path) -> None:
    """Each row of configs/campaigns/nominal.toml (shortened) carries ``ycable sim``'s summary figures, equal."""
    out = tmp_path / "nominal"
    assert main(["campaign", "nominal", "--seeds", "1", "--out", str(out), "--no-plots", "--no-progress",
                 "--in-process"]) == 0  # fmt: skip
    rows = pq.read_table(out / "table.parquet").to_pylist()
    c = load_campaign("nominal")
    assert len(rows) == len(c.cases())
    sc = load_scenario("scenario4")
    for row in rows:
        gains = load_gains() if not row["ude"] else load_gains().with_epsilon(row["epsilon"])
        s = Simulation(sc, load_vehicle(), gains, ude_enabled=row["ude"]).run().summary
        compared = 0
        for k, v in s.items():
            if k in WALL_CLOCK_KEYS or not isinstance(v, (int, float)) or isinstance(v, bool) or v is None:
                continue
            assert row[k] == v, (row["key"], k)
            compared += 1
        assert compared > 15 and row["outcome"] == "ok"


def test_a_failed_run_is_a_row_with_its_outcome_and_reason(tmp_path: Path) -> None:
    """Epsilon 0.05 (T = 2 ms, half an attitude tick) breaks the formation apart: a fault row, not a gap."""
    text = SMALL.replace("epsilons = [1.0, 2.0]", "epsilons = [0.05, 1.0]").replace(
        "duration_s = 2.0", "duration_s = 6.0"
    )
    path = write(tmp_path, text.format(seeds=2))
    assert run_campaign(path, tmp_path / "out", "--in-process") == 0
    rows = pq.read_table(tmp_path / "out" / "table.parquet").to_pylist()
    assert len(rows) == 6
    bad = [r for r in rows if r["case"] == "eps=0.05"]
    assert {r["outcome"] for r in bad} <= {"fault", "diverged"} and all(r["reason"] for r in bad)
    assert all(r["outcome"] == "ok" and r["reason"] == "" for r in rows if r["case"] == "eps=1")


def test_a_campaign_resumes_where_it_stopped_and_gives_the_fresh_table(tmp_path: Path) -> None:
    fresh = tmp_path / "fresh"
    assert run_campaign(write(tmp_path, SMALL.format(seeds=3)), fresh, "--in-process") == 0
    out = tmp_path / "resumed"
    path = write(tmp_path, SMALL.format(seeds=2), "r.toml")
    assert run_campaign(path, out, "--in-process") == 0
    lines = (out / "rows.jsonl").read_text().splitlines()
    assert len(lines) == 6
    # an interrupted write: the last row cut short; then the file grows to 3 seeds
    (out / "rows.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:40])
    path.write_text(SMALL.format(seeds=3))
    c = load_campaign(str(path))
    store = ResultStore(out, c)
    todo = [j for j in make_jobs(c) if j.key not in store.done()]
    assert sorted(j.key for j in todo) == sorted(["eps=1|seed=2", "eps=2|seed=2", "noude|seed=2", json.loads(
        lines[-1])["key"]])  # fmt: skip
    assert run_campaign(path, out, "--in-process") == 0
    assert (out / "table.csv").read_bytes() == (fresh / "table.csv").read_bytes()
    assert (out / "table.parquet").read_bytes() == (fresh / "table.parquet").read_bytes()
    assert all(json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines())  # the cut row is gone


def test_a_folder_of_another_campaign_is_refused(tmp_path: Path) -> None:
    path = write(tmp_path, SMALL.format(seeds=1))
    ResultStore(tmp_path / "out", load_campaign(str(path)))
    path.write_text(SMALL.format(seeds=1).replace("high = 3.0", "high = 4.0"))
    with pytest.raises(FolderError, match="another campaign"):
        ResultStore(tmp_path / "out", load_campaign(str(path)))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x").write_text("")
    with pytest.raises(FolderError, match="not empty"):
        ResultStore(tmp_path / "other", load_campaign(str(path)))


@pytest.mark.processes  # a local Dask cluster: a scheduler and worker processes on loopback
def test_a_local_dask_cluster_gives_the_in_process_table_bit_for_bit(tmp_path: Path) -> None:
    path = write(tmp_path, SMALL.format(seeds=3))
    c = load_campaign(str(path))
    jobs = make_jobs(c)
    one = ResultStore(tmp_path / "one", c)
    run_in_process(jobs, one, progress=False)
    many = ResultStore(tmp_path / "dask", c)
    stats = run_on_dask(jobs, many, None, 2, progress=False)
    assert stats.workers == 2 and len(stats.worker_rss_mb) == 2
    keys = [j.key for j in jobs]
    for store in (one, many):
        store.write_table(keys)
    assert (tmp_path / "one" / "table.csv").read_bytes() == (tmp_path / "dask" / "table.csv").read_bytes()
    assert (tmp_path / "one" / "table.parquet").read_bytes() == (tmp_path / "dask" / "table.parquet").read_bytes()


def _dask(*args: str) -> subprocess.Popen:
    exe = Path(sys.executable).parent / "dask"
    return subprocess.Popen([str(exe), *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"})  # fmt: skip


@pytest.mark.processes  # `dask scheduler` and two `dask worker` processes, as on a cluster
def test_a_scheduler_and_two_worker_processes_give_the_same_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from ycable.launcher.children import free_ports

    port = free_ports(1, "127.0.0.1")[0]
    address = f"tcp://127.0.0.1:{port}"
    path = write(tmp_path, SMALL.format(seeds=3))
    assert run_campaign(path, tmp_path / "local", "--in-process") == 0
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard")]
    try:
        time.sleep(1.0)
        procs += [_dask("worker", address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard") for _ in (0, 1)]
        from dask.distributed import Client

        with Client(address, timeout="30s") as client:  # both workers in before the campaign starts
            client.wait_for_workers(2, timeout=90)  # start-up of two Python processes on a loaded machine
        assert run_campaign(path, tmp_path / "cluster", "--scheduler", address) == 0
        assert "ran on 2 Dask worker(s)" in capsys.readouterr().err
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
    assert (tmp_path / "cluster" / "table.csv").read_bytes() == (tmp_path / "local" / "table.csv").read_bytes()
    assert math.isfinite(sum(float(r["steady_position_error_max_m"]) for r in
                             pq.read_table(tmp_path / "cluster" / "table.parquet").to_pylist()))  # fmt: skip


def test_the_report_counts_the_ordering_seed_by_seed_and_finds_the_first_failure(tmp_path: Path) -> None:
    """A made-up table of 3 seeds x 2 epsilons: seed 2 breaks the ordering; the 5 cm line is first passed at
    x = 2 (eps=2), never at eps=1."""
    import pyarrow as pa

    from ycable.campaign.report import Table, ordering_table, tolerance_table

    err = {("eps=1", 0): 0.01, ("eps=1", 1): 0.02, ("eps=1", 2): 0.04,
           ("eps=2", 0): 0.02, ("eps=2", 1): 0.06, ("eps=2", 2): 0.03}  # fmt: skip
    rows = [{"key": f"{c}|seed={s}", "case": c, "seed": s, "epsilon": float(c[4:]), "outcome": "ok",
             "steady_formation_size_error_max_m": e, "steady_position_error_max_m": e / 2,
             "formation_size_error_max_m": e, "draw.x": float(s + 1)} for (c, s), e in err.items()]  # fmt: skip
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "table.parquet")
    t = Table(tmp_path / "table.parquet")
    assert "1<2: 2/3; all at once: 2/3" in ordering_table(t).splitlines()[0]
    tol = tolerance_table(t, "draw.x", ("steady_formation_size_error_max_m",)).splitlines()
    assert "beyond 3" in tol[1] and "0/3" in tol[1]
    assert tol[2].split()[1] == "2" and "seed 1" in tol[2] and "1/3" in tol[2]


@pytest.mark.parametrize("option", [("--seeds", "0"), ("--workers", "-1"), ("--seeds", "two")])
def test_a_bad_count_on_the_command_line_is_refused(tmp_path: Path, option: tuple[str, str]) -> None:
    assert main(["campaign", "smoke", "--out", str(tmp_path / "out"), *option]) == 2
    assert not (tmp_path / "out").exists()
