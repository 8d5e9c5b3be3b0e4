"""Telemetry logs in the .tlog format of MAVProxy/QGroundControl (read by mavlogdump, MAVExplorer).

Each record is an 8-byte big-endian timestamp in microseconds since the Unix epoch followed by one
raw MAVLink packet.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends MAVLink packets with their timestamps to a .tlog file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: BinaryIO = self.path.open("wb")
        self.records = 0

    def write(self, time_us: int, packet: bytes) -> None:
        self._fh.write(_STAMP.pack(time_us))
        self._fh.write(packet)
        self.records += 1

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
