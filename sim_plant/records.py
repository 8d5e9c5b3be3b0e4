"""What a plant server leaves in the run folder when it stops: its log rows and its statistics."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("sim_plant")


def write_records(out_dir: Path, rows: np.ndarray, stats: dict[str, object], t_s: float) -> None:
    """``plant_rows.npy`` and ``plant_stats.json`` (the launchers' result assembly reads both)."""
    np.save(out_dir / "plant_rows.npy", rows)
    (out_dir / "plant_stats.json").write_text(json.dumps(stats, indent=2))
    log.info("stopped at t = %.3f s: %d log rows and the stats written", t_s, rows.shape[0])
