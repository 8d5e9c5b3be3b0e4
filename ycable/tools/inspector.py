"""``ycable inspect``: both vehicles' MAVLink telemetry, live in the terminal or replayed from a .tlog.

The inspector listens like a ground station (default ``udpin:127.0.0.1:14550``, where every flight
stack's GCS link sends; any pymavlink connection string works) or reads a ``.tlog`` and shows, per
system id: armed state, system status and mode (HEARTBEAT), position and velocity
(LOCAL_POSITION_NED), attitude (ATTITUDE), the formation telemetry of the NAMED_VALUE_FLOATs (L
against L_D, the formation yaw, the swing angles ALPHA/BETA in degrees, TENSION, the six UDE
estimates, PEER_MISS, HOLDING), link health (time since the last heartbeat, ``LOST`` after
``LOST_AFTER_S`` of silence like a ground station, sequence gaps, non-finite values, the errors the
vehicle reports in SYS_STATUS, and the link's BAD_DATA / unknown-message counts), the rate of every
message type in Hz over a sliding window, and the last STATUSTEXTs.

Structure. ``InspectorState`` is pure: ``update(msg, t_s)`` consumes one pymavlink message with its
time and ``render(now_s)`` returns the text; it reads no clock and does no I/O, so tests drive it
with synthetic messages. ``run(connection, ...)`` is the I/O loop: it stamps live messages with
``time.monotonic()`` and tlog messages with the tlog's own timestamps (pymavlink's ``_timestamp``),
so replayed rates and ages are those of the recording whatever the replay speed.

Output. On a terminal the text is redrawn in place (ANSI cursor-home and clear-to-end codes, no
curses); otherwise one block is printed per refresh, blocks separated by a blank line. ``--once``
prints only the final render: after ``--duration`` seconds (``ONCE_LISTEN_S`` by default) when
live, at the end of the log when replaying. Ctrl-C stops cleanly and prints the final state.

The inspector is passive on ``udpin`` (it never sends, so it does not change what a vehicle does);
on other connections (``udpout``, ``tcp``, serial) it sends a GCS HEARTBEAT once per second, which
is what makes a ``GcsLink`` stream to a ground station that has talked to it.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

from pymavlink.dialects.v20 import common as mavlink

from ycable.tools.argtypes import positive_float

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


def _enum_name(enum: str, value: int, prefix: str) -> str:
    """``MAV_STATE`` 3 -> ``STANDBY``; an unknown value as its number."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name.removeprefix(prefix) if entry is not None else str(value)


def mode_flags(base_mode: int) -> list[str]:
    """The MAV_MODE_FLAG names set in ``base_mode`` other than SAFETY_ARMED (shown on its own)."""
    names = []
    for bit in range(7, -1, -1):
        flag = 1 << bit
        if base_mode & flag and flag != mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            names.append(_enum_name("MAV_MODE_FLAG", flag, "MAV_MODE_FLAG_").removesuffix("_ENABLED"))
    return names


def _text(value: object) -> str:
    """A MAVLink char[] field as str (pymavlink gives str or bytes, maybe NUL-padded)."""
    if isinstance(value, bytes | bytearray):
        value = value.decode("utf-8", errors="replace")
    return str(value).split("\x00", 1)[0]


def _num(value: float | None, spec: str, unit: str = "") -> str:
    return "-" if value is None else f"{format(value, spec)}{unit}"


