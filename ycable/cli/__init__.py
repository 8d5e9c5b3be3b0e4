"""The ``ycable`` command line: one module per group of subcommands, the parser and ``main`` here.

Each subcommand is a ``register_*`` function that adds its parser and sets ``func``; other subcommands
(``sitl``, ``plant``, ``flightstack``) plug in by appending their register function to ``SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from ycable.cli.campaign import register_campaign
from ycable.cli.common import EXIT_INTERRUPTED, EXIT_RUNTIME_ERROR, EXIT_USAGE, Register, UsageError, eprint
from ycable.cli.keys import register_certs, register_keygen
from ycable.cli.mocap import register_mocap_relay
from ycable.cli.processes import register_flightstack, register_offboard, register_plant, register_px4_position
from ycable.cli.runs import register_plot, register_sitl
from ycable.cli.sim import register_sim
from ycable.cli.sweep import register_sweep
from ycable.tools.inspector import register_inspect

SUBCOMMANDS: list[Register] = [
    register_sim,
    register_sweep,
    register_campaign,
    register_plot,
    register_sitl,
    register_plant,
    register_flightstack,
    register_offboard,
    register_px4_position,
    register_inspect,
    register_mocap_relay,
    register_keygen,
    register_certs,
]


def build_parser(subcommands: Sequence[Register] | None = None) -> argparse.ArgumentParser:
    """The top-level parser with one subparser per registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="ycable",
        description="Two quadrotors, one payload on a Y-shaped cable: simulation and flight-software tools.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in SUBCOMMANDS if subcommands is None else subcommands:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default sys.argv[1:]), run the subcommand and return its exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0) and usage errors (2): return the code instead of exiting
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return int(args.func(args))
    except UsageError as exc:
        eprint(f"error: {exc}")
        return EXIT_USAGE
    except OSError as exc:
        eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    except KeyboardInterrupt:
        eprint("interrupted")
        return EXIT_INTERRUPTED
