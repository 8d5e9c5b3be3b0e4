"""``ycable plot`` (figures from a run folder or tlogs) and ``ycable sitl`` (the SITL launchers)."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ground.disturbances import check_applicable
from ground.runconfig import disturb_overrides
from ground.scenario import load_scenario
from ground.sitl_config import HIL_TRANSPORT_HELP, HIL_TRANSPORTS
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
from ycable.launcher.ardupilot_process import ARDUPILOT_DIR_ENV, arducopter_binary
from ycable.launcher.children import SitlError
from ycable.launcher.px4_process import PX4_DIR_ENV, px4_binary
from ycable.launcher.sitl import run_sitl
from ycable.launcher.sitl_ardupilot import run_sitl_ardupilot
from ycable.launcher.sitl_offboard import run_sitl_offboard
from ycable.launcher.sitl_px4 import run_sitl_px4
from ycable.outputs import run_folder as output
from ycable.outputs.result import RunResult
from ycable.outputs.tlog_result import find_tlogs, result_from_tlogs
from ycable.process import install_stop_handlers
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
    if src.is_dir() and not args.from_tlog:
        from ycable.outputs import ulog

        px4 = ulog.draw_run(src)  # a --px4 run: PX4's own view from its ULogs
        if px4 is not None:
            figures.append(px4)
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
    # SIGTERM (and SIGINT, which a shell's background job ignores) unwind through the launchers' cleanup, so
    # that stopping the launcher stops every process it started (PX4 instances included)
    install_stop_handlers()

    with user_input():
        setup = load_setup(args)
        real_autopilot = args.px4 is not None or args.px4_only or args.ardupilot is not None or args.ardupilot_only
        if args.speed is not None and not (args.realtime or args.offboard or real_autopilot):
            raise ValueError("--speed needs --realtime, --offboard, --px4 or --ardupilot")
        if args.autopilot != "px4" and not args.offboard:
            raise ValueError("--autopilot needs --offboard")
        if args.hil_transport is not None and (args.offboard or real_autopilot):
            raise ValueError("--hil-transport is the lockstep's (plant + our flight stacks): not with --offboard, "
                             "--px4 or --ardupilot")  # fmt: skip
        if args.offboard and (args.realtime or args.no_ude or args.epsilon is not None):
            raise ValueError("--offboard is real time with the configured gains: no --realtime, --no-ude, --epsilon")
        harness = "autopilot" if args.offboard or real_autopilot else "sitl"
        check_applicable(setup.scenario.disturbances, harness, setup.scenario.source)
    if args.ardupilot is not None or args.ardupilot_only:
        return _sitl_ardupilot(args, setup)
    if args.px4 is not None or args.px4_only:
        return _sitl_px4(args, setup)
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
            disturb=disturb_overrides(args.disturb),
            hil_transport=args.hil_transport,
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


def _autopilot_root(given: str | None, env: str, binary: Callable[[Path], object], missing: str) -> str:
    """The autopilot checkout of ``--px4`` / ``--ardupilot`` (or the environment variable ``env``); a missing one
    or one without its SITL build is a usage error (ValueError), before anything starts."""
    root = given or os.environ.get(env, "")
    if not root:
        raise ValueError(missing)
    try:
        binary(Path(root))
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
    return root


def _sitl_px4(args: argparse.Namespace, setup: Setup) -> int:
    with user_input():
        root = _autopilot_root(args.px4, PX4_DIR_ENV, px4_binary, f"--px4 needs a PX4 checkout (or set "
                               f"{PX4_DIR_ENV}): PX4-Autopilot v1.16 built with `make px4_sitl_default`")  # fmt: skip
        if args.realtime or args.no_ude or args.epsilon is not None or args.offboard or args.autopilot != "px4":
            raise ValueError("--px4 flies ycable offboard on real PX4 with the configured gains: no --realtime, "
                             "--no-ude, --epsilon, --offboard or --autopilot")  # fmt: skip
    label = f"{setup.scenario.name}-px4" + ("-only" if args.px4_only else "")
    out_dir = prepare_out_dir(args.out, label)
    what = "PX4's own position control" if args.px4_only else "2 x ycable offboard"
    eprint(
        f"sitl {setup.scenario.name} --px4: plant as PX4's simulator + 2 x PX4 {root} + {what}, run folder {out_dir}"
    )
    try:
        result = run_sitl_px4(args.scenario, out_dir, Path(root), px4_only=args.px4_only, duration_s=args.duration,
                              config_dir=Path(args.config_dir) if args.config_dir else None,
                              first_instance=args.px4_instance, speed=args.speed or 1.0,
                              frame=args.px4_frame)  # fmt: skip
    except SitlError as exc:
        eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    report_run(result, out_dir, args, setup)
    if not args.no_plots:
        from ycable.outputs import ulog

        fig = ulog.draw_run(out_dir, same_frame=args.px4_frame == "mocap")
        if fig is not None and not args.json:
            print(f"  PX4's view (from the ULogs): {fig.name}")
    if not args.json:
        print("  ULogs: " + ", ".join(result.summary.get("ulogs", [])) + "  (pyulog: ulog_info, ulog2csv)")
    return EXIT_OK


def _sitl_ardupilot(args: argparse.Namespace, setup: Setup) -> int:
    with user_input():
        root = _autopilot_root(args.ardupilot, ARDUPILOT_DIR_ENV, arducopter_binary, f"--ardupilot needs an "
                               f"ArduPilot checkout (or set {ARDUPILOT_DIR_ENV}) built with `./waf configure "
                               "--board sitl && ./waf copter`")  # fmt: skip
    label = "ardupilot-only" if args.ardupilot_only else "ardupilot"
    out_dir = prepare_out_dir(args.out, f"{setup.scenario.name}-{label}")
    how = "ArduCopter's own position control" if args.ardupilot_only else "ycable offboard on top"
    eprint(f"sitl {setup.scenario.name} --ardupilot: plant as ArduPilot's JSON physics + 2 x ArduCopter {root}, "
           f"{how}; run folder {out_dir}")  # fmt: skip
    try:
        result = run_sitl_ardupilot(args.scenario, out_dir, Path(root), duration_s=args.duration,
                                    config_dir=Path(args.config_dir) if args.config_dir else None,
                                    speed=args.speed or 1.0, ardupilot_only=args.ardupilot_only)  # fmt: skip
    except SitlError as exc:
        eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    report_run(result, out_dir, args, setup)
    if not args.json:
        print("  dataflash logs: " + ", ".join(result.summary.get("dataflash_logs", [])))
    return EXIT_OK


def register_sitl(sub: Any) -> None:
    p = sub.add_parser("sitl", help="run a scenario as SITL: plant and two flight-stack processes (lockstep)")
    add_run_options(p)
    p.add_argument("--epsilon", type=positive_float, metavar="E", help="UDE parameter epsilon (T = epsilon T*)")
    p.add_argument("--realtime", action="store_true", help="pace simulated time to the wall clock")
    p.add_argument("--speed", type=positive_float, metavar="X",
                   help="real-time speed factor (with --realtime, --offboard, --px4 or --ardupilot; below 1 where "
                   "the host cannot keep up)")  # fmt: skip
    p.add_argument("--hil-transport", choices=HIL_TRANSPORTS, default=None, help=HIL_TRANSPORT_HELP)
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
    p.add_argument("--px4", nargs="?", const="", default=None, metavar="PX4_DIR",
                   help="real PX4 v1.16 SITL inside the plant: two PX4 instances (none_iris, our airframe) fly it "
                   f"with `ycable offboard` on top; PX4_DIR is a PX4-Autopilot checkout built with `make "
                   f"px4_sitl_default` (default: ${PX4_DIR_ENV})")  # fmt: skip
    p.add_argument("--px4-only", action="store_true",
                   help="with --px4: no cooperative controller; each PX4 flies its reference as position "
                   "setpoints with its own position control (the baseline)")  # fmt: skip
    p.add_argument("--px4-frame", choices=("mocap", "gps"), default="mocap",
                   help="with --px4: the plant is also the lab's motion capture and both EKFs fuse it "
                   "(configs/mocap.toml; one shared frame), or the vehicles navigate on their simulated "
                   "GPS")  # fmt: skip
    p.add_argument("--ardupilot", nargs="?", const="", default=None, metavar="ARDUPILOT_DIR",
                   help="real ArduCopter SITL inside the plant (its JSON physics); ARDUPILOT_DIR is an ArduPilot "
                   f"checkout built with `./waf copter` (default: ${ARDUPILOT_DIR_ENV}), on the plant's motion "
                   "capture, with `ycable offboard` on top")  # fmt: skip
    p.add_argument("--ardupilot-only", action="store_true",
                   help="with --ardupilot: each ArduCopter flies its reference with its own position control "
                   "(GUIDED), the baseline")  # fmt: skip
    p.add_argument("--px4-instance", type=int, default=None, metavar="K",
                   help="with --px4: PX4 instances K and K+1 (system ids K+1, K+2; default: the first free pair "
                   "from 0)")  # fmt: skip
    p.set_defaults(func=cmd_sitl)
