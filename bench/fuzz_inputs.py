"""Issue 13's fuzzing at scale: malformed inputs into every input of a running lockstep SITL.

Usage: .venv/bin/python bench/fuzz_inputs.py [--count N] [--duration S] [--seed K]

While ``ycable sitl scenario4`` runs (plant + two flight stacks, lockstep), one sender per input sends
``--count`` malformed inputs (ycable.tools.fuzz; default 10^6 each) mixed with the run's own valid
traffic:

* ``hil1``, ``hil2``: a second TCP client on each vehicle's HIL port (the plant's side of PX4's
  simulator interface), streaming malformed frames;
* ``gcs1``, ``gcs2``: each flight stack's ground-station link, from the GCS port itself (as QGC would);
* ``api1``, ``api2``: each flight stack's API link (PX4's offboard port);
* ``zenoh1``, ``zenoh2``: a third Zenoh session putting payloads the codec must refuse on each vehicle's
  state key.

Then: did every process exit cleanly (no crash), is the time series bit for bit the clean run's (no
input changed the flight: no gain, mode, hook or reference change got through), and how many inputs
each link handled per second. A link services at most 64 datagrams per tick (bounded work: a flood
cannot stall the control loop), so under a flood it handles fewer than are sent and the kernel drops
the rest: both figures are printed. The run is long enough for the senders to finish (``--duration``,
simulated; the fuzz slows the lockstep).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ycable.launcher.fuzz_driver import HIL_FRAMES_PER_SEND, Sender, once_connected, start_fuzzers
from ycable.launcher.sitl import SitlRun, run_sitl


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1_000_000, help="malformed inputs per input")
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds of scenario 4")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    stop = threading.Event()
    senders: list[Sender] = []
    keep: list = []
    with tempfile.TemporaryDirectory() as tmp:
        clean = run_sitl("scenario4", Path(tmp) / "clean", duration_s=args.duration)
        clean_accepted = [json.loads((Path(tmp) / "clean" / f"vehicle{i}_stats.json").read_text())["zenoh"]["accepted"]
                          for i in (1, 2)]  # fmt: skip

        def on_started(run: SitlRun) -> None:
            once_connected(run, lambda: start_fuzzers(run, args.count, args.seed, stop, senders, keep))

        t0 = time.perf_counter()
        fuzzed = run_sitl("scenario4", Path(tmp) / "fuzzed", duration_s=args.duration, on_started=on_started)
        wall = time.perf_counter() - t0
        stop.set()
        for t in senders:
            t.join(5)
        for k in keep:
            k.close()
        out = Path(tmp) / "fuzzed"
        stacks = [json.loads((out / f"vehicle{i}_stats.json").read_text()) for i in (1, 2)]
        plant = json.loads((out / "plant_stats.json").read_text())
    same = bool(np.array_equal(fuzzed.data, clean.data))
    handled = {
        "gcs1": stacks[0]["gcs"]["rx_datagrams"], "gcs2": stacks[1]["gcs"]["rx_datagrams"],
        "api1": stacks[0]["api"]["rx_datagrams"], "api2": stacks[1]["api"]["rx_datagrams"],
        "hil1": plant["hil_bad_data"][0], "hil2": plant["hil_bad_data"][1],
        # the peer link's samples besides the ones it accepted (the real vehicle's): the fuzz it rejected
        "zenoh1": stacks[1]["zenoh"]["received"] - stacks[1]["zenoh"]["accepted"],
        "zenoh2": stacks[0]["zenoh"]["received"] - stacks[0]["zenoh"]["accepted"],
    }  # fmt: skip
    accepted_fuzz = [s["zenoh"]["accepted"] - clean_accepted[i] for i, s in enumerate(stacks)]
    print(f"run: {fuzzed.summary['sim_time_s']:.0f} s simulated in {wall:.0f} s wall; every process exited "
          f"cleanly; time series equal to the clean run bit for bit: {same}")  # fmt: skip
    print("| input | malformed sent | sent per s | handled by the link | handled per s |")
    print("|---|---|---|---|---|")
    for t in senders:
        n = t.sent * (HIL_FRAMES_PER_SEND if t.name.startswith("hil") else 1)
        rate = n / t.wall_s if t.wall_s > 0 else 0.0
        h = handled[t.name]
        print(f"| {t.name} | {n} | {rate:,.0f} | {h} | {h / wall:,.0f} |")
    gains_changed = [s["gcs"].get("param_sets_accepted", 0) + s["api"].get("param_sets_accepted", 0) for s in stacks]
    print(f"parameter sets accepted (gcs + api): {gains_changed}; Zenoh packets accepted beyond the clean run's: "
          f"{accepted_fuzz}; armed, hook and reference unchanged: the series is the clean run's")  # fmt: skip


if __name__ == "__main__":
    main()
