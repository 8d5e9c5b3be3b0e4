"""Simulated seconds per wall second of one in-process scenario-4 run at default rates.

Usage: .venv/bin/python bench/sim_speed.py [--repeat N] [--scenario NAME] [--per-tick]
Prints the real-time factor of each repeat (the first run after a fresh install also pays numba's
one-off compilation, which is reported separately), the median, and the peak resident memory.
``--per-tick``: the same for the per-tick Python loop (``Simulation.run(compiled=False)``: each flight
stack's ``FlightStack.step`` and the plant's ``step``, as the SITL processes call them) after the
compiled loop's figure.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

from ground.config import load_gains, load_vehicle
from ground.scenario import load_scenario
from ycable.harness.sim import Simulation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--scenario", default="scenario4")
    ap.add_argument("--per-tick", action="store_true", help="also time the per-tick Python loop")
    args = ap.parse_args()
    vehicle, gains, scenario = load_vehicle(), load_gains(), load_scenario(args.scenario)
    t0 = time.perf_counter()
    Simulation(scenario.with_duration(0.1), vehicle, gains).run()  # compile / load the numba cache
    print(f"warm-up (numba compile or cache load): {time.perf_counter() - t0:.2f} s")
    for compiled in (True, False) if args.per_tick else (True,):
        factors = []
        if args.per_tick:
            print("compiled loop:" if compiled else "per-tick loop (compiled=False):")
        for i in range(args.repeat):
            res = Simulation(scenario, vehicle, gains).run(compiled=compiled)
            s = res.summary
            factors.append(s["sim_time_s"] / s["sim_wall_s"])
            sim_s, wall_s = s["sim_time_s"], s["sim_wall_s"]
            print(f"run {i + 1}: {sim_s:.1f} s simulated in {wall_s:.3f} s wall -> {factors[-1]:.1f}x real time")
        print(
            f"median: {statistics.median(factors):.1f}x real time ({args.scenario}, attitude "
            f"{gains.attitude_hz:g} Hz, position {gains.position_hz:g} Hz, plant {scenario.plant_rate_hz:g} Hz)"
        )
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak RSS: {rss_mb:.0f} MB")


if __name__ == "__main__":
    main()
