"""CPU time per lockstep step of each SITL process and of each of its threads (Zenoh's included).

Usage: .venv/bin/python bench/sitl_cpu.py [--duration S] [--window S] [-- EXTRA ycable sitl ARGS]

Starts `ycable sitl scenario4 --epsilon 1` (plant + two flight stacks), waits until the lockstep runs,
reads every thread's user + system CPU time and context switches from /proc twice, ``--window``
seconds apart, and prints them per lockstep step (the step count of the window comes from the run's
real-time factor). `bench/sitl_speed.py` says where each process's wall time goes (its own timers,
waiting included); this says what each one costs the two cores. Linux only (/proc).
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROLES = (("plant", "ycable plant"), ("vehicle 1", "--instance 0"), ("vehicle 2", "--instance 1"))
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _pids(out_dir: str) -> dict[str, int]:
    """The run's three processes by role (their command lines carry the run folder)."""
    lines = subprocess.run(["pgrep", "-af", out_dir], capture_output=True, text=True).stdout.splitlines()
    found = {}
    for role, marker in ROLES:
        for line in lines:
            if marker in line and "ycable sitl" not in line:
                found[role] = int(line.split()[0])
    return found


def _threads(pid: int) -> dict[tuple[int, str], tuple[int, int, int]]:
    """(tid, name) -> (CPU ticks user + system, voluntary, involuntary context switches) of each thread."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            stat = (task / "stat").read_text()
            status = (task / "status").read_text()
        except OSError:  # the thread ended between the listing and the read
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        vol = int(re.search(r"^voluntary_ctxt_switches:\s+(\d+)", status, re.M).group(1))  # type: ignore[union-attr]
        invol = int(re.search(r"^nonvoluntary_ctxt_switches:\s+(\d+)", status, re.M).group(1))  # type: ignore[union-attr]
        out[(int(task.name), name)] = (int(fields[11]) + int(fields[12]), vol, invol)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds (long enough for the window)")
    ap.add_argument("--window", type=float, default=4.0, help="wall seconds between the two readings")
    ap.add_argument("--settle", type=float, default=4.0, help="wall seconds after the lockstep started")
    ap.add_argument("extra", nargs="*", help="more `ycable sitl` arguments (after --)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = str(Path(tmp) / "run")
        argv = [sys.executable, "-m", "ycable", "sitl", "scenario4", "--epsilon", "1", "--no-plots",
                "--duration", repr(args.duration), "--out", out_dir, *args.extra]  # fmt: skip
        run = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 120.0
        plant_log = Path(out_dir) / "plant.stderr.log"
        while not (plant_log.is_file() and all(f"vehicle {v}: flight stack" in plant_log.read_text() for v in (1, 2))):
            if time.monotonic() > deadline or run.poll() is not None:
                raise SystemExit("the SITL did not start")
            time.sleep(0.1)
        time.sleep(args.settle)
        pids = _pids(out_dir)
        before = {role: _threads(pid) for role, pid in pids.items()}
        t0 = time.monotonic()
        time.sleep(args.window)
        after = {role: _threads(pid) for role, pid in pids.items()}
        window_s = time.monotonic() - t0
        output = run.communicate()[0]
    factor = float(re.search(r"\(([0-9.]+)x real time\)", output).group(1))  # type: ignore[union-attr]
    steps = window_s * factor * 250.0  # 250 Hz lockstep (gains.toml attitude_hz)
    print(f"scenario 4, {factor:.2f}x real time: about {steps:.0f} lockstep steps in the {window_s:.1f} s window")
    print(f"wall time per step: {1e6 * window_s / steps:.0f} us (two cores: {2e6 * window_s / steps:.0f} us of CPU)")
    total = 0.0
    for role, threads in after.items():
        rows = []
        for key, (ticks, vol, invol) in threads.items():
            t0_ticks, vol0, invol0 = before[role].get(key, (0, 0, 0))
            cpu_us = 1e6 * (ticks - t0_ticks) / CLK_TCK / steps
            if cpu_us > 0 or vol - vol0 > steps / 10:
                rows.append((key[1], cpu_us, (vol - vol0) / steps, (invol - invol0) / steps))
        proc_us = sum(r[1] for r in rows)
        total += proc_us
        print(f"{role}: {proc_us:.0f} us of CPU per step")
        for name, cpu_us, vol, invol in sorted(rows, key=lambda r: -r[1]):
            print(f"  {name:16s} {cpu_us:7.1f} us  {vol:5.2f} wake-ups  {invol:5.2f} preemptions per step")
    print(f"all three: {total:.0f} us of CPU per step")


if __name__ == "__main__":
    main()