def _deg(value: float | None, spec: str = "+.2f") -> str:
    return _num(None if value is None else math.degrees(value), spec, " deg")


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

    # --- output -----------------------------------------------------------------------------------
    def render(self, now_s: float) -> str:
        """The whole display at ``now_s`` as plain text (no ANSI codes), lines joined by newlines."""
        lines = [self._header(now_s)]
        if not self.vehicles:
            lines.append("  waiting for MAVLink messages ...")
        for sysid in self.vehicle_ids():
            lines.append("")
            lines.extend(self._vehicle_lines(self.vehicles[sysid], now_s))
        others = [v for v in self.vehicles.values() if not v.is_vehicle]
        if others:
            lines.append("")
            items = [
                f"{v.sysid} ({_enum_name('MAV_TYPE', v.mav_type or 0, 'MAV_TYPE_')}, {v.messages} msgs)"
                for v in sorted(others, key=lambda v: v.sysid)
            ]
            lines.append("other systems: " + ", ".join(items))
        return "\n".join(lines)

    def _elapsed(self, t_s: float) -> float:
        return t_s - (self.start_s if self.start_s is not None else t_s)

    def _header(self, now_s: float) -> str:
        clock = f"t = {self._elapsed(now_s):.1f} s"
        if self.epoch_clock:
            stamp = datetime.fromtimestamp(now_s, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-5]
            clock = f"log time {stamp} UTC ({clock})"
        n = len(self.vehicle_ids())
        bad = f"{self.bad_data} bad data" + (f" (last: {self.last_bad_reason})" if self.bad_data else "")
        return (
            f"ycable inspect  {self.source}  |  {clock}\n"
            f"{n} vehicle{'s' if n != 1 else ''}  |  {self.messages} msgs, {bad}, {self.unknown} unknown  |  "
            f"rates over the last {self.rate_window_s:g} s  |  lost after {self.lost_after_s:g} s without HEARTBEAT"
        )

    def _age(self, t_s: float | None, now_s: float) -> str:
        """`` [7.1 s old]`` when the newest value of a line is stale, else nothing."""
        if t_s is None or now_s - t_s <= STALE_AFTER_S:
            return ""
        return f"  [{now_s - t_s:.1f} s old]"

    def _vehicle_lines(self, v: VehicleView, now_s: float) -> list[str]:
        lost = self.is_lost(v.sysid, now_s)
        kind = "?" if v.mav_type is None else _enum_name("MAV_TYPE", v.mav_type, "MAV_TYPE_")
        pilot = "?" if v.autopilot is None else _enum_name("MAV_AUTOPILOT", v.autopilot, "MAV_AUTOPILOT_")
        comps = ",".join(str(c) for c in sorted(v.components))
        title = f"== sysid {v.sysid}  (comp {comps})  {kind} / {pilot}" + ("  ** LOST **" if lost else "")
        out = [title]

        if v.last_heartbeat_s is None:
            state = "no HEARTBEAT yet"
        else:
            status = "?" if v.system_status is None else _enum_name("MAV_STATE", v.system_status, "MAV_STATE_")
            flags = "|".join(mode_flags(v.base_mode)) or "none"
            state = (
                f"{'ARMED' if v.armed else 'disarmed'}  {status}  custom_mode {v.custom_mode}  "
                f"base_mode 0x{v.base_mode:02x} [{flags}]"
            )
        out.append(f"  state      {state}")

        age = self.heartbeat_age_s(v.sysid, now_s)
        health = f"LOST (no heartbeat for {age:.1f} s)" if lost else f"OK (heartbeat {age:.1f} s ago)"
        reported = (
            f"  |  reported: comm errors {v.errors_comm}, drop {v.drop_rate_comm / 100:.1f}%"
            if v.errors_comm is not None and v.drop_rate_comm is not None
            else ""
        )
        out.append(
            f"  link       {health}  |  {v.messages} msgs  |  seq lost {v.seq_lost}  |  "
            f"non-finite {v.non_finite}{reported}"
        )

        p = v.position
        pos = (
            "-"
            if p is None
            else f"x {p[0]:+.3f}  y {p[1]:+.3f}  z {p[2]:+.3f} m   vx {p[3]:+.2f}  vy {p[4]:+.2f}  vz {p[5]:+.2f} m/s"
        )
        out.append(f"  position   {pos}{self._age(v.position_s, now_s)}")
        a = v.attitude
        att = "-" if a is None else f"roll {_deg(a[0], '+.1f')}  pitch {_deg(a[1], '+.1f')}  yaw {_deg(a[2], '+.1f')}"
        out.append(f"  attitude   {att}{self._age(v.attitude_s, now_s)}")

        size, size_d = v.value("L"), v.value("L_D")
        err = "-" if size is None or size_d is None else f"{(size - size_d) * 1e3:+.1f} mm"
        peer_miss, holding = v.value("PEER_MISS"), v.value("HOLDING")
        out.append(
            f"  formation  L {_num(size, '.4f', ' m')}  L_d {_num(size_d, '.4f', ' m')}  L-L_d {err}  "
            f"FYAW {_deg(v.value('FYAW'), '+.1f')}  PEER_MISS {_num(peer_miss, '.0f')}  "
            f"HOLDING {_num(holding, '.0f')}{self._age(v.newest(FORMATION_NAMES), now_s)}"
        )
        out.append(
            f"  swing      alpha {_deg(v.value('ALPHA'))}  beta {_deg(v.value('BETA'))}  "
            f"tension {_num(v.value('TENSION'), '.3f', ' N')}{self._age(v.newest(SWING_NAMES), now_s)}"
        )
        ude = [_num(v.value(n), "+.3f") for n in UDE_NAMES]
        out.append(
            f"  UDE        x {ude[0]}  y {ude[1]}  z {ude[2]} m/s^2   "
            f"psi {ude[3]}  phi {ude[4]}  theta {ude[5]} rad/s^2{self._age(v.newest(UDE_NAMES), now_s)}"
        )
        other = sorted(n for n in v.named if n not in KNOWN_NAMES)
        if other:
            out.append("  other      " + "  ".join(f"{n} {v.named[n][0]:.4g}" for n in other))

        out.extend(self._rate_lines(v, now_s))
        if v.statustexts:
            for i, st in enumerate(reversed(v.statustexts)):  # newest first
                sev = _enum_name("MAV_SEVERITY", st.severity, "MAV_SEVERITY_")
                label = "  statustext " if i == 0 else " " * 13
                out.append(f"{label}t={self._elapsed(st.t_s):7.1f} s  {sev:<9} {st.text}")
        else:
            out.append("  statustext -")
        return out

    def _rate_lines(self, v: VehicleView, now_s: float) -> list[str]:
        items = []
        for kind in sorted(v.arrivals):
            item = f"{kind} {self.rate_hz(v.sysid, kind, now_s):.1f}"
            if kind == "NAMED_VALUE_FLOAT":
                item += f" ({len(v.named)} names)"
            items.append(item)
        lines: list[str] = []
        label = "  rates Hz   "
        current = label
        for item in items or ["-"]:
            if len(current) + len(item) > RATES_LINE_WIDTH and len(current) > len(label):
                lines.append(current.rstrip())
                current = " " * len(label)
            current += item + "  "
        lines.append(current.rstrip())
        return lines


