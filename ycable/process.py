"""Signal handling shared by the processes a launcher starts (``ycable plant``, ``ycable flightstack``,
``ycable offboard``)."""

from __future__ import annotations

import signal


def _terminate(signum: int, frame: object) -> None:
    """SIGTERM from the launcher: unwind normally so sockets and the Zenoh session close cleanly."""
    raise SystemExit(128 + signum)


def install_stop_handlers() -> None:
    """SIGTERM unwinds like SIGINT (SystemExit), SIGINT raises KeyboardInterrupt: both reach ``finally``."""
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.default_int_handler)
