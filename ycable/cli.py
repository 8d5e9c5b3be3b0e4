"""The ``ycable`` command line: in-process simulation runs, epsilon sweeps and re-plotting of run folders.

Each subcommand is a ``register_*`` function that adds its parser and sets ``func``; other subcommands
(``sitl``, ``plant``, ``flightstack``) plug in by appending their register function to ``SUBCOMMANDS``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, TextIO

from ground.config import ROTOR_MODELS, Gains, VehicleParams, load_gains, load_vehicle
from ground.config_file import CONFIG_DIR
from ground.scenario import Scenario, load_scenario
from ycable.harness.sim import Simulation
from ycable.outputs import run_folder as output
from ycable.outputs.result import RunResult
from ycable.tools.argtypes import positive_float
from ycable.tools.inspector import register_inspect

EXIT_OK = 0
EXIT_RUNTIME_ERROR = 1  # the run itself or writing its outputs failed
EXIT_USAGE = 2  # bad arguments or configs: the user must fix their input (argparse uses 2 too)
EXIT_INTERRUPTED = 130  # the shell's convention for SIGINT (128 + 2)
DEFAULT_RUNS_DIR = Path("runs")  # relative to the working directory, like the Makefile's `make clean`
PAPER_EPSILONS = "0.5,1,2,5"  # Section 4.4 / Figure 12
SWEEP_CSV = "sweep.csv"
SWEEP_JSON = "sweep.json"
CASE_DIR_PREFIX = "case-"
NO_UDE_LABEL = "noude"
SWEEP_METRICS = (
    "formation_size_error_max_m",
    "formation_size_error_steady_m",
    "formation_size_error_final_m",
    "q1_position_error_max_m",
    "alpha_max_rad",
    "beta_max_rad",
    "sim_wall_s",
)
SWEEP_COLUMNS = ("case", "epsilon", "ude", *SWEEP_METRICS)
PROGRESS_STEP_PERCENT = 1  # redraw the percent line at most once per percent

Register = Callable[[Any], None]


class UsageError(Exception):
    """The user's input (arguments, config files, output folder) is unusable; reported without a traceback."""


class OutputError(UsageError):
    """The output folder cannot be used (it holds an earlier run, or is a file)."""


@contextmanager
def user_input() -> Iterator[None]:
    """Turn ConfigError/ValueError raised while *loading* into a UsageError (exit 2, no traceback).

    Only the loading and set-up is wrapped: a ValueError inside a run is a bug and keeps its traceback.
    """
    try:
        yield
    except ValueError as exc:  # ConfigError is a ValueError
        raise UsageError(str(exc)) from exc


# ----------------------------------------------------------------------------------------------
# shared helpers


def _epsilon_list(text: str) -> list[float]:
    """argparse type: comma-separated distinct epsilons, each > 0 (``0.5,1,2,5``)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("expected a comma-separated list such as 0.5,1,2,5")
    values = [positive_float(p) for p in parts]
    if len({f"{v:g}" for v in values}) != len(values):
        raise argparse.ArgumentTypeError(f"epsilons must be distinct, got {text!r}")
    return values


def _eprint(*args: object) -> None:
    print(*args, file=sys.stderr, flush=True)


class Progress:
    """A one-line percent counter on stderr; silent when stderr is not a terminal (logs, CI, tests)."""

    def __init__(self, prefix: str, stream: TextIO | None = None) -> None:
        self.prefix = prefix
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty()
        self.last = -PROGRESS_STEP_PERCENT

    def __call__(self, fraction: float) -> None:
        percent = int(100 * fraction)
        if self.enabled and percent >= self.last + PROGRESS_STEP_PERCENT:
            self.last = percent
            self.stream.write(f"\r{self.prefix} {percent:3d}%")
            self.stream.flush()

    def done(self, message: str) -> None:
        if self.enabled:
            self.stream.write("\r\033[K")  # clear the percent line
        self.stream.write(f"{self.prefix} {message}\n")
        self.stream.flush()


@dataclass(frozen=True)
class Setup:
    """Everything loaded from the config files for one command."""

    scenario: Scenario
    vehicle: VehicleParams
    gains: Gains


def _scenario_source(name_or_path: str, config_dir: Path) -> str:
    """A bare name is looked up in ``<config-dir>/scenarios`` first, then in the repo's scenarios."""
    p = Path(name_or_path)
    if p.suffix != ".toml" and not p.exists():
        candidate = config_dir / "scenarios" / f"{name_or_path}.toml"
        if candidate.exists():
            return str(candidate)
    return name_or_path


