"""The figures of an offboard SITL run: plant truth joined with what each offboard controller logged.

The plant logs its rows on the vehicles' boot clock; each controller logs one row per setpoint tick
stamped with the boot time of the telemetry it used (``offboard<N>_rows.npy``, columns in
:data:`ycable.offboard.recorder.ROW` + ``ground.log_rows.STACK_ROW``). Each plant row gets the newest controller row at
or before it (zero-order hold), restricted to the mission: from the tick vehicle 1 started the
mission clock until it stopped flying it. Time in the result is mission time, as in the other harnesses.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightstack.offboard_supervisor import Phase
from ground.runconfig import RunConfigs
from ycable.launcher.sitl import run_info
from ycable.offboard.recorder import PHASES, ROW, load_rows
from ycable.outputs.result import RunResult, build_result

ENGAGED = PHASES.index(Phase.ENGAGED)


def _mission_window(lead: np.ndarray) -> tuple[float, float]:
    """Boot times of vehicle 1's mission start and of its last engaged tick."""
    flying = (lead[:, 2] > 0) & (lead[:, 3] == ENGAGED) & np.isfinite(lead[:, 0])
    if not flying.any():
        raise ValueError("vehicle 1 never flew the mission (see offboard1_stats.json)")
    idx = np.flatnonzero(flying)
    first, last = idx[0], idx[-1]
    return float(lead[first, 0] - lead[first, 2]), float(lead[last, 0])


def offboard_result(
    out: Path, cfgs: RunConfigs, wall_s: float, harness: str = "sitl-offboard", ude: bool = True
) -> RunResult:
    """The RunResult of an offboard run; ``harness`` "sitl-px4" for real PX4 inside the plant (whose plant
    stats describe PX4 links instead of simulated vehicles)."""
    plant_rows = np.load(out / "plant_rows.npy")
    ctl = [load_rows(out, i) for i in (1, 2)]
    pstats = json.loads((out / "plant_stats.json").read_text())
    vstats = [json.loads((out / f"offboard{i}_stats.json").read_text()) for i in (1, 2)]
    t0, t1 = _mission_window(ctl[0])
    keep = (plant_rows[:, 0] >= t0) & (plant_rows[:, 0] <= t1)
    rows = plant_rows[keep].copy()
    stack_rows = []
    for c in ctl:
        c = c[np.isfinite(c[:, 0])]
        k = np.searchsorted(c[:, 0], rows[:, 0], side="right") - 1
        if (k < 0).any():
            raise ValueError("a controller has no row before the mission started")
        stack_rows.append(c[k, ROW:])
    rows[:, 0] -= t0
    info = run_info(
        cfgs,
        pstats,
        vstats,
        ude,
        wall_s,
        {
            "harness": harness,
            "plant_fault": pstats["plant_fault"],
            "handed_back_because": [v["handed_back_because"] for v in vstats],
            "setpoints": [v["setpoints"] for v in vstats],
            "fallback_setpoints": [v["fallback_setpoints"] for v in vstats],
            "tilt_limited": [v["tilt_limited"] for v in vstats],
            "thrust_limited": [v["thrust_limited"] for v in vstats],
            "telemetry": [v["telemetry"] for v in vstats],
            "vehicles": [
                {
                    k: p[k]
                    for k in ("mode", "armed", "accepted_setpoints", "offboard_losses", "answers", "stale_answers")
                    if k in p
                }
                for p in pstats["vehicles"]
            ],  # fmt: skip
            "tlogs": sorted(p.name for p in out.glob("*.tlog")),
            # a host that stalls the processes (they run on the wall clock) shows here, in wall seconds
            "max_loop_late_wall_s": {
                "plant": pstats.get("max_behind_wall_s"),
                "controllers": [v["max_tick_late_wall_s"] for v in vstats],
            },
        },
    )
    return build_result(rows, stack_rows, info)
