"""The ``ycable`` command line: one module per group of subcommands, the parser and ``main`` here.

Each subcommand is a ``register_*`` function that adds its parser and sets ``func``. ``COMMANDS`` names
the module and the register function of each; ``main`` imports only the module of the command it runs
(the full parser is built only for the top-level help or an unknown command), so a SITL child process
(``ycable plant``, ``ycable flightstack``) starts without loading Dask, matplotlib or the offboard
controller.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from ycable.cli.common import EXIT_INTERRUPTED, EXIT_RUNTIME_ERROR, EXIT_USAGE, Register, UsageError, eprint

# command -> (module, register function), in the order of the help
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("ycable.cli.sim", "register_sim"),
    "sweep": ("ycable.cli.sweep", "register_sweep"),
    "campaign": ("ycable.cli.campaign", "register_campaign"),
    "plot": ("ycable.cli.runs", "register_plot"),
    "sitl": ("ycable.cli.runs", "register_sitl"),
    "plant": ("ycable.cli.processes", "register_plant"),
    "flightstack": ("ycable.cli.processes", "register_flightstack"),
    "offboard": ("ycable.cli.processes", "register_offboard"),
    "px4-position": ("ycable.cli.processes", "register_px4_position"),
    "inspect": ("ycable.tools.inspector", "register_inspect"),
    "mocap-relay": ("ycable.cli.mocap", "register_mocap_relay"),
    "keygen": ("ycable.cli.keys", "register_keygen"),
    "certs": ("ycable.cli.keys", "register_certs"),
}


def register_function(command: str) -> Register:
    """The register function of ``command`` (importing its module)."""
    module, name = COMMANDS[command]
    return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]


def all_subcommands() -> list[Register]:
    """Every subcommand's register function, in the order of the help."""
    return [register_function(c) for c in COMMANDS]


def build_parser(subcommands: Sequence[Register] | None = None) -> argparse.ArgumentParser:
    """The top-level parser with one subparser per registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="ycable",
        description="Two quadrotors, one payload on a Y-shaped cable: simulation and flight-software tools.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in all_subcommands() if subcommands is None else subcommands:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (default sys.argv[1:]), run the subcommand and return its exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    only = args_list[0] if args_list and args_list[0] in COMMANDS else None
    parser = build_parser(None if only is None else [register_function(only)])
    try:
        args = parser.parse_args(args_list)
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