# ----------------------------------------------------------------------------------------------
# I/O: the terminal, the live loop, the replay


class Screen:
    """Where renders go: redrawn in place on a terminal, else one block per refresh."""

    def __init__(self, out: TextIO, redraw: bool) -> None:
        self.out = out
        self.redraw = redraw
        self._drawn = False

    def show(self, text: str) -> None:
        if self.redraw:
            body = "".join(line + _EOL + "\n" for line in text.split("\n"))
            self.out.write(("" if self._drawn else _CLEAR) + _HOME + body + _EOS)
        else:
            self.out.write(("\n" if self._drawn else "") + text + "\n")
        self._drawn = True
        self.out.flush()


def is_replay(connection: str) -> bool:
    """A path to a .tlog (or any existing file) is replayed; anything else is a pymavlink connection."""
    return connection.lower().endswith(".tlog") or Path(connection).is_file()


def run(
    connection: str = DEFAULT_CONNECTION,
    *,
    once: bool = False,
    duration: float | None = None,
    replay_speed: float = 0.0,
    refresh: float = DEFAULT_REFRESH_S,
    out: TextIO | None = None,
) -> str:
    """Show ``connection`` (live) or replay a .tlog until the end, ``duration`` or Ctrl-C; return the final render.

    Live, ``duration`` is wall seconds (``ONCE_LISTEN_S`` for ``once`` without it; else no limit);
    in a replay it is seconds of log time from the first record, and ``replay_speed`` paces the
    replay (1 = as recorded, 0 = as fast as possible). ``once`` prints only the final render.
    """
    out = sys.stdout if out is None else out
    isatty = getattr(out, "isatty", None)
    screen = Screen(out, redraw=not once and bool(isatty and isatty()))
    if is_replay(connection):
        state, now_s = _replay(connection, screen, once, duration, replay_speed, refresh)
    else:
        state, now_s = _live(
            connection, screen, once, ONCE_LISTEN_S if once and duration is None else duration, refresh
        )
    text = state.render(now_s)
    screen.show(text)
    return text


