"""The SITL launcher: plant and both flight stacks as separate OS processes, then one run folder.

It moves the run to free ports (unless given ports), starts ``ycable plant`` and
``ycable flightstack --instance 0|1`` (as ``python -m ycable``), watches them, and stops them all on completion, on
Ctrl-C, or when any one fails (naming it, with the last lines of its stderr). The outputs are the
same as ``ycable sim``'s, plus one .tlog per flight-stack HIL link and each process's log.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ground.runconfig import RunConfigs, load_run_configs
from ground.sitl_config import SitlConfig
from ycable.outputs.result import RunInfo, RunResult, build_result

STOP_GRACE_S = 3.0  # SIGTERM -> SIGKILL
FAIL_GRACE_S = 0.5  # after one process fails, the others get this long to notice and log it
TAIL_LINES = 12


class SitlError(RuntimeError):
    """A SITL process failed; the message names it and quotes its last stderr lines."""


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """n distinct TCP ports that are free right now (held open together while choosing)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((host, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    stderr_path: Path
    returncode: int | None = None

    def tail(self, n: int = TAIL_LINES) -> str:
        try:
            lines = self.stderr_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


@dataclass
class SitlRun:
    """Handles of a running SITL (for tests that need to poke at it)."""

    out_dir: Path
    sitl: SitlConfig  # with the ports this run uses
    children: list[Child] = field(default_factory=list)

    @property
    def hil_ports(self) -> tuple[int, int]:
        return self.sitl.hil_ports

    @property
    def zenoh_ports(self) -> tuple[int, int]:
        return self.sitl.zenoh_ports

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)


def _spawn(name: str, argv: list[str], out_dir: Path) -> Child:
    err_path = out_dir / f"{name}.stderr.log"
    err = err_path.open("wb")
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=err, stderr=err, start_new_session=True)
    err.close()
    return Child(name, proc, err_path)


