"""Formation error of the offboard path (`ycable sitl --offboard`) against the setpoint/telemetry rate.

Usage: .venv/bin/python bench/offboard_rates.py [--rates 50,100,250] [--duration 80] [--scenario scenario1]
                                                [--autopilot px4|ardupilot] [--thrust-meaning climb_rate|thrust]
For each rate, configs/offboard.toml is copied with setpoint_hz and both telemetry streams set to it,
the scenario is flown through the plant in vehicle mode and two `ycable offboard` processes (at 2x
real time up to 100 Hz, 1x above, so the 2 cores keep up), and the figures are printed. The
in-process full stack (250 Hz position and attitude loops) is the reference line.
"""

from __future__ import annotations

import argparse
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ground.config import load_gains, load_vehicle
from ground.config_file import CONFIG_DIR
from ground.scenario import load_scenario
from ycable.harness.sim import Simulation
from ycable.launcher.sitl_offboard import run_sitl_offboard
from ycable.outputs.result import RunResult

SETTLE_S = 10.0


def figures(r: RunResult) -> str:
    t, e = r.col("t_s"), r.col("L_m") - r.col("L_d_m")
    s = r.summary
    final = 1e3 * float(s["formation_size_error_final_m"])
    return (f"max {1e3 * float(s['formation_size_error_max_m']):7.2f}  after {SETTLE_S:g} s "
            f"{1e3 * np.abs(e[t >= SETTLE_S]).max():7.2f}  final {final:7.3f}  "
            f"q1 pos final {1e3 * float(s['q1_position_error_final_m']):6.2f}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="50,100,250")
    ap.add_argument("--duration", type=float, default=80.0)
    ap.add_argument("--scenario", default="scenario1")
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument(
        "--thrust-meaning",
        choices=("climb_rate", "thrust"),
        default=None,
        help="ArduPilot: offboard.toml [ardupilot] thrust_meaning (the simulated GUID_OPTIONS follows)",
    )
    args = ap.parse_args()
    ref = Simulation(load_scenario(args.scenario).with_duration(args.duration), load_vehicle(), load_gains()).run()
    print(f"{args.scenario}, {args.duration:g} s: formation size error L - L_d [mm]")
    print(f"  in-process full stack (250 Hz):  {figures(ref)}")
    for rate in (float(r) for r in args.rates.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            cfg = Path(tmp) / "configs"
            shutil.copytree(CONFIG_DIR, cfg)
            text = (cfg / "offboard.toml").read_text()
            for key in ("setpoint_hz", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION"):
                text = re.sub(rf"^{key} = [0-9.]+", f"{key} = {rate}", text, flags=re.M)
            if args.thrust_meaning:
                text = re.sub(r'^thrust_meaning = "[a-z_]+"', f'thrust_meaning = "{args.thrust_meaning}"', text,
                              flags=re.M)  # fmt: skip
            (cfg / "offboard.toml").write_text(text)
            speed = 2.0 if rate <= 100 else 1.0
            r = run_sitl_offboard(args.scenario, Path(tmp) / "run", duration_s=args.duration, config_dir=cfg,
                                  speed=speed, autopilot=args.autopilot)  # fmt: skip
            s = r.summary
            label = args.autopilot + (f"/{args.thrust_meaning}" if args.thrust_meaning else "")
            print(f"  offboard {label} {rate:5.0f} Hz (speed {speed:g}x):   {figures(r)}  "
                  f"tilt-limited {s['tilt_limited']} thrust-limited {s['thrust_limited']}")  # fmt: skip


if __name__ == "__main__":
    main()
