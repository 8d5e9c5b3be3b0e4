"""Rebuild a run's table (``ground.log_rows.COLUMNS``) from telemetry logs, for ``ycable plot``.

Works with what a ground station records: a .tlog of one vehicle's GCS link or one with both
vehicles (MAVProxy, QGroundControl). Positions come from LOCAL_POSITION_NED, attitude from ATTITUDE,
the formation (L, L_D, ALPHA, BETA, TENSION, UDE_*) from NAMED_VALUE_FLOAT, the reference from
vehicle 1's POSITION_TARGET_LOCAL_NED. Each column is sampled on the time base of vehicle 1's
NAMED_VALUE_FLOAT stream (zero-order hold of the latest value); what a log does not carry is NaN.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from ground.log_rows import COLUMNS, UDE_UNITS
from ycable.outputs.result import RunResult

NAMED_TO_COLUMN = {
    "L": "L_m",
    "L_D": "L_d_m",
    "ALPHA": "alpha_rad",
    "BETA": "beta_rad",
    "TENSION": "tension_n",
}
UDE_NAMED = {"UDE_X": "x", "UDE_Y": "y", "UDE_Z": "z", "UDE_PSI": "psi", "UDE_PHI": "phi", "UDE_THE": "theta"}


def _series(paths: list[Path]) -> dict[str, list[tuple[float, float]]]:
    """column -> [(t, value)] from every message of every log."""
    out: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for path in paths:
        mlog = mavutil.mavlink_connection(str(path))
        while (m := mlog.recv_match()) is not None:
            t = float(getattr(m, "_timestamp", 0.0))
            sysid = m.get_srcSystem()
            if sysid not in (1, 2):
                continue
            q = f"q{sysid}"
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                if sysid == 1:
                    out["t_pos"].append((t, t))  # the time base when no formation truth is in the log
                for axis, v in (("x", m.x), ("y", m.y), ("z", m.z)):
                    out[f"{q}_{axis}_m"].append((t, v))
                for axis, v in (("vx", m.vx), ("vy", m.vy), ("vz", m.vz)):
                    out[f"{q}_{axis}_m_s"].append((t, v))
            elif kind == "ATTITUDE":
                out[f"{q}_roll_rad"].append((t, m.roll))
                out[f"{q}_pitch_rad"].append((t, m.pitch))
                out[f"{q}_yaw_rad"].append((t, m.yaw))
            elif kind == "POSITION_TARGET_LOCAL_NED" and sysid == 1:
                for axis, v in (("x", m.x), ("y", m.y), ("z", m.z)):
                    out[f"ref_{axis}_m"].append((t, v))
                out["ref_yaw_rad"].append((t, m.yaw))
            elif kind == "NAMED_VALUE_FLOAT":
                name = m.name.rstrip("\x00")
                if name in NAMED_TO_COLUMN and (sysid == 1 or name not in ("L_D",)):
                    out[NAMED_TO_COLUMN[name]].append((t, m.value))
                    if name == "L" and sysid == 1:
                        out["t_s"].append((t, t))
                elif name in UDE_NAMED:
                    ch = UDE_NAMED[name]
                    out[f"{q}_fhat_{ch}_{UDE_UNITS[ch]}"].append((t, m.value))
    return out


def result_from_tlogs(paths: list[Path]) -> RunResult:
    """A RunResult whose columns are filled from the logs (NaN where they carry nothing)."""
    series = _series(paths)
    base = series.get("t_s") or series.get("t_pos")  # a real flight's log has positions, no truth
    if not base:
        raise ValueError(f"{', '.join(map(str, paths))}: neither formation telemetry nor positions from vehicle 1")
    t = np.array(sorted({ts for ts, _ in base}))
    data = np.full((t.size, len(COLUMNS)), np.nan)
    for j, name in enumerate(COLUMNS):
        pts = series.get(name)
        if not pts:
            continue
        pts.sort()
        ts = np.array([p[0] for p in pts])
        vs = np.array([p[1] for p in pts])
        idx = np.searchsorted(ts, t, side="right") - 1
        ok = idx >= 0
        data[ok, j] = vs[idx[ok]]
    data[:, 0] = t - t[0]
    L = COLUMNS.index("L_m")
    if np.isnan(data[:, L]).all():  # no simulator truth: the formation size the positions give
        p1 = data[:, [COLUMNS.index(f"q1_{a}_m") for a in "xyz"]]
        p2 = data[:, [COLUMNS.index(f"q2_{a}_m") for a in "xyz"]]
        data[:, L] = np.linalg.norm(p1 - p2, axis=1)
    return RunResult(list(COLUMNS), data, {"source": [str(p) for p in paths]})


def find_tlogs(path: Path) -> list[Path]:
    """A .tlog itself, or a run folder's ground-station tlogs (SITL vehicle*_gcs.tlog, offboard*_gcs.tlog)."""
    if path.is_file():
        return [path]
    found = sorted(path.glob("vehicle*_gcs.tlog")) or sorted(path.glob("offboard*_gcs.tlog"))
    if not found:
        raise ValueError(f"{path}: no vehicle*_gcs.tlog or offboard*_gcs.tlog in this folder")
    return found
