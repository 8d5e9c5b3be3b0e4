"""``ycable sim``: one in-process run of a scenario, its run folder and its summary."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from ground.config import ROTOR_MODELS
from ycable.cli.common import (
    EXIT_OK,
    Progress,
    Setup,
    add_run_options,
    eprint,
    human_summary,
    load_setup,
    prepare_out_dir,
    run_label,
    user_input,
)
from ycable.harness.sim import Simulation
from ycable.outputs import run_folder as output
from ycable.outputs.result import RunResult
from ycable.tools.argtypes import positive_float


def cmd_sim(args: argparse.Namespace) -> int:
    """Run one scenario and write its run folder."""
    with user_input():
        setup = load_setup(args)
        gains = setup.gains.with_epsilon(args.epsilon) if args.epsilon is not None else setup.gains
        vehicle = setup.vehicle
        if args.rotor is not None:  # the paper's idealised actuators, or the lagged, saturating ones
            vehicle = replace(vehicle, rotor=replace(vehicle.rotor, model=args.rotor))
        sim = Simulation(setup.scenario, vehicle, gains, ude_enabled=not args.no_ude)
    if args.no_ude and args.epsilon is not None:
        eprint("note: --epsilon has no effect with --no-ude")
    out_dir = prepare_out_dir(args.out, run_label(setup.scenario, args.epsilon, not args.no_ude))
    progress = Progress(f"sim {setup.scenario.name}:")
    result = sim.run(progress=progress)
    progress.done(f"done, {result.data.shape[0]} samples")
    report_run(result, out_dir, args, setup)
    return EXIT_OK


def report_run(result: RunResult, out_dir: Path, args: argparse.Namespace, setup: Setup) -> None:
    """Write the run folder and print the summary (JSON alone with --json, else for a person)."""
    paths = output.write_run(result, out_dir, plots=not args.no_plots, walls=setup.scenario.walls)
    if args.json:
        print(output.dumps_json({**result.summary, "out_dir": str(out_dir)}))
        eprint(f"outputs in {out_dir}")
    else:
        print(human_summary(result.summary, paths, result.data.shape[0], result.data.shape[1]))


def register_sim(sub: Any) -> None:
    p = sub.add_parser("sim", help="run one scenario in-process and write its run folder")
    add_run_options(p)
    p.add_argument("--epsilon", type=positive_float, metavar="E", help="UDE parameter epsilon (T = epsilon T*)")
    p.add_argument("--rotor", choices=ROTOR_MODELS, help="override vehicle.toml's rotor model")
    p.set_defaults(func=cmd_sim)


# ----------------------------------------------------------------------------------------------
# ycable sweep
