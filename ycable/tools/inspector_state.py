"""What ``ycable inspect`` knows of each system, built from MAVLink messages: pure (no clock, no I/O).

``InspectorState.update(msg, t_s)`` consumes one pymavlink message with its time (any clock, as
long as the render uses the same one); ``epoch_clock`` says the times are Unix times (a tlog).
Rates are counted over a sliding window, a system is LOST after ``LOST_AFTER_S`` without a
HEARTBEAT, sequence gaps and non-finite values are counted per system. Tests drive it with
synthetic messages; :mod:`ycable.tools.inspector_render` draws it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

DEFAULT_CONNECTION = "udpin:127.0.0.1:14550"
LOST_AFTER_S = 5.0  # heartbeat silence after which a vehicle is LOST (QGroundControl, MAVProxy: 5 s)
RATE_WINDOW_S = 5.0  # message rates count the arrivals of the last RATE_WINDOW_S
STALE_AFTER_S = 2.0  # a line whose newest value is older than this shows its age
STATUSTEXT_KEEP = 5  # STATUSTEXTs shown per vehicle
ONCE_LISTEN_S = 3.0  # how long `--once` listens to a live connection without --duration
DEFAULT_REFRESH_S = 1.0
GCS_HEARTBEAT_S = 1.0  # period of our own HEARTBEAT on non-udpin connections
POLL_S = 0.05  # longest wait for input before the loop checks the clock again
MAX_BATCH = 1000  # messages handled between two clock checks (a flood cannot starve the display)
SEQ_MODULO = 256
RATES_LINE_WIDTH = 100
EXIT_OK = 0
EXIT_RUNTIME_ERROR = 1
EXIT_USAGE = 2

# ANSI: cursor home, clear to end of line, clear to end of screen, clear screen
_HOME, _EOL, _EOS, _CLEAR = "\x1b[H", "\x1b[K", "\x1b[J", "\x1b[2J"

# Where each NAMED_VALUE_FLOAT of mavlink_bridge.gcs is shown; any other name goes to an "other" line.
FORMATION_NAMES = ("L", "L_D", "FYAW", "PEER_MISS", "HOLDING")
SWING_NAMES = ("ALPHA", "BETA", "TENSION")
UDE_NAMES = ("UDE_X", "UDE_Y", "UDE_Z", "UDE_PSI", "UDE_PHI", "UDE_THE")
KNOWN_NAMES = frozenset(FORMATION_NAMES + SWING_NAMES + UDE_NAMES)
NOT_VEHICLES = frozenset({mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB})


def _text(value: object) -> str:
    """A MAVLink char[] field as str (pymavlink gives str or bytes, maybe NUL-padded)."""
    if isinstance(value, bytes | bytearray):
        value = value.decode("utf-8", errors="replace")
    return str(value).split("\x00", 1)[0]


@dataclass
class StatusText:
    """One STATUSTEXT (chunks of a long text with the same non-zero id are joined)."""

    t_s: float
    severity: int
    text: str
    msg_id: int = 0


@dataclass
class VehicleView:
    """What the inspector knows about one system id; times are those given to ``update``."""

    sysid: int
    first_seen_s: float
    last_seen_s: float
    messages: int = 0
    components: set[int] = field(default_factory=set)
    mav_type: int | None = None
    autopilot: int | None = None
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int | None = None
    last_heartbeat_s: float | None = None
    heartbeats: int = 0
    attitude: tuple[float, float, float] | None = None  # roll, pitch, yaw [rad]
    attitude_s: float | None = None
    position: tuple[float, float, float, float, float, float] | None = None  # x y z vx vy vz, NED
    position_s: float | None = None
    named: dict[str, tuple[float, float]] = field(default_factory=dict)  # name -> (value, t_s)
    errors_comm: int | None = None  # SYS_STATUS: errors the vehicle counted on its own link
    drop_rate_comm: int | None = None  # SYS_STATUS, in c%
    sys_status_s: float | None = None
    seq_lost: int = 0  # messages missing from the sequence numbers, summed over components
    non_finite: int = 0  # messages carrying a NaN or infinite value
    last_seq: dict[int, int] = field(default_factory=dict)  # component -> last sequence number
    arrivals: dict[str, deque[float]] = field(default_factory=dict)  # message type -> arrival times
    statustexts: deque[StatusText] = field(default_factory=lambda: deque(maxlen=STATUSTEXT_KEEP))

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def is_vehicle(self) -> bool:
        """False for a system whose HEARTBEAT says ground station, gimbal or ADS-B receiver."""
        return self.mav_type not in NOT_VEHICLES

    def value(self, name: str) -> float | None:
        """The last NAMED_VALUE_FLOAT called ``name``, or None."""
        entry = self.named.get(name)
        return None if entry is None else entry[0]

    def newest(self, names: Iterable[str]) -> float | None:
        """Time of the newest of these named values, or None if none arrived."""
        times = [self.named[n][1] for n in names if n in self.named]
        return max(times) if times else None


class InspectorState:
    """Everything the inspector shows, built from messages; pure (no clock, no I/O).

    ``update(msg, t_s)`` with each pymavlink message and its time in seconds (any clock, as long as
    ``render(now_s)`` uses the same one); ``epoch_clock`` says the times are Unix times (a tlog),
    which the header then shows as UTC.
    """

    def __init__(
        self,
        source: str = "",
        *,
        lost_after_s: float = LOST_AFTER_S,
        rate_window_s: float = RATE_WINDOW_S,
        epoch_clock: bool = False,
    ) -> None:
        self.source = source
        self.lost_after_s = lost_after_s
        self.rate_window_s = rate_window_s
        self.epoch_clock = epoch_clock
        self.vehicles: dict[int, VehicleView] = {}
        self.start_s: float | None = None
        self.latest_s: float | None = None
        self.messages = 0
        self.bad_data = 0  # BAD_DATA: bad CRC, garbage bytes, bad framing
        self.unknown = 0  # messages of an id the dialect does not know
        self.last_bad_reason = ""
        self._handlers: dict[str, Callable[[VehicleView, Any, float], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "ATTITUDE": self._on_attitude,
            "LOCAL_POSITION_NED": self._on_local_position,
            "NAMED_VALUE_FLOAT": self._on_named_value,
            "SYS_STATUS": self._on_sys_status,
            "STATUSTEXT": self._on_statustext,
        }

    # --- input ------------------------------------------------------------------------------------
    def update(self, msg: Any, t_s: float) -> None:
        """Consume one pymavlink message received (or recorded) at ``t_s``."""
        if self.start_s is None:
            self.start_s = t_s
        self.latest_s = t_s if self.latest_s is None else max(self.latest_s, t_s)
        self.messages += 1
        kind = msg.get_type()
        if kind == "BAD_DATA":  # no trustworthy header: counted for the link, not for a system
            self.bad_data += 1
            self.last_bad_reason = str(getattr(msg, "reason", ""))
            return
        if kind.startswith("UNKNOWN"):  # pymavlink leaves their header (system id) unset
            self.unknown += 1
            return
        sysid = msg.get_srcSystem()
        v = self.vehicles.get(sysid)
        if v is None:
            v = self.vehicles[sysid] = VehicleView(sysid, t_s, t_s)
        v.last_seen_s = max(v.last_seen_s, t_s)
        v.messages += 1
        compid = msg.get_srcComponent()
        v.components.add(compid)
        self._count_sequence(v, compid, msg.get_seq())
        arrivals = v.arrivals.setdefault(kind, deque())
        arrivals.append(t_s)
        while arrivals and arrivals[0] <= t_s - self.rate_window_s:
            arrivals.popleft()
        handler = self._handlers.get(kind)
        if handler is not None:
            handler(v, msg, t_s)

    @staticmethod
    def _count_sequence(v: VehicleView, compid: int, seq: int) -> None:
        last = v.last_seq.get(compid)
        if last is not None:
            v.seq_lost += (seq - last - 1) % SEQ_MODULO
        v.last_seq[compid] = seq

    @staticmethod
    def _check_finite(v: VehicleView, values: Sequence[float]) -> None:
        if not all(math.isfinite(x) for x in values):
            v.non_finite += 1

    def _on_heartbeat(self, v: VehicleView, m: Any, t_s: float) -> None:
        if m.type in NOT_VEHICLES and v.mav_type is not None and v.is_vehicle:
            return  # e.g. a gimbal component of a vehicle: its heartbeat says nothing about the vehicle
        v.mav_type, v.autopilot = m.type, m.autopilot
        v.base_mode, v.custom_mode, v.system_status = m.base_mode, m.custom_mode, m.system_status
        v.last_heartbeat_s = t_s if v.last_heartbeat_s is None else max(v.last_heartbeat_s, t_s)
        v.heartbeats += 1

    def _on_attitude(self, v: VehicleView, m: Any, t_s: float) -> None:
        v.attitude = (float(m.roll), float(m.pitch), float(m.yaw))
        v.attitude_s = t_s
        self._check_finite(v, v.attitude + (m.rollspeed, m.pitchspeed, m.yawspeed))

    def _on_local_position(self, v: VehicleView, m: Any, t_s: float) -> None:
        v.position = (float(m.x), float(m.y), float(m.z), float(m.vx), float(m.vy), float(m.vz))
        v.position_s = t_s
        self._check_finite(v, v.position)

    def _on_named_value(self, v: VehicleView, m: Any, t_s: float) -> None:
        value = float(m.value)
        v.named[_text(m.name)] = (value, t_s)
        self._check_finite(v, (value,))

    def _on_sys_status(self, v: VehicleView, m: Any, t_s: float) -> None:
        v.errors_comm, v.drop_rate_comm, v.sys_status_s = int(m.errors_comm), int(m.drop_rate_comm), t_s

    def _on_statustext(self, v: VehicleView, m: Any, t_s: float) -> None:
        text, msg_id = _text(m.text), int(getattr(m, "id", 0) or 0)
        last = v.statustexts[-1] if v.statustexts else None
        if msg_id and last is not None and last.msg_id == msg_id:  # a further chunk of a long text
            last.text += text
            return
        v.statustexts.append(StatusText(t_s, int(m.severity), text, msg_id))

    # --- queries ----------------------------------------------------------------------------------
    def rate_hz(self, sysid: int, msg_type: str, now_s: float) -> float:
        """Arrivals of ``msg_type`` from ``sysid`` per second over the sliding window ending at ``now_s``.

        The window is the last ``rate_window_s``, or the time since the system was first heard if
        shorter; it is half-open (``now - span``, ``now``], so a stream of f Hz that was running
        before we started listening reads f from the first second on, and a stopped one decays to 0.
        """
        v = self.vehicles.get(sysid)
        if v is None or msg_type not in v.arrivals:
            return 0.0
        span = min(self.rate_window_s, now_s - v.first_seen_s)
        if span <= 0:
            return 0.0
        lo = now_s - span
        return sum(1 for t in v.arrivals[msg_type] if lo < t <= now_s) / span

    def heartbeat_age_s(self, sysid: int, now_s: float) -> float:
        """Seconds since the last HEARTBEAT (since the system was first heard if it never sent one)."""
        v = self.vehicles[sysid]
        return now_s - (v.last_heartbeat_s if v.last_heartbeat_s is not None else v.first_seen_s)

    def is_lost(self, sysid: int, now_s: float) -> bool:
        """True once a system has sent no HEARTBEAT for more than ``lost_after_s``."""
        return self.heartbeat_age_s(sysid, now_s) > self.lost_after_s

    def vehicle_ids(self) -> list[int]:
        """System ids shown as vehicles (not ground stations), in order."""
        return sorted(s for s, v in self.vehicles.items() if v.is_vehicle)
