"""Telemetry streams scheduled on the link's clock, changed by MAV_CMD_SET_MESSAGE_INTERVAL.

Each stream is a message id with a default and a current rate (0 Hz: disabled). ``due(now_s)``
lists the streams whose time has come and moves each to the next point of its fixed grid; after a
stall (or at the start) a stream restarts from now instead of bursting to catch up. The clock is
simulated time in SITL, so rates hold at any simulation speed and a paused simulation is silent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

US_PER_S = 1e6
MIN_INTERVAL_US = 1000  # the fastest stream SET_MESSAGE_INTERVAL may ask for (1 kHz)
INTERVAL_DISABLE = -1.0  # SET_MESSAGE_INTERVAL param2 values with a special meaning
INTERVAL_DEFAULT = 0.0
TIME_EPS_S = 1e-9  # tolerance of the schedule against float round-off in the tick time


@dataclass
class Stream:
    """One scheduled message; ``hz`` <= 0 means disabled."""

    name: str
    msg_id: int
    default_hz: float
    hz: float
    next_s: float = -math.inf

    @property
    def interval_us(self) -> int:
        """MESSAGE_INTERVAL semantics: -1 disabled, else the interval."""
        return -1 if self.hz <= 0 else int(round(US_PER_S / self.hz))


class StreamScheduler:
    """The streams of one server component (module docstring)."""

    def __init__(self, defaults_hz: dict[str, float], rates_hz: dict[str, float] | None = None) -> None:
        """``defaults_hz``: MAVLink message name -> default rate; ``rates_hz`` overrides some of them."""
        rates = dict(defaults_hz)
        for name, hz in (rates_hz or {}).items():
            if name not in defaults_hz:
                raise ValueError(f"unknown stream {name!r}; streams: {', '.join(defaults_hz)}")
            if not (math.isfinite(hz) and hz >= 0):
                raise ValueError(f"stream {name}: rate must be a finite number >= 0 Hz, got {hz!r}")
            rates[name] = float(hz)
        self._streams: dict[int, Stream] = {}
        for name, default_hz in defaults_hz.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}")
            self._streams[msg_id] = Stream(name, msg_id, float(default_hz), rates[name])

    def __contains__(self, msg_id: int) -> bool:
        return msg_id in self._streams

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """SET_MESSAGE_INTERVAL: -1 disables, 0 restores the default, else the interval (>= 1 ms).

        False (nothing changed) for a message that is not a stream or an interval out of range.
        """
        s = self._streams.get(msg_id)
        if s is None or not math.isfinite(interval_us):
            return False
        if interval_us == INTERVAL_DISABLE:
            s.hz = 0.0
        elif interval_us == INTERVAL_DEFAULT:
            s.hz = s.default_hz
        elif interval_us >= MIN_INTERVAL_US:
            s.hz = US_PER_S / interval_us
        else:
            return False
        s.next_s = now_s  # the new rate starts now
        return True

    def interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us: the interval, -1 disabled, 0 not available."""
        s = self._streams.get(msg_id)
        return 0 if s is None else s.interval_us

    def rate_hz(self, name: str) -> float:
        return next(s.hz for s in self._streams.values() if s.name == name)

    def rates_hz(self) -> dict[str, float]:
        """Current rate of each stream by message name (0 = disabled)."""
        return {s.name: s.hz for s in self._streams.values()}

    def due(self, now_s: float) -> list[int]:
        """The message ids due at ``now_s``, each moved to its next slot."""
        out = []
        for s in self._streams.values():
            if s.hz > 0 and now_s + TIME_EPS_S >= s.next_s:
                period = 1.0 / s.hz
                nxt = s.next_s + period
                s.next_s = nxt if nxt > now_s else now_s + period
                out.append(s.msg_id)
        return out
