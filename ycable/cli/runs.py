"""``ycable plot`` (figures from a run folder or tlogs) and ``ycable sitl`` (the SITL launchers)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ground.scenario import load_scenario
from ycable.cli.common import (
    EXIT_OK,
    EXIT_RUNTIME_ERROR,
    Setup,
    add_run_options,
    eprint,
    load_setup,
    prepare_out_dir,
    run_label,
    user_input,
)
from ycable.cli.sim import report_run
from ycable.launcher.children import SitlError
from ycable.launcher.sitl import run_sitl
from ycable.launcher.sitl_offboard import run_sitl_offboard
from ycable.outputs import run_folder as output
from ycable.outputs.result import RunResult
from ycable.outputs.tlog_result import find_tlogs, result_from_tlogs
from ycable.tools.argtypes import positive_float


def cmd_plot(args: argparse.Namespace) -> int:
    """Draw the paper-style figures of a run folder (its timeseries.csv) or of telemetry logs (.tlog)."""
    from ycable.outputs import plots  # matplotlib is slow to import: only when drawing

    src = Path(args.source)
    with user_input():
        walls = load_scenario(args.scenario).walls if args.scenario else ()
        if src.is_dir() and (src / "timeseries.csv").exists() and not args.from_tlog:
            result, out_dir = output.read_timeseries(src), src
        else:
            tlogs = find_tlogs(src)
            result = result_from_tlogs(tlogs)
            out_dir = Path(args.out) if args.out else (src if src.is_dir() else src.parent) / f"{src.stem}-plots"
            out_dir.mkdir(parents=True, exist_ok=True)
            eprint(f"from {', '.join(str(t) for t in tlogs)}: {result.data.shape[0]} samples")
    figures = plots.draw_all(result, out_dir, walls=walls)
    for f in figures:
        print(f)
    return EXIT_OK


def register_plot(sub: Any) -> None:
    p = sub.add_parser("plot", help="draw the figures of a run folder or of a .tlog")
    p.add_argument("source", metavar="RUN_DIR_OR_TLOG", help="a run folder of `ycable sim/sitl`, or a .tlog")
    p.add_argument("--from-tlog", action="store_true", help="use a run folder's GCS tlogs instead of timeseries.csv")
    p.add_argument("--out", metavar="DIR", help="figure folder for a tlog (default: next to it)")
    p.add_argument("--scenario", metavar="SCENARIO", help="scenario whose corridor walls to draw in the top view")
    p.set_defaults(func=cmd_plot)


# ----------------------------------------------------------------------------------------------
# ycable sitl / plant / flightstack


def cmd_sitl(args: argparse.Namespace) -> int:
    """Run a scenario as three processes (plant, two flight stacks) over MAVLink and Zenoh."""

    with user_input():
        setup = load_setup(args)
        if args.speed is not None and not (args.realtime or args.offboard):
            raise ValueError("--speed needs --realtime or --offboard")
        if args.autopilot != "px4" and not args.offboard:
            raise ValueError("--autopilot needs --offboard")
        if args.offboard and (args.realtime or args.no_ude or args.epsilon is not None):
            raise ValueError("--offboard is real time with the configured gains: no --realtime, --no-ude, --epsilon")
    if args.offboard:
        return _sitl_offboard(args, setup)
    out_dir = prepare_out_dir(args.out, run_label(setup.scenario, args.epsilon, not args.no_ude) + "-sitl")
    eprint(f"sitl {setup.scenario.name}: plant + 2 flight stacks, run folder {out_dir}")
    try:
        result = run_sitl(
            args.scenario,
            out_dir,
            epsilon=args.epsilon,
            ude=not args.no_ude,
            duration_s=args.duration,
            config_dir=Path(args.config_dir) if args.config_dir else None,
            realtime=args.realtime,
            speed=args.speed or 1.0,
            free=args.free_ports,
        )
    except SitlError as exc:
        eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    return _report_sitl(result, out_dir, args, setup)


def _report_sitl(result: RunResult, out_dir: Path, args: argparse.Namespace, setup: Setup) -> int:
    report_run(result, out_dir, args, setup)
    if not args.json:  # --json: stdout is the JSON document alone
        print("  tlogs: " + ", ".join(result.summary.get("tlogs", [])) + "  (mavlogdump.py / MAVExplorer.py)")
    return EXIT_OK


def _sitl_offboard(args: argparse.Namespace, setup: Setup) -> int:

    out_dir = prepare_out_dir(args.out, f"{setup.scenario.name}-offboard")
    eprint(f"sitl {setup.scenario.name} --offboard: plant in vehicle mode + 2 x ycable offboard, run folder {out_dir}")
    try:
        result = run_sitl_offboard(
            args.scenario,
            out_dir,
            duration_s=args.duration,
            config_dir=Path(args.config_dir) if args.config_dir else None,
            speed=args.speed or 1.0,
            free=args.free_ports,
            autopilot=args.autopilot,
        )
    except SitlError as exc:
        eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    return _report_sitl(result, out_dir, args, setup)


def register_sitl(sub: Any) -> None:
    p = sub.add_parser("sitl", help="run a scenario as SITL: plant and two flight-stack processes (lockstep)")
    add_run_options(p)
    p.add_argument("--epsilon", type=positive_float, metavar="E", help="UDE parameter epsilon (T = epsilon T*)")
    p.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    p.add_argument("--speed", type=positive_float, metavar="X",
                   help="real-time speed factor (with --realtime or --offboard)")  # fmt: skip
    p.add_argument("--offboard", action="store_true",
                   help="the drop-in path: plant in vehicle mode (PX4-like MAVLink vehicles) + one `ycable offboard` "
                   "per vehicle, in real time")  # fmt: skip
    p.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot"),
        default="px4",
        help="with --offboard: the dialect of the simulated vehicles and of the controllers",
    )
    p.add_argument(
        "--free-ports", action="store_true",
        help="move the run to free ports instead of configs/sitl.toml's (4560+N, 7447+N, 14540)",
    )  # fmt: skip
    p.set_defaults(func=cmd_sitl)
