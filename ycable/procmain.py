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
    """Parse, install the SIGTERM handler, run; the process's exit code."""
    signal.signal(signal.SIGTERM, _terminate)
    return run(build_parser().parse_args(argv))
