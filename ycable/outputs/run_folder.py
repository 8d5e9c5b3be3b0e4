"""Run folders on disk: the timeseries CSV, the summary JSON and the figures of one run.

A run folder is self-contained, so figures can be re-drawn later from ``timeseries.csv`` alone.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ycable.outputs.result import RunResult

TIMESERIES_FILE = "timeseries.csv"
SUMMARY_FILE = "summary.json"
CSV_FORMAT = "%.9g"  # 9 significant digits: round-trips float32-level detail, keeps files small
CSV_DELIMITER = ","
JSON_INDENT = 2
TIMESTAMP_FORMAT = "%Y%m%dT%H%M%SZ"
MAX_DIR_SUFFIX = 1000  # runs started within the same second get -2, -3, ...
_UNSAFE_LABEL_CHARS = re.compile(r"[^A-Za-z0-9._-]+")


def utc_timestamp() -> str:
    """The current UTC time as a compact, sortable folder-name stamp."""
    return datetime.now(UTC).strftime(TIMESTAMP_FORMAT)


def safe_label(label: str) -> str:
    """A label usable as a folder name on every OS (scenario names come from user files)."""
    cleaned = _UNSAFE_LABEL_CHARS.sub("_", label).strip("._")
    return cleaned or "run"


def new_run_dir(base: str | Path, label: str) -> Path:
    """Create and return ``base/<UTC timestamp>-<label>``; never reuse an existing folder (suffix -2, -3, ...)."""
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    stem = f"{utc_timestamp()}-{safe_label(label)}"
    for n in range(1, MAX_DIR_SUFFIX + 1):
        candidate = base / (stem if n == 1 else f"{stem}-{n}")
        try:
            candidate.mkdir()
        except FileExistsError:
            continue
        return candidate
    raise FileExistsError(f"{base}: more than {MAX_DIR_SUFFIX} run folders named {stem}")


def json_safe(value: Any) -> Any:
    """Replace non-finite floats by None (strict JSON has no NaN/Infinity) and numpy scalars by Python ones."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def dumps_json(value: Any) -> str:
    """Strict, indented JSON of a summary-like structure."""
    return json.dumps(json_safe(value), indent=JSON_INDENT, allow_nan=False)


def write_json(path: str | Path, value: Any) -> Path:
    """Write ``value`` as strict JSON with a trailing newline."""
    path = Path(path)
    path.write_text(dumps_json(value) + "\n", encoding="utf-8")
    return path


def write_timeseries(path: str | Path, columns: Iterable[str], data: np.ndarray) -> Path:
    """Header row of column names, then one ``%.9g`` row per sample."""
    path = Path(path)
    columns = list(columns)
    data = np.asarray(data, dtype=float).reshape(-1, len(columns))
    np.savetxt(path, data, fmt=CSV_FORMAT, delimiter=CSV_DELIMITER, header=CSV_DELIMITER.join(columns), comments="")
    return path


def read_timeseries(path: str | Path) -> RunResult:
    """Load a ``timeseries.csv`` (or the run folder holding it) back into a RunResult.

    The summary is filled from a neighbouring ``summary.json`` when there is one.
    """
    path = Path(path)
    if path.is_dir():
        path = path / TIMESERIES_FILE
    with path.open(encoding="utf-8") as fh:
        header = fh.readline().strip()
    if not header:
        raise ValueError(f"{path}: empty file, expected a header row")
    columns = header.split(CSV_DELIMITER)
    data = np.loadtxt(path, delimiter=CSV_DELIMITER, skiprows=1, ndmin=2)
    if data.size == 0:
        data = np.empty((0, len(columns)))
    if data.shape[1] != len(columns):
        raise ValueError(f"{path}: {data.shape[1]} values per row but {len(columns)} column names")
    summary: dict[str, object] = {}
    summary_path = path.parent / SUMMARY_FILE
    if summary_path.exists():
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
    return RunResult(columns, data, summary)


def write_run(result: RunResult, out_dir: str | Path, plots: bool = True, walls: Iterable[Any] = ()) -> dict[str, Any]:
    """Write timeseries.csv, summary.json (+ "out_dir") and, if ``plots``, the figures into ``out_dir``.

    Returns ``{"out_dir", "timeseries", "summary", "figures"}`` (paths; figures a list).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Any] = {"out_dir": out, "figures": []}
    paths["timeseries"] = write_timeseries(out / TIMESERIES_FILE, result.columns, result.data)
    paths["summary"] = write_json(out / SUMMARY_FILE, {**result.summary, "out_dir": str(out)})
    if plots:
        from ycable.outputs import plots as plotting  # matplotlib is slow to import: only when drawing

        paths["figures"] = plotting.draw_all(result, out, walls=walls)
    return paths
