"""A campaign's results folder: rows appended as runs finish (resumable), the table written at the end.

    campaign.json   which campaign made the folder (its fingerprint: a changed file must not resume here)
    rows.jsonl      one JSON row per finished run, appended and flushed as each one finishes
    timing.csv      key, wall seconds of each run (kept out of the table: not a function of the seed)
    table.parquet   the table: one row per run in campaign order (case, then seed), every column
    table.csv       the same as CSV

JSON keeps every float exactly (shortest round-trip repr), so a table rebuilt from rows.jsonl is the
table the runs made, whichever worker made them and in whichever order they finished.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from ground.campaign_config import Campaign

log = logging.getLogger("ycable.campaign")
LEADING = ("key", "case", "seed", "ude", "epsilon", "outcome", "reason")


class FolderError(RuntimeError):
    """The results folder belongs to another campaign (or is not a results folder)."""


class ResultStore:
    def __init__(self, folder: Path, campaign: Campaign) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        meta = folder / "campaign.json"
        mine = {"name": campaign.name, "fingerprint": campaign.fingerprint(), "source": campaign.source}
        if meta.exists():
            theirs = json.loads(meta.read_text())
            if theirs.get("fingerprint") != mine["fingerprint"]:
                raise FolderError(
                    f"{folder} holds the results of another campaign ({theirs.get('name')} from "
                    f"{theirs.get('source')}, or this file since changed): use another --out"
                )
        elif any(folder.iterdir()):
            raise FolderError(f"{folder} is not empty and holds no campaign.json: use another --out")
        else:
            meta.write_text(json.dumps(mine, indent=2) + "\n")
        self.rows_path = folder / "rows.jsonl"
        self.timing_path = folder / "timing.csv"
        self.rows: dict[str, dict[str, Any]] = {}
        self._read_rows()

    def _read_rows(self) -> None:
        if not self.rows_path.exists():
            return
        text = self.rows_path.read_text()
        good = []
        for n, line in enumerate(text.splitlines(), 1):
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                # an interrupted write leaves the last line cut short: that run is run again
                log.warning("%s:%d: a row cut short (an interrupted run): it will run again", self.rows_path, n)
                continue
            self.rows[row["key"]] = row
            good.append(line)
        clean = "".join(f"{line}\n" for line in good)
        if clean != text:  # drop the cut row for good (written aside, then moved: never half a file)
            tmp = self.rows_path.with_suffix(".tmp")
            tmp.write_text(clean)
            tmp.replace(self.rows_path)

    def done(self) -> set[str]:
        return set(self.rows)

    def add(self, row: dict[str, Any], wall_s: float) -> None:
        """Keep one finished run (flushed at once: an interrupted campaign resumes after it)."""
        self.rows[row["key"]] = row
        with self.rows_path.open("a") as fh:
            fh.write(json.dumps(row, allow_nan=True) + "\n")
        new = not self.timing_path.exists()
        with self.timing_path.open("a") as fh:
            if new:
                fh.write("key,wall_s\n")
            fh.write(f"{row['key']},{wall_s!r}\n")

    def table(self, keys: list[str]) -> pa.Table:
        """The rows of ``keys`` (campaign order) as one table; a column a row lacks is null there."""
        rows = [self.rows[k] for k in keys if k in self.rows]
        names = list(LEADING) + sorted({c for r in rows for c in r} - set(LEADING))
        columns = {}
        for name in names:
            values = [r.get(name) for r in rows]
            if all(v is None or isinstance(v, float) or (isinstance(v, int) and not isinstance(v, bool))
                   for v in values) and any(isinstance(v, float) for v in values):  # fmt: skip
                values = [math.nan if v is None else float(v) for v in values]
            columns[name] = values
        return pa.table(columns)

    def write_table(self, keys: list[str]) -> tuple[Path, Path]:
        t = self.table(keys)
        pq.write_table(t, self.folder / "table.parquet")
        pa_csv.write_csv(t, self.folder / "table.csv")
        return self.folder / "table.parquet", self.folder / "table.csv"
