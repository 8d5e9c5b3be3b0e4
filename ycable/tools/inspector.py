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

Structure. :class:`~ycable.tools.inspector_state.InspectorState` is pure: ``update(msg, t_s)``
consumes one pymavlink message with its time, and :func:`~ycable.tools.inspector_render.render`
returns the text; neither reads a clock or does I/O, so tests drive them with synthetic messages.
``run(connection, ...)`` is the I/O loop: it stamps live messages with ``time.monotonic()`` and
tlog messages with the tlog's own timestamps (pymavlink's ``_timestamp``),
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
from pathlib import Path
from typing import Any, TextIO

from pymavlink.dialects.v20 import common as mavlink

from ycable.tools.argtypes import positive_float
from ycable.tools.inspector_render import render
from ycable.tools.inspector_state import (
    DEFAULT_CONNECTION,
    DEFAULT_REFRESH_S,
    EXIT_OK,
    EXIT_RUNTIME_ERROR,
    EXIT_USAGE,
    GCS_HEARTBEAT_S,
    MAX_BATCH,
    ONCE_LISTEN_S,
    POLL_S,
    InspectorState,
)

# ANSI: cursor home, clear to end of line, clear to end of screen, clear screen
_HOME, _EOL, _EOS, _CLEAR = "\x1b[H", "\x1b[K", "\x1b[J", "\x1b[2J"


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
    text = render(state, now_s)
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
                screen.show(render(state, now))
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
                    screen.show(render(state, log_now()))
                    next_draw = max(next_draw + refresh, time.monotonic())
                time.sleep(min(ahead, POLL_S))
            state.update(msg, t)
            if time.monotonic() >= next_draw:
                screen.show(render(state, t))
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