def load_setup(args: argparse.Namespace) -> Setup:
    """Load vehicle, gains and scenario; raises ConfigError/ValueError naming the file and key."""
    config_dir = Path(args.config_dir) if args.config_dir else CONFIG_DIR
    vehicle = load_vehicle(config_dir / "vehicle.toml")
    gains = load_gains(config_dir / "gains.toml")
    scenario = load_scenario(_scenario_source(args.scenario, config_dir))
    if args.duration is not None:
        scenario = scenario.with_duration(args.duration)
    return Setup(scenario, vehicle, gains)


def prepare_out_dir(out: str | None, label: str) -> Path:
    """``--out DIR`` (created; must be empty if it exists), else a fresh ``runs/<UTC stamp>-<label>``."""
    if out is None:
        return output.new_run_dir(DEFAULT_RUNS_DIR, label)
    path = Path(out)
    if path.exists():
        if not path.is_dir():
            raise OutputError(f"{path}: exists and is not a folder")
        if any(path.iterdir()):
            raise OutputError(f"{path}: folder is not empty; runs are never overwritten, choose another --out")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by every command that runs the in-process simulation."""
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name (scenario1) or path to a scenario TOML")
    p.add_argument("--no-ude", action="store_true", help="disable the UDE (the paper's 'no compensation')")
    p.add_argument("--duration", type=positive_float, metavar="S", help="override the scenario duration [s]")
    p.add_argument("--out", metavar="DIR", help="output folder (default: runs/<UTC timestamp>-<label>)")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--json", action="store_true", help="print only JSON on stdout (progress goes to stderr)")
    p.add_argument(
        "--config-dir",
        metavar="DIR",
        help=f"folder with vehicle.toml, gains.toml (and scenarios/); default {CONFIG_DIR}",
    )


def _fmt(value: object, spec: str = ".4g") -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, (int, float)):
        return format(value, spec)
    return str(value)


def _run_label(scenario: Scenario, epsilon: float | None, ude: bool) -> str:
    if not ude:
        return f"{scenario.name}-{NO_UDE_LABEL}"
    if epsilon is not None:
        return f"{scenario.name}-eps{epsilon:g}"
    return scenario.name


# ----------------------------------------------------------------------------------------------
# ycable sim


def human_summary(summary: dict[str, Any], paths: dict[str, Any], n_samples: int, n_columns: int) -> str:
    """The key figures of a run and where its files are, for a person reading the terminal."""
    s = summary
    mode = f"UDE on, epsilon = {_fmt(s.get('epsilon'))}" if s.get("ude", True) else "UDE off (no compensation)"
    lines = [
        f"{s.get('scenario', '?')} ({mode}): {_fmt(s.get('sim_time_s'))} s simulated in "
        f"{_fmt(s.get('sim_wall_s'), '.3g')} s ({_fmt(s.get('real_time_factor'), '.3g')}x real time)",
        f"  formation size error L - L_d [m]: max {_fmt(s.get('formation_size_error_max_m'))}, "
        f"steady {_fmt(s.get('formation_size_error_steady_m'))}, final {_fmt(s.get('formation_size_error_final_m'))}",
    ]
    for i in (1, 2):
        if f"q{i}_position_error_max_m" in s:
            lines.append(
                f"  vehicle {i} position error [m]: max {_fmt(s[f'q{i}_position_error_max_m'])}, "
                f"final {_fmt(s.get(f'q{i}_position_error_final_m'))}"
            )
    lines.append(
        f"  swing [rad]: alpha max {_fmt(s.get('alpha_max_rad'))}, beta max {_fmt(s.get('beta_max_rad'))}; "
        f"tension min {_fmt(s.get('tension_min_n'))} N; slack events {_fmt(s.get('slack_events'))} "
        f"({_fmt(s.get('slack_time_s'))} s)"
    )
    if "corridor_clearance_min_m" in s:
        lines.append(f"  corridor clearance min [m]: {_fmt(s['corridor_clearance_min_m'])}")
    lines.append(f"  all values finite: {'yes' if s.get('all_finite', True) else 'NO'}")
    out_dir = Path(paths["out_dir"])
    lines.append(f"outputs in {out_dir}/")
    lines.append(f"  {Path(paths['timeseries']).name} ({n_samples} samples x {n_columns} columns)")
    lines.append(f"  {Path(paths['summary']).name}")
    figures = paths.get("figures") or []
    if figures:
        lines.append("  figures: " + ", ".join(Path(f).name for f in figures))
    else:
        lines.append("  figures: none (--no-plots)")
    return "\n".join(lines)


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
        _eprint("note: --epsilon has no effect with --no-ude")
    out_dir = prepare_out_dir(args.out, _run_label(setup.scenario, args.epsilon, not args.no_ude))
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
        _eprint(f"outputs in {out_dir}")
    else:
        print(human_summary(result.summary, paths, result.data.shape[0], result.data.shape[1]))


def register_sim(sub: Any) -> None:
    p = sub.add_parser("sim", help="run one scenario in-process and write its run folder")
    _add_run_options(p)
    p.add_argument("--epsilon", type=positive_float, metavar="E", help="UDE parameter epsilon (T = epsilon T*)")
    p.add_argument("--rotor", choices=ROTOR_MODELS, help="override vehicle.toml's rotor model")
    p.set_defaults(func=cmd_sim)


# ----------------------------------------------------------------------------------------------
# ycable sweep


@dataclass(frozen=True)
class Case:
    label: str
    epsilon: float | None  # None: no UDE, epsilon does not apply
    ude: bool


def sweep_cases(epsilons: Sequence[float], no_ude: bool) -> list[Case]:
    """One case per epsilon, then the 'no compensation' case if asked for."""
    cases = [Case(f"eps{e:g}", e, True) for e in epsilons]
    if no_ude:
        cases.append(Case(NO_UDE_LABEL, None, False))
    return cases


def sweep_row(case: Case, summary: dict[str, Any]) -> dict[str, Any]:
    """One line of sweep.csv: the case and its key figures."""
    row: dict[str, Any] = {"case": case.label, "epsilon": case.epsilon, "ude": case.ude}
    row.update({k: summary.get(k) for k in SWEEP_METRICS})
    return row


def write_sweep_csv(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """sweep.csv: header + one row per case; epsilon blank for the no-UDE case."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(SWEEP_COLUMNS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _csv_cell(v) for k, v in row.items()})
    return path


