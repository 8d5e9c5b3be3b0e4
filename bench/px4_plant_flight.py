"""Scenario 1 on real PX4 v1.16 inside the Y-cable plant, beside the full-stack SITL and the PX4-only baseline.

    YCABLE_PX4_DIR=/path/to/PX4-Autopilot python bench/px4_plant_flight.py --out DIR [--repeats N] [--release-s 60]
    python bench/px4_plant_flight.py --analyze DIR          # the table again from the run folders

Flies, one after the other (each about 2 min, paced to the wall clock):

* ``full-stack``: ``ycable sim scenario1`` (the project's own flight stacks; the three-process SITL gives the
  same figures within 1e-6 m);
* ``px4 #k``: ``ycable sitl scenario1 --px4 DIR`` (two real PX4 instances, ``ycable offboard`` on top; the
  plant's motion capture as the frame), ``--repeats`` times;
* ``px4-only``: ``ycable sitl scenario1 --px4 DIR --px4-only`` (PX4's own position control, no cooperative
  controller);
* ``px4 release``: scenario 1 with ``[events] release_s`` (the hook opens through PX4's gripper output).

and prints, from each run's ``timeseries.csv`` (the plant's truth, mission time), after the first 10 s:
formation-size error |L - L_d| max / mean / rms, vehicle 1's position error, the swing and the tension.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SKIP_S = 10.0


def ycable(*args: str, log: Path) -> int:
    with log.open("wb") as f:
        return subprocess.call([sys.executable, "-m", "ycable", *args], cwd=REPO, stdout=f, stderr=subprocess.STDOUT)


def release_scenario(out: Path, release_s: float) -> Path:
    text = (REPO / "configs" / "scenarios" / "scenario1.toml").read_text()
    text = (
        text.replace('name = "scenario1"', 'name = "scenario1_release"', 1) + f"\n[events]\nrelease_s = {release_s}\n"
    )
    path = out / "scenario1_release.toml"
    path.write_text(text)
    return path


def fly(out: Path, px4: str, repeats: int, release_s: float) -> None:
    out.mkdir(parents=True, exist_ok=False)
    runs = [("full-stack", ["sim", "scenario1", "--no-plots"])]
    runs += [(f"px4-{k + 1}", ["sitl", "scenario1", "--px4", px4]) for k in range(repeats)]
    runs += [("px4-only", ["sitl", "scenario1", "--px4", px4, "--px4-only"])]
    runs += [("px4-release", ["sitl", str(release_scenario(out, release_s)), "--px4", px4])]
    codes = {}
    for name, argv in runs:
        print(f"{name}: ycable {' '.join(argv)}", flush=True)
        codes[name] = ycable(*argv, "--out", str(out / name), log=out / f"{name}.log")
        print(f"  exit {codes[name]}", flush=True)
    (out / "bench.json").write_text(json.dumps({"runs": dict(runs), "exit": codes, "release_s": release_s}, indent=2))


def figures(run: Path, release_s: float | None) -> dict[str, float]:
    cols = run.joinpath("timeseries.csv").read_text().splitlines()[0].split(",")
    data = np.loadtxt(run / "timeseries.csv", delimiter=",", skiprows=1)
    c = {n: data[:, i] for i, n in enumerate(cols)}
    t = c["t_s"]
    keep = t >= SKIP_S
    e = np.abs(c["L_m"] - c["L_d_m"])
    p1 = np.sqrt(sum((c[f"q1_{a}_m"] - c[f"ref_{a}_m"]) ** 2 for a in "xyz"))
    out = {"t_end_s": float(t[-1]), "L_err_max_cm": 100 * e[keep].max(), "L_err_mean_cm": 100 * e[keep].mean(),
           "L_err_rms_cm": 100 * math.sqrt(np.mean(e[keep] ** 2)), "p1_err_mean_cm": 100 * p1[keep].mean(),
           "alpha_max_deg": math.degrees(np.abs(c["alpha_rad"][keep]).max()),
           "beta_max_deg": math.degrees(np.abs(c["beta_rad"][keep]).max()),
           "tension_min_n": c["tension_n"][keep].min(), "tension_max_n": c["tension_n"][keep].max()}  # fmt: skip
    if release_s is not None:
        before = keep & (t < release_s)
        after = t >= release_s
        out |= {
            "L_err_max_before_release_cm": 100 * e[before].max(),
            "L_err_max_after_release_cm": 100 * e[after].max(),
        }
        out.pop("tension_min_n")
    return out


def analyze(out: Path) -> None:
    meta = json.loads((out / "bench.json").read_text())
    rows = []
    for name in meta["runs"]:
        run = out / name
        if not (run / "timeseries.csv").exists():
            rows.append((name, f"no result (exit {meta['exit'][name]}; see {name}.log)"))
            continue
        f = figures(run, meta["release_s"] if name == "px4-release" else None)
        rows.append((name, f))
    print(f"scenario 1, after the first {SKIP_S:g} s (plant truth):")
    print(
        "| run | |L-L_d| max / mean / rms [cm] | vehicle 1 |p - p_ref| mean [cm] | alpha / beta max [deg] "
        "| T min / max [N] |"
    )
    print("|---|---|---|---|---|")
    for name, f in rows:
        if isinstance(f, str):
            print(f"| {name} | {f} | | | |")
            continue
        tension = f"{f.get('tension_min_n', float('nan')):.3f} / {f['tension_max_n']:.3f}"
        err = f"{f['L_err_max_cm']:.2f} / {f['L_err_mean_cm']:.2f} / {f['L_err_rms_cm']:.2f}"
        swing = f"{f['alpha_max_deg']:.2f} / {f['beta_max_deg']:.2f}"
        print(f"| {name} | {err} | {f['p1_err_mean_cm']:.2f} | {swing} | {tension} |")
        if "L_err_max_before_release_cm" in f:
            print(f"|   release at {meta['release_s']:g} s | max before {f['L_err_max_before_release_cm']:.2f}, "
                  f"after {f['L_err_max_after_release_cm']:.2f} | | | |")  # fmt: skip
    (out / "table.json").write_text(json.dumps(dict(rows), indent=2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--release-s", type=float, default=60.0)
    ap.add_argument("--analyze", type=Path)
    args = ap.parse_args()
    if args.analyze:
        analyze(args.analyze)
        return 0
    px4 = os.environ.get("YCABLE_PX4_DIR", "")
    if not px4 or args.out is None:
        ap.error("set YCABLE_PX4_DIR to a PX4 v1.16 checkout built with `make px4_sitl_default`, and give --out")
    fly(args.out, px4, args.repeats, args.release_s)
    analyze(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
