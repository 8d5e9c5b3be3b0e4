"""What a campaign's table says: ``python -m ycable.campaign.report DIR [--x KEY] [--bins N]``.

Prints, from DIR/table.parquet:
- per case: the outcomes and the steady errors (median, 95th percentile, worst);
- Theorem 1's ordering, seed by seed (each seed is flown by every case with the same draws): the share of
  seeds whose error grows with epsilon between each pair of neighbouring epsilons, and over all of them;
- with ``--x``, a drawn quantity (e.g. draw.mismatch.payload_mass, draw.wind.speed_m_s): per case, the
  smallest value at which a run passed 5 cm of steady error or went slack, and the largest value below
  which every run stayed within (the tolerance); and the errors per epsilon in ``--bins`` bins of it, with
  the epsilon of the smallest median error in each bin (where noise makes a small epsilon worse).
docs/robustness.md quotes these tables.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

THRESHOLD_M = 0.05
OUTCOMES = ("ok", "slack", "diverged", "fault")  # what ycable.campaign.jobs.outcome gives, best first
ERRORS = ("steady_formation_size_error_max_m", "steady_position_error_max_m")  # the 5 cm questions
SHOWN = (*ERRORS, "formation_size_error_max_m")  # and the whole run's L error (Figure 12's, start-up included)
SHORT = {"steady_formation_size_error_max_m": "L err", "steady_position_error_max_m": "pos err",
         "formation_size_error_max_m": "L err (whole run)"}  # fmt: skip


class Table:
    """A campaign's table as numpy arrays (None -> NaN for numbers): what the report, the figures and the
    command's summary read."""

    def __init__(self, table: pa.Table | Path) -> None:
        t = table if isinstance(table, pa.Table) else pq.read_table(table)
        self.n = t.num_rows
        self.cols = {n: t.column(n).to_pylist() for n in t.column_names}
        self.case = np.array(self.cols["case"])
        self.seed = np.array(self.cols["seed"])
        self.outcome = np.array(self.cols["outcome"])
        self.cases: list[str] = list(dict.fromkeys(self.cols["case"]))  # in campaign order

    def has(self, name: str) -> bool:
        return name in self.cols

    def num(self, name: str, missing_nan: bool = False) -> np.ndarray:
        """A numeric column; a column no row has is all NaN with ``missing_nan`` (every run of it faulted),
        else an error naming the columns there are (a typo in --x)."""
        if name not in self.cols:
            if missing_nan:
                return np.full(self.n, math.nan)
            raise SystemExit(f"no column {name!r} (columns: {', '.join(sorted(self.cols))})")
        return np.array([math.nan if v is None else float(v) for v in self.cols[name]])

    def epsilons(self) -> list[tuple[str, float]]:
        eps = self.num("epsilon")
        out = {c: float(eps[self.case == c][0]) for c in self.cases if c != "noude"}
        return sorted(out.items(), key=lambda kv: kv[1])


def _cm(v: float) -> str:
    return f"{v * 100:.2f}" if math.isfinite(v) else "-"


def case_table(t: Table) -> str:
    lines = [f"{'case':>9} {'runs':>5} {'ok':>5} {'slack':>5} {'diverged':>8} {'fault':>5}"
             + "".join(f"  {SHORT[e]} cm: median   p95  worst" for e in SHOWN)]  # fmt: skip
    for c in t.cases:
        m = t.case == c
        counts = [int(np.sum(t.outcome[m] == o)) for o in OUTCOMES]
        row = f"{c:>9} {int(m.sum()):>5} {counts[0]:>5} {counts[1]:>5} {counts[2]:>8} {counts[3]:>5}"
        for e in SHOWN:
            v = t.num(e, missing_nan=True)[m]
            v = v[np.isfinite(v)]
            med, p95, worst = (np.median(v), np.percentile(v, 95), v.max()) if v.size else (math.nan,) * 3
            row += f"  {'':>{len(SHORT[e]) + 5}}{_cm(med):>7} {_cm(p95):>6} {_cm(worst):>6}"
        lines.append(row)
    return "\n".join(lines)


def _by_seed(t: Table, name: str) -> dict[str, dict[int, float]]:
    v = t.num(name)
    ok = np.isin(t.outcome, ("ok", "slack"))
    return {c: {int(s): float(x) for s, x, k in zip(t.seed[t.case == c], v[t.case == c], ok[t.case == c],
                                                     strict=True) if k}  # fmt: skip
            for c in t.cases}  # fmt: skip


