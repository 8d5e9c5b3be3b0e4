"""Lockstep real-time factor of the three-process SITL (scenario 4, default rates) and where a step goes.

Usage: .venv/bin/python bench/sitl_speed.py [--duration S] [--scenario NAME] [--hil-transport tcp|unix]
Runs `ycable sitl` once (plant + two flight-stack processes, MAVLink over TCP, Zenoh between the
stacks) and prints the real-time factor of the lockstep loop and the per-step time of each part, as
each process measured it (perf_counter around each part; waiting is time blocked for the others).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from ycable.launcher.sitl import run_sitl


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--scenario", default="scenario4")
    ap.add_argument("--hil-transport", choices=("tcp", "unix"), default=None, help="default: configs/sitl.toml's")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        res = run_sitl(args.scenario, out, duration_s=args.duration, hil_transport=args.hil_transport)
        s = res.summary
        plant = json.loads((out / "plant_stats.json").read_text())
        stacks = [json.loads((out / f"vehicle{i}_stats.json").read_text()) for i in (1, 2)]
    steps = plant["steps"] + 1
    print(f"{args.scenario}: {s['sim_time_s']:.1f} s simulated in {s['sim_wall_s']:.2f} s wall "
          f"-> {s['real_time_factor']:.2f}x real time ({steps} lockstep steps, "
          f"{s['attitude_hz']:g} Hz HIL exchange, {s['position_hz']:g} Hz Zenoh exchange)")  # fmt: skip
    print(f"wall time per lockstep step: {1e6 * s['sim_wall_s'] / steps:.0f} us")
    print("plant, per step [us]:")
    for k, v in plant["timing_s"].items():
        print(f"  {k:28s} {1e6 * v / steps:8.1f}")
    for st in stacks:
        print(f"flight stack of vehicle {st['vehicle_id']}, per step [us]:")
        for k, v in st["timing_s"].items():
            print(f"  {k:28s} {1e6 * v / steps:8.1f}")
        ctl = st["timing_s"]["flightstack_step_incl_peer_receive"] - st["timing_s"]["zenoh_receive"]
        print(f"  {'controller (law only)':28s} {1e6 * ctl / steps:8.1f}")


if __name__ == "__main__":
    main()
