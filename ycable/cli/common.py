"""What every ``ycable`` run command shares: exit codes, usage errors, the setup (configs of one
run), the run folder, progress and the summary printed for a person."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from ground.config import Gains, VehicleParams, load_gains, load_vehicle
from ground.config_file import CONFIG_DIR
from ground.runconfig import DISTURB_HELP, disturb_overrides
from ground.scenario import Scenario, load_scenario
from ycable.outputs import run_folder as output
from ycable.tools.argtypes import positive_float

EXIT_OK = 0
EXIT_RUNTIME_ERROR = 1  # the run itself or writing its outputs failed
EXIT_USAGE = 2  # bad arguments or configs: the user must fix their input (argparse uses 2 too)
EXIT_INTERRUPTED = 130  # the shell's convention for SIGINT (128 + 2)
DEFAULT_RUNS_DIR = Path("runs")  # relative to the working directory, like the Makefile's `make clean`
PROGRESS_STEP_PERCENT = 1  # redraw the percent line at most once per percent
NO_UDE_LABEL = "noude"  # the run label of a case without the UDE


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


def epsilon_list(text: str) -> list[float]:
    """argparse type: comma-separated distinct epsilons, each > 0 (``0.5,1,2,5``)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("expected a comma-separated list such as 0.5,1,2,5")
    values = [positive_float(p) for p in parts]
    if len({f"{v:g}" for v in values}) != len(values):
        raise argparse.ArgumentTypeError(f"epsilons must be distinct, got {text!r}")
    return values


def eprint(*args: object) -> None:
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
    scenario = load_scenario(
        _scenario_source(args.scenario, config_dir), disturb_overrides(getattr(args, "disturb", None))
    )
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


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Options shared by every command that runs the in-process simulation."""
    p.add_argument("scenario", metavar="SCENARIO", help="scenario name (scenario1) or path to a scenario TOML")
    p.add_argument("--disturb", action="append", metavar="KEY=VALUE", help=DISTURB_HELP)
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


def fmt(value: object, spec: str = ".4g") -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, (int, float)):
        return format(value, spec)
    return str(value)


def run_label(scenario: Scenario, epsilon: float | None, ude: bool) -> str:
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
    mode = f"UDE on, epsilon = {fmt(s.get('epsilon'))}" if s.get("ude", True) else "UDE off (no compensation)"
    lines = [
        f"{s.get('scenario', '?')} ({mode}): {fmt(s.get('sim_time_s'))} s simulated in "
        f"{fmt(s.get('sim_wall_s'), '.3g')} s ({fmt(s.get('real_time_factor'), '.3g')}x real time)",
        f"  formation size error L - L_d [m]: max {fmt(s.get('formation_size_error_max_m'))}, "
        f"steady {fmt(s.get('formation_size_error_steady_m'))}, final {fmt(s.get('formation_size_error_final_m'))}",
    ]
    for i in (1, 2):
        if f"q{i}_position_error_max_m" in s:
            lines.append(
                f"  vehicle {i} position error [m]: max {fmt(s[f'q{i}_position_error_max_m'])}, "
                f"final {fmt(s.get(f'q{i}_position_error_final_m'))}"
            )
    lines.append(
        f"  swing [rad]: alpha max {fmt(s.get('alpha_max_rad'))}, beta max {fmt(s.get('beta_max_rad'))}; "
        f"tension min {fmt(s.get('tension_min_n'))} N; slack events {fmt(s.get('slack_events'))} "
        f"({fmt(s.get('slack_time_s'))} s)"
    )
    if "corridor_clearance_min_m" in s:
        lines.append(f"  corridor clearance min [m]: {fmt(s['corridor_clearance_min_m'])}")
    absent = s.get("absent_columns") or []
    note = f" ({len(absent)} columns this harness does not have: {', '.join(absent[:3])}...)" if absent else ""
    lines.append(f"  all values finite: {'yes' if s.get('all_finite', True) else 'NO'}{note}")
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