def _csv_cell(value: object) -> object:
    """Floats as in timeseries.csv, None (not applicable / not finite) as an empty cell."""
    if value is None:
        return ""
    if isinstance(value, float):
        return output.CSV_FORMAT % value
    return value


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The sweep table as aligned text columns."""
    cells = [list(SWEEP_COLUMNS)] + [["-" if r[c] is None else _fmt(r[c]) for c in SWEEP_COLUMNS] for r in rows]
    widths = [max(len(line[i]) for line in cells) for i in range(len(SWEEP_COLUMNS))]
    return "\n".join("  ".join(v.rjust(w) for v, w in zip(line, widths, strict=True)) for line in cells)


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the scenario once per epsilon (+ no UDE), write the table, each timeseries and Figure 12."""
    cases = sweep_cases(args.epsilon, args.no_ude)
    sims = []
    with user_input():  # build every simulation first: a config problem fails before any output is written
        setup = load_setup(args)
        for case in cases:
            gains = setup.gains.with_epsilon(case.epsilon) if case.epsilon is not None else setup.gains
            sims.append(Simulation(setup.scenario, setup.vehicle, gains, ude_enabled=case.ude))
    out_dir = prepare_out_dir(args.out, f"{setup.scenario.name}-sweep")
    rows: list[dict[str, Any]] = []
    results: list[tuple[str, RunResult]] = []
    json_cases: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for k, (case, sim) in enumerate(zip(cases, sims, strict=True), start=1):
        eps_text = f"epsilon={case.epsilon:g}" if case.epsilon is not None else "no compensation"
        progress = Progress(f"[{k}/{len(cases)}] {case.label} ({eps_text}):")
        case_t0 = time.perf_counter()
        result = sim.run(progress=progress)
        case_dir = out_dir / f"{CASE_DIR_PREFIX}{case.label}"
        output.write_run(result, case_dir, plots=False)
        progress.done(
            f"{time.perf_counter() - case_t0:.1f} s (total {time.perf_counter() - t0:.1f} s, "
            f"{100 * k // len(cases)}% of cases)"
        )
        rows.append(sweep_row(case, result.summary))
        results.append((f"ε = {case.epsilon:g}" if case.epsilon is not None else "no compensation", result))
        json_cases.append({**rows[-1], "out_dir": str(case_dir), "summary": result.summary})
    write_sweep_csv(out_dir / SWEEP_CSV, rows)
    figure = None
    if not args.no_plots:
        from ycable.outputs import plots  # matplotlib is slow to import: only when drawing

        figure = plots.fig_sweep(results, out_dir / plots.FIG_SWEEP)
    report = {
        "scenario": setup.scenario.name,
        "out_dir": str(out_dir),
        "table": str(out_dir / SWEEP_CSV),
        "figure": str(figure) if figure else None,
        "cases": json_cases,
    }
    output.write_json(out_dir / SWEEP_JSON, report)
    if args.json:
        print(output.dumps_json(report))
        _eprint(f"outputs in {out_dir}")
    else:
        print(format_table(rows))
        print(f"outputs in {out_dir}/: {SWEEP_CSV}, {SWEEP_JSON}, {CASE_DIR_PREFIX}<case>/timeseries.csv", end="")
        print(f", {Path(figure).name}" if figure else " (no figure: --no-plots)")
    return EXIT_OK