def _live(
    connection: str, screen: Screen, once: bool, duration: float | None, refresh: float
) -> tuple[InspectorState, float]:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(
        connection, source_system=255, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER
    )
    passive = isinstance(conn, mavutil.mavudp) and conn.udp_server  # udpin: we only listen
    state = InspectorState(connection)
    t0 = time.monotonic()
    next_draw = t0 if not once else math.inf
    next_beat = t0
    try:
        while True:
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                break
            if not passive and now >= next_beat:
                conn.mav.heartbeat_send(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE
                )
                next_beat = now + GCS_HEARTBEAT_S
            got = 0
            while got < MAX_BATCH and (msg := conn.recv_msg()) is not None:
                state.update(msg, time.monotonic())
                got += 1
            now = time.monotonic()
            if now >= next_draw:
                screen.show(state.render(now))
                next_draw = max(next_draw + refresh, now)
            if got == 0:
                wait = min(POLL_S, next_draw - now)
                if duration is not None:
                    wait = min(wait, t0 + duration - now)
                if wait > 0:
                    conn.select(wait)
    except KeyboardInterrupt:
        pass
    finally:
        conn.close()
    return state, time.monotonic()


def _replay(
    path: str, screen: Screen, once: bool, duration: float | None, speed: float, refresh: float
) -> tuple[InspectorState, float]:
    from pymavlink import mavutil

    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such tlog")
    log = mavutil.mavlogfile(path, robust_parsing=True)
    state = InspectorState(f"replay of {path}", epoch_clock=True)
    first_t: float | None = None
    wall0 = time.monotonic()
    next_draw = wall0 if not once else math.inf

    def log_now() -> float:
        """The log time the replay has reached by the wall clock (paced replays only)."""
        assert first_t is not None
        return first_t + (time.monotonic() - wall0) * speed

    try:
        while (msg := log.recv_msg()) is not None:
            t = float(msg._timestamp)
            if first_t is None:
                first_t = t
            if duration is not None and t - first_t > duration:
                break
            while speed > 0 and (ahead := wall0 + (t - first_t) / speed - time.monotonic()) > 0:
                if time.monotonic() >= next_draw:  # keep redrawing through a quiet stretch of the log
                    screen.show(state.render(log_now()))
                    next_draw = max(next_draw + refresh, time.monotonic())
                time.sleep(min(ahead, POLL_S))
            state.update(msg, t)
            if time.monotonic() >= next_draw:
                screen.show(state.render(t))
                next_draw = max(next_draw + refresh, time.monotonic())
    except KeyboardInterrupt:
        pass
    finally:
        log.close()
    return state, state.latest_s if state.latest_s is not None else 0.0


# ----------------------------------------------------------------------------------------------
# command line


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def build_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the inspect arguments to ``p`` (the `ycable inspect` subparser or the module's own parser)."""
    p.add_argument(
        "connection", nargs="?", default=DEFAULT_CONNECTION, metavar="CONNECTION",
        help=f"pymavlink connection (default {DEFAULT_CONNECTION}) or a .tlog file to replay",
    )  # fmt: skip
    p.add_argument("--once", action="store_true", help="print only the final state and exit (scripts, tests)")
    p.add_argument(
        "--duration", type=positive_float, metavar="S",
        help=f"stop after S seconds (live: wall time, default none, {ONCE_LISTEN_S:g} with --once; "
        "replay: log time)",
    )  # fmt: skip
    p.add_argument(
        "--replay-speed", type=_speed, default=0.0, metavar="X",
        help="tlog replay speed: 1 = as recorded, 0 (default) = as fast as possible",
    )  # fmt: skip
    p.add_argument(
        "--refresh", type=positive_float, default=DEFAULT_REFRESH_S, metavar="S",
        help=f"seconds between redraws (default {DEFAULT_REFRESH_S:g})",
    )  # fmt: skip
    return p


def cmd_inspect(args: argparse.Namespace) -> int:
    """Run the inspector with parsed arguments; errors are reported on stderr without a traceback."""
    try:
        run(
            args.connection,
            once=args.once,
            duration=args.duration,
            replay_speed=args.replay_speed,
            refresh=args.refresh,
        )
    except (FileNotFoundError, ValueError) as exc:  # a missing tlog, a malformed connection string
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    except OSError as exc:  # e.g. the address cannot be bound
        print(f"error: {args.connection}: {exc}", file=sys.stderr, flush=True)
        return EXIT_RUNTIME_ERROR
    return EXIT_OK


def register_inspect(sub: Any) -> None:
    """Add the ``inspect`` subcommand to the ``ycable`` subparsers (like ``register_sim``)."""
    p = sub.add_parser("inspect", help="show both vehicles' MAVLink telemetry live, or replay a .tlog")
    build_parser(p)
    p.set_defaults(func=cmd_inspect)
