"""The SITL launcher: plant and both flight stacks as separate OS processes, then one run folder.

It moves the run to free ports (unless given ports), starts ``ycable plant`` and
``ycable flightstack --instance 0|1`` (as ``python -m ycable``), watches them, and stops them all on completion, on
Ctrl-C, or when any one fails (naming it, with the last lines of its stderr). The outputs are the
same as ``ycable sim``'s, plus one .tlog per flight-stack HIL link and each process's log.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ground.disturbances import check_applicable, format_override
from ground.runconfig import RunConfigs, load_run_configs
from ground.sitl_config import SitlConfig
from ycable.launcher.children import (
    FAIL_GRACE_S,
    Child,
    SitlError,
    free_ports,
    pin,
    retry_on_port_clash,
    spawn,
    stop_all,
    ycable_argv,
)
from ycable.outputs.result import RunInfo, RunResult, build_result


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
    disturb: dict[str, Any] | None = None,
    hil_transport: str | None = None,
) -> RunResult:
    """Run one SITL case to completion and return the same RunResult as the in-process harness.

    ``free``: move the whole run to free ports (parallel runs never collide); otherwise use the ports
    of configs/sitl.toml (PX4's 4560 + instance, 14550, 14540 + instance, ...). ``hil_transport``: "tcp" or
    "unix" instead of sitl.toml's ``[hil] transport``.
    """
    cfgs = load_run_configs(scenario, config_dir, duration_s, epsilon, disturb)
    check_applicable(cfgs.scenario.disturbances, "sitl", cfgs.scenario.source)

    def once() -> RunResult:
        """One launch (on fresh ports when ``free``)."""
        sitl = (
            cfgs.sitl.with_all_ports(free_ports(len(cfgs.sitl.all_ports()), cfgs.sitl.hil_host)) if free else cfgs.sitl
        )
        out_dir.mkdir(parents=True, exist_ok=True)
        ports = ",".join(str(p) for p in sitl.all_ports())
        common = [scenario, "--out", str(out_dir), "--ports", ports]
        if duration_s is not None:
            common += ["--duration", repr(duration_s)]
        if config_dir is not None:
            common += ["--config-dir", str(config_dir)]
        for key, value in (disturb or {}).items():
            common += ["--disturb", format_override(key, value)]
        if hil_transport is not None:
            common += ["--hil-transport", hil_transport]
        plant_argv = ycable_argv("plant", *common)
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
            run.children.append(spawn("plant", plant_argv, out_dir))
            for i in (0, 1):
                argv = ycable_argv("flightstack", "--instance", str(i), *common, *stack_args)
                run.children.append(spawn(f"flightstack{i}", argv, out_dir))
            pin(run.children)
            if on_started is not None:
                on_started(run)
            _watch(run)
        except BaseException:
            stop_all(run.children)
            raise
        stop_all(run.children)
        return _collect(run, cfgs, ude)

    return retry_on_port_clash(once) if free else once()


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
                stop_all(run.children)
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
        limit_ticks={k: sum(int(v["limit_ticks"][k]) for v in vstats) for k in vstats[0]["limit_ticks"]},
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