def register_sweep(sub: Any) -> None:
    p = sub.add_parser("sweep", help="run a scenario for several epsilons (Figure 12) and tabulate the results")
    _add_run_options(p)
    p.add_argument(
        "--epsilon",
        type=_epsilon_list,
        default=_epsilon_list(PAPER_EPSILONS),
        metavar="E1,E2,...",
        help=f"comma-separated epsilons (default: the paper's {PAPER_EPSILONS})",
    )
    p.set_defaults(func=cmd_sweep)


# ----------------------------------------------------------------------------------------------
# ycable plot


def cmd_plot(args: argparse.Namespace) -> int:
    """Draw the paper-style figures of a run folder (its timeseries.csv) or of telemetry logs (.tlog)."""
    from ycable.outputs import plots  # matplotlib is slow to import: only when drawing
    from ycable.outputs.tlog_result import find_tlogs, result_from_tlogs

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
            _eprint(f"from {', '.join(str(t) for t in tlogs)}: {result.data.shape[0]} samples")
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
    from ycable.launcher.sitl import SitlError, run_sitl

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
    out_dir = prepare_out_dir(args.out, _run_label(setup.scenario, args.epsilon, not args.no_ude) + "-sitl")
    _eprint(f"sitl {setup.scenario.name}: plant + 2 flight stacks, run folder {out_dir}")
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
        _eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    return _report_sitl(result, out_dir, args, setup)


def _report_sitl(result: RunResult, out_dir: Path, args: argparse.Namespace, setup: Setup) -> int:
    report_run(result, out_dir, args, setup)
    if not args.json:  # --json: stdout is the JSON document alone
        print("  tlogs: " + ", ".join(result.summary.get("tlogs", [])) + "  (mavlogdump.py / MAVExplorer.py)")
    return EXIT_OK


def _sitl_offboard(args: argparse.Namespace, setup: Setup) -> int:
    from ycable.launcher.sitl import SitlError
    from ycable.launcher.sitl_offboard import run_sitl_offboard

    out_dir = prepare_out_dir(args.out, f"{setup.scenario.name}-offboard")
    _eprint(f"sitl {setup.scenario.name} --offboard: plant in vehicle mode + 2 x ycable offboard, run folder {out_dir}")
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
        _eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    return _report_sitl(result, out_dir, args, setup)


def register_sitl(sub: Any) -> None:
    p = sub.add_parser("sitl", help="run a scenario as SITL: plant and two flight-stack processes (lockstep)")
    _add_run_options(p)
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


def register_plant(sub: Any) -> None:
    import ycable.harness.plant_main as plant_main

    p = sub.add_parser("plant", help="the SITL plant process (started by ycable sitl)")
    plant_main.build_parser(p)
    p.set_defaults(func=plant_main.run)


def register_flightstack(sub: Any) -> None:
    import ycable.harness.flightstack_main as fs_main

    p = sub.add_parser("flightstack", help="one SITL flight-stack process (started by ycable sitl)")
    fs_main.build_parser(p)
    p.set_defaults(func=fs_main.run)


def register_offboard(sub: Any) -> None:
    import ycable.offboard.main as ob_main

    p = sub.add_parser("offboard", help="fly the cooperative position loop on PX4/ArduPilot vehicles over MAVLink")
    ob_main.build_parser(p)
    p.set_defaults(func=ob_main.run)


SUBCOMMANDS: list[Register] = [
    register_sim,
    register_sweep,
    register_plot,
    register_sitl,
    register_plant,
    register_flightstack,
    register_offboard,
    register_inspect,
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
        _eprint(f"error: {exc}")
        return EXIT_USAGE
    except OSError as exc:
        _eprint(f"error: {exc}")
        return EXIT_RUNTIME_ERROR
    except KeyboardInterrupt:
        _eprint("interrupted")
        return EXIT_INTERRUPTED
