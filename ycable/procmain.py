"""Shared entry-point plumbing of the SITL processes (``python -m sim_plant``, ``python -m flightstack``)."""

from __future__ import annotations

import argparse
import signal
from collections.abc import Callable


def _terminate(signum: int, frame: object) -> None:
    """SIGTERM from the launcher: unwind normally so sockets and the Zenoh session close cleanly."""
    raise SystemExit(128 + signum)


def process_main(
    build_parser: Callable[[], argparse.ArgumentParser],
    run: Callable[[argparse.Namespace], int],
    argv: list[str] | None = None,
) -> int:
    """Parse, install the SIGTERM handler, run; the process's exit code.

    SIGINT is the launchers' clean stop (hand back, write the records), so it raises
    KeyboardInterrupt even when the parent started us with SIGINT ignored (a background job).
    """
    install_stop_handlers()
    return run(build_parser().parse_args(argv))


def install_stop_handlers() -> None:
    """SIGTERM unwinds like SIGINT (SystemExit), SIGINT raises KeyboardInterrupt: both reach ``finally``."""
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.default_int_handler)