def ordering_table(t: Table) -> str:
    """Per error: the share of seeds with err(eps_i) < err(eps_i+1) for each pair, and for all pairs at once."""
    eps = t.epsilons()
    if len(eps) < 2:
        return "(one epsilon: no ordering to check)"
    lines = []
    for e in SHOWN:
        d = _by_seed(t, e)
        parts = []
        all_ok = None
        for (ca, a), (cb, b) in zip(eps[:-1], eps[1:], strict=True):
            seeds = sorted(set(d[ca]) & set(d[cb]))
            holds = {s for s in seeds if d[ca][s] < d[cb][s]}
            parts.append(f"{a:g}<{b:g}: {len(holds)}/{len(seeds)}")
            all_ok = holds if all_ok is None else all_ok & holds
        common = set.intersection(*(set(d[c]) for c, _ in eps))
        lines.append(f"{SHORT[e]:>17}: " + ", ".join(parts) + f"; all at once: {len(all_ok or set())}/{len(common)}")
    return "\n".join(lines)


def tolerance_table(t: Table, x_name: str, errors: tuple[str, ...]) -> str:
    """Per case: the smallest x of a failed run (one of ``errors`` > 5 cm, slack, diverged, fault): every run
    with a smaller x stayed within, so it is what the case tolerates; and how many runs failed in all."""
    x = t.num(x_name)
    errs = [t.num(e) for e in errors]
    bad = t.outcome != "ok"
    for v in errs:
        bad |= ~(v <= THRESHOLD_M)
    lines = [f"{'case':>9}  tolerated up to {x_name} (the first failure: what, seed)   failed runs"]
    for c in t.cases:
        m = t.case == c
        n_bad = int(np.sum(m & bad))
        if n_bad == 0:
            lines.append(f"{c:>9}  beyond {np.nanmax(x[m]):.3g}, the largest drawn{'':>22}0/{int(m.sum())}")
            continue
        j = int(np.argmin(np.where(m & bad, x, np.inf)))
        what = t.outcome[j]
        if what == "ok":
            what = next(SHORT[e] for e, v in zip(errors, errs, strict=True) if not v[j] <= THRESHOLD_M)
        lines.append(f"{c:>9}  {x[j]:.3g} ({what}, seed {t.seed[j]}){'':>30}{n_bad}/{int(m.sum())}")
    return "\n".join(lines)


def bins_table(t: Table, x_name: str, n_bins: int, err: str) -> str:
    """The median ``err`` per case in quantile bins of x, and the epsilon with the smallest median per bin."""
    x = t.num(x_name)
    v = t.num(err)
    ok = np.isin(t.outcome, ("ok", "slack"))
    edges = np.quantile(x[np.isfinite(x)], np.linspace(0, 1, n_bins + 1))
    eps = t.epsilons()
    head = f"{x_name + ' bin':>28} " + "".join(f"{c:>10}" for c in t.cases) + "   best epsilon"
    lines = [f"median {SHORT[err]} [cm] per case", head]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inb = (x >= lo) & (x <= hi)
        meds = {}
        row = f"{f'{lo:.3g} .. {hi:.3g}':>28} "
        for c in t.cases:
            m = inb & (t.case == c) & ok & np.isfinite(v)
            meds[c] = float(np.median(v[m])) if m.any() else math.nan
            row += f"{_cm(meds[c]):>10}"
        cand = [(meds[c], e) for c, e in eps if math.isfinite(meds[c])]
        row += f"   {min(cand)[1]:g}" if cand else "   -"
        lines.append(row)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", type=Path, help="a campaign's results folder (holds table.parquet)")
    ap.add_argument("--x", action="append", default=[], help="a drawn column to read tolerance and bins against")
    ap.add_argument("--bins", type=int, default=5)
    args = ap.parse_args(argv)
    t = Table(args.folder / "table.parquet")
    print(case_table(t))
    print("\nTheorem 1's ordering, seed by seed (error grows with epsilon):")
    print(ordering_table(t))
    for x in args.x:
        for errors, what in ((ERRORS, "steady errors"), (SHOWN, "steady errors and the whole run's L error")):
            print(f"\ntolerance ({what} <= {THRESHOLD_M * 100:g} cm, no slack) against {x}:")
            print(tolerance_table(t, x, errors))
        for e in SHOWN:
            print()
            print(bins_table(t, x, args.bins, e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
