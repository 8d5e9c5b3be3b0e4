"""What an offboard controller leaves in its run folder: one row per tick and its statistics.

``offboard<N>_rows.npy`` holds ``ROW`` columns of its own (the autopilot's boot time of the latest
position, controller time, mission time, the supervisor's phase index into ``PHASES``, and the
attitude setpoint: thrust, roll, pitch, yaw) followed by the flight stack's row of
:mod:`ground.log_rows`. ``offboard<N>_stats.json`` holds the counters and the hand-back. The launcher
(:mod:`ycable.launcher.offboard_result`) joins these rows with the plant's into the run table.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flightstack.attitude_setpoint import AttitudeSetpoint
from flightstack.offboard_supervisor import Phase
from flightstack.vehicle import FlightStack
from ground.log_rows import STACK_ROW

PHASES = list(Phase)
ROW = 8  # t_boot_s, t_s, mission_s, phase, thrust, roll, pitch, yaw; then the STACK_ROW columns
ROWS_CHUNK = 4096  # rows are allocated in chunks: a real flight's length is not known in advance


class Recorder:
    """Rows and stats of vehicle ``vehicle_id``'s controller in ``out_dir`` (module docstring)."""

    def __init__(self, out_dir: Path, vehicle_id: int) -> None:
        self.out_dir = out_dir
        self.vehicle_id = vehicle_id
        self._rows = np.full((ROWS_CHUNK, ROW + STACK_ROW), np.nan)
        self._n = 0

    @property
    def rows(self) -> np.ndarray:
        return self._rows[: self._n]

    def row(self, t_boot_s: float, now_s: float, mission_s: float, phase: Phase, sp: AttitudeSetpoint,
            fs: FlightStack) -> None:  # fmt: skip
        """Record this tick."""
        if self._n == self._rows.shape[0]:
            self._rows = np.vstack([self._rows, np.full_like(self._rows, np.nan)])
        r = self._rows[self._n]
        r[:ROW] = (t_boot_s, now_s, mission_s, PHASES.index(phase), sp.thrust, sp.roll_rad, sp.pitch_rad, sp.yaw_rad)
        fs.log_row(r[ROW:])
        self._n += 1

    def save(self, stats: dict[str, object]) -> None:
        """Write the rows and ``stats`` (called once, at the end; SIGTERM unwinds to it)."""
        np.save(self.out_dir / f"offboard{self.vehicle_id}_rows.npy", self.rows)
        (self.out_dir / f"offboard{self.vehicle_id}_stats.json").write_text(json.dumps(stats, indent=2))
