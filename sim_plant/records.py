"""What a plant server leaves in the run folder: its log rows (grown while it runs) and its statistics."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ground.log_rows import PLANT_ROW
from sim_plant.plant import Plant
from sim_plant.wall_clock import Lateness

log = logging.getLogger("sim_plant")
ROWS_CHUNK = 4096  # log rows are allocated in chunks: the run's length is not known in advance


class PlantRows:
    """The plant's log rows of a server that runs until stopped, grown ``ROWS_CHUNK`` rows at a time."""

    def __init__(self) -> None:
        self._rows = np.full((ROWS_CHUNK, PLANT_ROW), np.nan)
        self.n = 0

    def append(self, plant: Plant) -> np.ndarray:
        """The plant's row now (``Plant.log_row``), appended; returned for a server that stamps its own clock."""
        if self.n == self._rows.shape[0]:
            self._rows = np.vstack([self._rows, np.full((ROWS_CHUNK, PLANT_ROW), np.nan)])
        row = self._rows[self.n]
        plant.log_row(row)
        self.n += 1
        return row

    @property
    def array(self) -> np.ndarray:
        return self._rows[: self.n]


def server_stats(mode: str, plant: Plant, wall_s: float, steps: int, lateness: Lateness, fault: str | None,
                 release_t_s: float | None) -> dict[str, object]:  # fmt: skip
    """The figures every lockstep plant server (PX4's simulator, ArduPilot's JSON physics) reports."""
    return {
        "mode": mode,
        **plant.run_stats(),
        "wall_s": wall_s,
        "steps": steps,
        "max_behind_wall_s": lateness.max_behind_s,
        "late_events": lateness.events,
        "stand_left_s": plant.stand_left_s,
        "plant_fault": fault,
        "payload_released_s": release_t_s,
    }


def write_records(out_dir: Path, rows: np.ndarray, stats: dict[str, object], t_s: float) -> None:
    """``plant_rows.npy`` and ``plant_stats.json`` (the launchers' result assembly reads both)."""
    np.save(out_dir / "plant_rows.npy", rows)
    (out_dir / "plant_stats.json").write_text(json.dumps(stats, indent=2))
    log.info("stopped at t = %.3f s: %d log rows and the stats written", t_s, rows.shape[0])
