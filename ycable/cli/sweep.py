"""``ycable sweep``: a scenario flown for several epsilons (and without the UDE): Figure 12's table."""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ycable.cli.common import (
    EXIT_OK,
    NO_UDE_LABEL,
    Progress,
    add_run_options,
    eprint,
    epsilon_list,
    fmt,
    load_setup,
    prepare_out_dir,
    user_input,
)
from ycable.harness.sim import Simulation
from ycable.outputs import run_folder as output
from ycable.outputs.result import RunResult

PAPER_EPSILONS = "0.5,1,2,5"  # Section 4.4 / Figure 12
SWEEP_CSV = "sweep.csv"
SWEEP_JSON = "sweep.json"
CASE_DIR_PREFIX = "case-"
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
    cells = [list(SWEEP_COLUMNS)] + [["-" if r[c] is None else fmt(r[c]) for c in SWEEP_COLUMNS] for r in rows]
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
        eprint(f"outputs in {out_dir}")
    else:
        print(format_table(rows))
        print(f"outputs in {out_dir}/: {SWEEP_CSV}, {SWEEP_JSON}, {CASE_DIR_PREFIX}<case>/timeseries.csv", end="")
        print(f", {Path(figure).name}" if figure else " (no figure: --no-plots)")
    return EXIT_OK


def register_sweep(sub: Any) -> None:
    p = sub.add_parser("sweep", help="run a scenario for several epsilons (Figure 12) and tabulate the results")
    add_run_options(p)
    p.add_argument(
        "--epsilon",
        type=epsilon_list,
        default=epsilon_list(PAPER_EPSILONS),
        metavar="E1,E2,...",
        help=f"comma-separated epsilons (default: the paper's {PAPER_EPSILONS})",
    )
    p.set_defaults(func=cmd_sweep)


# ----------------------------------------------------------------------------------------------
# ycable plot
