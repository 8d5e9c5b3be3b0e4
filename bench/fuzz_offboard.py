"""Issue 13's fuzzing of the offboard path: malformed inputs into the simulated vehicles' ports and the
offboard controllers' autopilot links while ``ycable sitl scenario1 --offboard --autopilot ardupilot`` flies.

Usage: .venv/bin/python bench/fuzz_offboard.py [--count N] [--duration S] [--seed K]

The fuzz starts once the formation is engaged (a flood during the take-off only delays it) and lasts
while the mission flies. The run has issue 13's security on (the vehicles and the controllers'
autopilot links sign, as ArduPilot does; the Zenoh link over mutual TLS): PX4 v1.16 cannot sign, so a
fuzzer's well-formed SET_ATTITUDE_TARGET addressed to a PX4 would be flown, as by the real PX4
(docs/security.md). The offboard path runs in real time, so the flight is not bit-reproducible: the
figures of a clean and a fuzzed run are printed side by side (formation-size error after 10 s, the
hand-back), with what each link refused.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ground.config_file import CONFIG_DIR
from ycable.launcher.children import SitlError
from ycable.launcher.fuzz_driver import Sender, once_engaged, start_offboard_fuzzers
from ycable.launcher.secure_configs import secure_configs
from ycable.launcher.sitl import SitlRun
from ycable.launcher.sitl_offboard import run_sitl_offboard

SETTLE_S = 10.0


def figures(res: Any, out: Path) -> dict[str, object]:
    t = res.col("t_s")
    err = np.abs(res.col("L_m") - res.col("L_d_m"))[t >= SETTLE_S]
    plant = json.loads((out / "plant_stats.json").read_text())
    ctl = [json.loads((out / f"offboard{i}_stats.json").read_text()) for i in (1, 2)]
    return {
        "formation error max / mean after 10 s [mm]": f"{1e3 * err.max():.2f} / {1e3 * err.mean():.2f}",
        "handed back because": res.summary["handed_back_because"],
        "vehicles: setpoints accepted": [v["accepted_setpoints"] for v in plant["vehicles"]],
        "vehicles: refused unsigned / bad signature": [(v["signing_unsigned"], v["signing_bad_signature"])
                                                       for v in plant["vehicles"]],
        "vehicles: datagrams": [v["rx_datagrams"] for v in plant["vehicles"]],
        "controllers: foreign address / refused unsigned": [(c["foreign_address"], c["signing_unsigned"]) for c in ctl],
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1_000_000, help="malformed inputs per input (at most)")
    ap.add_argument("--duration", type=float, default=200.0, help="mission seconds (real time)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rate", type=float, default=None, help="inputs per second per input (default: unpaced)")
    args = ap.parse_args()
    stop = threading.Event()
    senders: list[Sender] = []
    keep: list[Any] = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "configs"
        shutil.copytree(CONFIG_DIR, cfg)
        secure_configs(cfg, offboard_keys=("autopilot_key_file",))
        runs = {}
        for label in ("clean", "fuzzed"):

            def on_started(run: SitlRun, label: str = label) -> None:
                if label == "fuzzed":
                    once_engaged(run, lambda: start_offboard_fuzzers(run, args.count, args.seed, stop, senders, keep,
                                                                     args.rate))  # fmt: skip

            t0 = time.perf_counter()
            try:
                res = run_sitl_offboard("scenario1", Path(tmp) / label, duration_s=args.duration, config_dir=cfg,
                                        autopilot="ardupilot", on_started=on_started)  # fmt: skip
                runs[label] = (figures(res, Path(tmp) / label), time.perf_counter() - t0)
            except SitlError as exc:  # e.g. a controller handed back (its failsafe): the outcome is the figure
                ended = [ln for ln in str(exc).splitlines() if "formation ended early" in ln]
                runs[label] = ({"outcome": (ended or [str(exc).splitlines()[0]])[0]}, time.perf_counter() - t0)
        stop.set()
        for t in senders:
            t.join(5)
        for k in keep:
            k.close()
    print("| figure | clean | fuzzed |")
    print("|---|---|---|")
    for key in dict.fromkeys([*runs["clean"][0], *runs["fuzzed"][0]]):
        print(f"| {key} | {runs['clean'][0].get(key, '-')} | {runs['fuzzed'][0].get(key, '-')} |")
    wall = runs["fuzzed"][1]
    print("\n| input | malformed sent | sent per s |")
    print("|---|---|---|")
    for t in senders:
        print(f"| {t.name} | {t.sent} | {t.sent / t.wall_s if t.wall_s else 0:,.0f} |")
    print(f"\nfuzzed run: {wall:.0f} s wall; every process exited cleanly (a failure raises)")


if __name__ == "__main__":
    main()
