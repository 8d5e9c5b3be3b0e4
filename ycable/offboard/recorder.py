"""What an offboard controller leaves in its run folder: one row per tick and its statistics, crash-safe.

``offboard<N>_rows.npy`` holds ``ROW`` columns of its own (the autopilot's boot time of the latest
position, controller time, mission time, the supervisor's phase index into ``PHASES``, and the
attitude setpoint: thrust, roll, pitch, yaw) followed by the flight stack's row of
:mod:`ground.log_rows`. ``offboard<N>_stats.json`` holds the counters and the hand-back. The launcher
(:mod:`ycable.launcher.offboard_result`) joins these rows with the plant's into the run table.

A controller can die without unwinding (SIGKILL, power loss on a companion computer), so nothing may
wait for the end: every ``FLUSH_ROWS`` rows are appended to ``offboard<N>_rows.f64`` (raw float64,
``ROW + STACK_ROW`` per row) and flushed, and ``checkpoint(stats)`` rewrites the stats file atomically
(write, then rename). A clean end writes the ``.npy`` and removes the raw file; :func:`load_rows`
reads whichever is there.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from flightstack.attitude_setpoint import AttitudeSetpoint
from flightstack.offboard_supervisor import Phase
from flightstack.vehicle import FlightStack
from ground.log_rows import STACK_ROW

PHASES = list(Phase)
ROW = 8  # t_boot_s, t_s, mission_s, phase, thrust, roll, pitch, yaw; then the STACK_ROW columns
WIDTH = ROW + STACK_ROW
FLUSH_ROWS = 50  # rows appended to the raw file at a time: half a second at 100 Hz is the most a crash loses


def rows_path(out_dir: Path, vehicle_id: int) -> Path:
    return out_dir / f"offboard{vehicle_id}_rows.npy"


def raw_rows_path(out_dir: Path, vehicle_id: int) -> Path:
    return out_dir / f"offboard{vehicle_id}_rows.f64"


def stats_path(out_dir: Path, vehicle_id: int) -> Path:
    return out_dir / f"offboard{vehicle_id}_stats.json"


def load_rows(out_dir: Path, vehicle_id: int) -> np.ndarray:
    """A controller's rows: the ``.npy`` of a clean end, else the raw file a crash left (whole rows only)."""
    npy = rows_path(out_dir, vehicle_id)
    if npy.exists():
        return np.load(npy)
    raw = np.fromfile(raw_rows_path(out_dir, vehicle_id), dtype=np.float64)
    return raw[: raw.size // WIDTH * WIDTH].reshape(-1, WIDTH)


class Recorder:
    """Rows and stats of vehicle ``vehicle_id``'s controller in ``out_dir`` (module docstring)."""

    def __init__(self, out_dir: Path, vehicle_id: int) -> None:
        self.out_dir = out_dir
        self.vehicle_id = vehicle_id
        self._chunk = np.full((FLUSH_ROWS, WIDTH), np.nan)
        self._n_chunk = 0
        self._n = 0
        self._raw = raw_rows_path(out_dir, vehicle_id).open("wb")

    @property
    def n_rows(self) -> int:
        return self._n

    def row(self, t_boot_s: float, now_s: float, mission_s: float, phase: Phase, sp: AttitudeSetpoint,
            fs: FlightStack) -> None:  # fmt: skip
        """Record this tick (appended to the raw file every ``FLUSH_ROWS`` rows)."""
        r = self._chunk[self._n_chunk]
        r[:ROW] = (t_boot_s, now_s, mission_s, PHASES.index(phase), sp.thrust, sp.roll_rad, sp.pitch_rad, sp.yaw_rad)
        fs.log_row(r[ROW:])
        self._n_chunk += 1
        self._n += 1
        if self._n_chunk == FLUSH_ROWS:
            self._flush()

    def checkpoint(self, stats: dict[str, object]) -> None:
        """Rewrite the stats file atomically, so a crash leaves the last checkpoint whole."""
        path = stats_path(self.out_dir, self.vehicle_id)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(stats, indent=2))
        os.replace(tmp, path)

    def save(self, stats: dict[str, object]) -> None:
        """The clean end: the ``.npy`` of every row and the final stats; the raw file goes."""
        self._flush()
        self._raw.close()
        np.save(rows_path(self.out_dir, self.vehicle_id), load_rows(self.out_dir, self.vehicle_id))
        raw_rows_path(self.out_dir, self.vehicle_id).unlink()
        self.checkpoint(stats)

    def close(self) -> None:
        """Stop recording (the raw file stays: a controller that could not start leaves what it had)."""
        self._flush()
        self._raw.close()

    def _flush(self) -> None:
        if self._n_chunk and not self._raw.closed:
            self._raw.write(self._chunk[: self._n_chunk].tobytes())
            self._raw.flush()
        self._n_chunk = 0