def _pin(children: list[Child]) -> None:
    """Spread the processes over the CPUs: the plant shares CPU 0 with vehicle 1's stack (it is idle
    while the stacks compute) and vehicle 2's stack gets CPU 1, so the two stacks run in parallel
    instead of preempting the plant between its two sends. Timing only; results never depend on it."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if len(cpus) < 2:
        return
    plan = {"plant": cpus[0], "flightstack0": cpus[0], "flightstack1": cpus[1]}
    for c in children:
        try:
            os.sched_setaffinity(c.proc.pid, {plan[c.name]})
        except OSError:
            pass


def _stop(children: list[Child]) -> None:
    """SIGTERM, then SIGKILL after a grace period: no orphans, no ports left bound."""
    for c in children:
        if c.proc.poll() is None:
            c.proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + STOP_GRACE_S
    for c in children:
        try:
            c.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()
        c.returncode = c.proc.returncode


def run_sitl(
    scenario: str,
    out_dir: Path,
    *,
    epsilon: float | None = None,
    ude: bool = True,
    duration_s: float | None = None,
    config_dir: Path | None = None,
    realtime: bool = False,
    speed: float = 1.0,
    free: bool = True,
    on_started: Callable[[SitlRun], None] | None = None,
) -> RunResult:
    """Run one SITL case to completion and return the same RunResult as the in-process harness.

    ``free``: move the whole run to free ports (parallel runs never collide); otherwise use the ports
    of configs/sitl.toml (PX4's 4560 + instance, 14550, 14540 + instance, ...).
    """
    cfgs = load_run_configs(scenario, config_dir, duration_s, epsilon)
    sitl = cfgs.sitl
    if free:
        sitl = sitl.with_all_ports(free_ports(len(sitl.all_ports()), sitl.hil_host))
    out_dir.mkdir(parents=True, exist_ok=True)
    ports = ",".join(str(p) for p in sitl.all_ports())
    common = [scenario, "--out", str(out_dir), "--ports", ports]
    if duration_s is not None:
        common += ["--duration", repr(duration_s)]
    if config_dir is not None:
        common += ["--config-dir", str(config_dir)]
    plant_argv = [sys.executable, "-m", "ycable", "plant", *common]
    stack_args: list[str] = []
    if realtime:
        plant_argv += ["--realtime", "--speed", repr(speed)]
        stack_args.append("--realtime")  # vehicle 1 takes offboard setpoints only on wall-clock time
    if epsilon is not None:
        stack_args += ["--epsilon", repr(epsilon)]
    if not ude:
        stack_args.append("--no-ude")
    run = SitlRun(out_dir, sitl)
    try:
        run.children.append(_spawn("plant", plant_argv, out_dir))
        for i in (0, 1):
            argv = [sys.executable, "-m", "ycable", "flightstack", "--instance", str(i), *common, *stack_args]
            run.children.append(_spawn(f"flightstack{i}", argv, out_dir))
        _pin(run.children)
        if on_started is not None:
            on_started(run)
        _watch(run)
    except BaseException:
        _stop(run.children)
        raise
    _stop(run.children)
    return _collect(run, cfgs, ude)


def _watch(run: SitlRun) -> None:
    """Wait for all three to finish; the first failure stops the others and raises SitlError."""
    pending = list(run.children)
    while pending:
        for c in list(pending):
            rc = c.proc.poll()
            if rc is None:
                continue
            c.returncode = rc
            pending.remove(c)
            if rc != 0:
                time.sleep(FAIL_GRACE_S)  # e.g. vehicle 1 logs the peer loss it saw through liveliness
                _stop(run.children)
                how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
                raise SitlError(f"{c.name} failed ({how}); its last stderr lines:\n{c.tail()}")
        time.sleep(0.02)


def run_info(
    cfgs: RunConfigs,
    pstats: dict[str, Any],
    vstats: list[dict[str, Any]],
    ude: bool,
    wall_s: float,
    extra: dict[str, object],
) -> RunInfo:
    """RunInfo of a multi-process run from the plant's and the controllers' stats files."""
    return RunInfo(
        scenario=cfgs.scenario,
        vehicle=cfgs.vehicle,
        gains=cfgs.gains,
        ude_enabled=ude,
        plant_hz=float(pstats["plant_hz"]),
        tension_min_n=math.nan if pstats["tension_min_n"] is None else float(pstats["tension_min_n"]),
        slack_events=int(pstats["slack_events"]),
        slack_time_s=float(pstats["slack_time_s"]),
        peer_packets_missing=sum(int(v["peer_packets_missing"]) for v in vstats),
        nan_rejects=sum(int(v["nan_rejects"]) for v in vstats),
        wall_s=wall_s,
        extra={"payload_released_s": pstats["payload_released_s"], **extra},  # plant time, or None
    )  # fmt: skip


def _collect(run: SitlRun, cfgs: RunConfigs, ude: bool) -> RunResult:
    out = run.out_dir
    plant_rows = np.load(out / "plant_rows.npy")
    stack_rows = [np.load(out / f"vehicle{i}_rows.npy") for i in (1, 2)]
    n = min(plant_rows.shape[0], *(r.shape[0] for r in stack_rows))
    pstats = json.loads((out / "plant_stats.json").read_text())
    vstats = [json.loads((out / f"vehicle{i}_stats.json").read_text()) for i in (1, 2)]
    info = run_info(
        cfgs,
        pstats,
        vstats,
        ude,
        float(pstats["wall_s"]),
        {
            "harness": "sitl",
            "plant_fault": pstats["plant_fault"],
            "hil_rejected": pstats["hil_rejected"],
            "hil_bad_data": pstats["hil_bad_data"],
            "vehicles_lost": pstats["vehicles_lost"],
            "overruns": [v["overruns"] for v in vstats],
            "zenoh": [v["zenoh"] for v in vstats],
            "tlogs": sorted(p.name for p in out.glob("*.tlog")),
        },
    )
    return build_result(plant_rows[:n], [r[:n] for r in stack_rows], info)
