"""``ycable offboard`` flying scenario 1 on two real PX4 v1.16 SIH vehicles, measured against SIH's ground truth.

    YCABLE_PX4_DIR=/path/to/PX4-Autopilot python bench/px4_offboard_flight.py --frame mocap --home-east-m 1 --out DIR
    python bench/px4_offboard_flight.py --analyze DIR        # the figures again, without flying

What it does (about 2.5 min): starts PX4 instances K and K+1 (``--first-instance``, default 4, so that
the tests' instances 0.. stay free; ``tests/px4_sitl.py``), vehicle 2's SIH
home ``--home-east-m`` east of vehicle 1's, stock parameters except the frame's:

* ``--frame mocap``: the motion-capture setup of docs/px4.md (``ycable mocap-relay`` feeds each EKF2
  its SIH truth as external vision in one lab frame; ``configs/mocap.toml [px4]`` at boot);
  ``[frame] source = "mocap"``;
* ``--frame gps``: stock SIH (GPS); ``[frame] source = "gps"`` (EKF origins reconciled); with
  ``--frame-gate warn`` the controller flies even where its accuracy gate would refuse, and says so.

Then ``ycable offboard --takeoff --exit-at-end`` for both vehicles (PX4's own take-off to
``[mode] takeoff_height_m``, then the formation), and the analysis: the formation size the
controllers saw (LOCAL_POSITION_NED) and the true one (SIH truth, by arrival time) against L_d after
the first 10 s of the mission, the setpoints' saturation, the hand-back and the modes.
Writes DIR/summary.json and prints the table. The truth arrives over UDP on the same host: its
timing is good to a few ms, which at the speeds flown here is well under a millimetre.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")

from px4_sitl import OFFBOARD_PORT_BASE, SKIP_REASON, px4_dir, px4_sih, sih_homes  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from ground.geodesy import ned_from_geodetic  # noqa: E402
from ground.mocap_config import load_mocap  # noqa: E402
from ycable.launcher.children import free_ports  # noqa: E402
from ycable.offboard.recorder import PHASES, ROW, load_rows  # noqa: E402

ML = mavutil.mavlink
SKIP_S = 10.0  # mission seconds left out (the "after the first 10 s")
ENGAGED = [p.value for p in PHASES].index("engaged")
LD_COL = ROW + 11  # the stack row's last column: L_d
TRUTH_HZ = 100.0
OFFBOARD_TIMEOUT_S = 240.0  # wall-clock cap on `ycable offboard` (take-off + 80 s mission + hand-back)
CFG = load_mocap()


def say(*a: object) -> None:
    print(f"[{time.strftime('%H:%M:%S')}]", *a, flush=True)


def homes(east_m: float) -> list[tuple[float, float, float]]:
    """Vehicle 1 at the lab origin, vehicle 2 ``east_m`` east of it, as PX4's float32 SIH_LOC_* hold them."""
    return sih_homes(CFG.origin.lat_deg, CFG.origin.lon_deg, CFG.origin.alt_m, east_m)


class TruthListener(threading.Thread):
    """GPS mode: HIL_STATE_QUATERNION of both instances (19410+N), stamped with time.monotonic() on arrival."""

    def __init__(self, first: int) -> None:
        super().__init__(daemon=True)
        self.first = first
        self.conns = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{19410 + first + i}", source_system=255,
                                                 source_component=190) for i in (0, 1)]  # fmt: skip
        self.rows: list[list[tuple[float, ...]]] = [[], []]
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            got = False
            for i, c in enumerate(self.conns):
                while (m := c.recv_msg()) is not None:
                    got = True
                    if m.get_type() == "HIL_STATE_QUATERNION":
                        self.rows[i].append((time.monotonic(), m.lat, m.lon, m.alt))
                        if len(self.rows[i]) in (3, 30, 300):  # no ACK on this link: ask a few times
                            c.mav.command_long_send(self.first + i + 1, 1, ML.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    ML.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 1e6 / TRUTH_HZ,
                                                    0, 0, 0, 0, 0)  # fmt: skip
            if not got:
                time.sleep(0.002)

    def save(self, path: Path) -> None:
        lat, lon, alt = CFG.origin.lat_deg, CFG.origin.lon_deg, CFG.origin.alt_m
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["arrived_s", "instance", "truth_n_m", "truth_e_m", "truth_d_m"])
            for i, rows in enumerate(self.rows):
                for t, la, lo, al in rows:
                    n, e, d = ned_from_geodetic(la * 1e-7, lo * 1e-7, al * 1e-3, lat, lon, alt)
                    w.writerow([f"{t:.6f}", self.first + i, f"{n:.4f}", f"{e:.4f}", f"{d:.4f}"])
        for c in self.conns:
            c.close()


def offboard_config(out: Path, frame: str, gate: str) -> Path:
    """configs/offboard.toml with the frame source and gate of this flight, and SIH's MPC_THR_HOVER (0.5)."""
    text = (REPO / "configs" / "offboard.toml").read_text()
    text = re.sub(r'(?m)^source = "\w+"', f'source = "{frame}"', text, count=1)
    text = re.sub(r'(?m)^gate = "\w+"', f'gate = "{gate}"', text, count=1)
    text = re.sub(r'(?m)^hover_thrust = "model"', "hover_thrust = 0.5", text, count=1)
    path = out / "offboard.toml"
    path.write_text(text)
    return path


def fly(args: argparse.Namespace) -> None:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=False)
    k = args.first_instance
    run_dir, truth_csv = out / "run", out / "truth.csv"
    hs = homes(args.home_east_m)
    boot = [{"SIH_LOC_LAT0": h[0], "SIH_LOC_LON0": h[1], "SIH_LOC_H0": h[2]} for h in hs]
    if args.frame == "mocap":
        boot = [{**dict(CFG.px4_params), **b} for b in boot]
    for item in args.px4_param:  # NAME=VALUE, at boot on both
        name, value = item.split("=", 1)
        boot = [{**b, name: float(value)} for b in boot]
    meta: dict[str, Any] = {"argv": sys.argv, "frame": args.frame, "gate": args.frame_gate, "homes": hs,
                            "first_instance": k,
                            "home_east_m": ned_from_geodetic(*hs[1], *hs[0])[1]}  # fmt: skip
    relay = listener = None
    relay_log = (out / "mocap_relay.log").open("wb")
    if args.frame == "mocap":
        argv = [sys.executable, "-m", "ycable", "mocap-relay", "--instances", "2", "--first-instance", str(k),
                "--record", str(truth_csv)]  # fmt: skip
        relay = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=relay_log, start_new_session=True)
    else:
        listener = TruthListener(k)
        listener.start()
    try:
        with px4_sih(2, out / "px4", boot_params=boot, timeout_s=90.0, first=k) as px4:
            say("both PX4 SIH ready:", [round(h.ready_s, 1) for h in px4])
            for h in px4:
                meta[f"vehicle{h.sysid}_params"] = {n: h.read_param(n) for n in
                                                    ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_THR_HOVER")}  # fmt: skip
                h.mav.close()  # the controllers bind 14540+N
            ocfg = offboard_config(out, args.frame, args.frame_gate)
            config_args: list[str] = []
            if args.offboard_gains is not None:  # a variant of configs/offboard_gains.toml: a copy of configs/
                cfg_dir = out / "configs"
                shutil.copytree(REPO / "configs", cfg_dir)
                shutil.copyfile(args.offboard_gains, cfg_dir / "offboard_gains.toml")
                config_args = ["--config-dir", str(cfg_dir)]
            ports = ",".join(str(p) for p in free_ports(9))  # only the Zenoh ones are used: away from others'
            argv = [sys.executable, "-m", "ycable", "offboard", "--scenario", args.scenario, "--takeoff",
                    "--exit-at-end", "--offboard-config", str(ocfg), "--out", str(run_dir), "--ports", ports,
                    "--instance", "0", "--vehicle", f"udpin:127.0.0.1:{OFFBOARD_PORT_BASE + k}",
                    "--instance", "1", "--vehicle", f"udpin:127.0.0.1:{OFFBOARD_PORT_BASE + k + 1}",
                    "--sysid", str(k + 1), "--sysid", str(k + 2), *config_args]  # fmt: skip
            meta["offboard_argv"] = argv
            say("starting:", " ".join(argv[2:]))
            meta["mono_minus_wall_s"] = time.monotonic() - time.time()
            with (out / "offboard.log").open("wb") as lf:
                proc = subprocess.Popen(argv, cwd=REPO, stdout=lf, stderr=subprocess.STDOUT, start_new_session=True)
                try:
                    meta["rc"] = proc.wait(OFFBOARD_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    say("ycable offboard still running: SIGINT")
                    proc.send_signal(2)
                    meta["rc"] = proc.wait(30)
            say(f"ycable offboard exited with {meta['rc']}")
            time.sleep(3.0)  # the hold after the hand-back, in the truth record
    finally:
        if relay is not None:
            relay.terminate()
            relay.wait(10)
        if listener is not None:
            listener.stop.set()
            listener.join(2)
            listener.save(truth_csv)
        relay_log.close()
        (out / "flight.json").write_text(json.dumps(meta, indent=2, default=str))


# --- analysis ---------------------------------------------------------------------------------------
def read_truth(path: Path, first: int) -> list[np.ndarray]:
    """Per vehicle: rows (arrival time.monotonic(), truth north, east, down about the lab origin)."""
    rows: dict[int, list[list[float]]] = {0: [], 1: []}
    with path.open() as f:
        for r in csv.DictReader(f):
            ned = [float(r["truth_n_m"]), float(r["truth_e_m"]), float(r["truth_d_m"])]
            rows[int(r["instance"]) - first].append([float(r["arrived_s"]), *ned])
    return [np.array(rows[i]) for i in (0, 1)]


def read_tlog(path: Path, sysid: int) -> dict[str, Any]:
    """LOCAL_POSITION_NED (time_boot_ms, arrival wall time, x, y, z) and the PX4 mode changes."""
    m = mavutil.mavlink_connection(str(path), robust_parsing=True)
    lpos, modes = [], []
    while (msg := m.recv_match()) is not None:
        if msg.get_srcSystem() != sysid:
            continue
        kind, ts = msg.get_type(), getattr(msg, "_timestamp", math.nan)
        if kind == "LOCAL_POSITION_NED":
            lpos.append((msg.time_boot_ms * 1000, ts, msg.x, msg.y, msg.z))
        elif kind == "HEARTBEAT" and msg.autopilot == ML.MAV_AUTOPILOT_PX4:
            modes.append((ts, int(msg.custom_mode), bool(msg.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED)))
    m.close()
    return {"lpos": np.array(lpos), "modes": modes}


def used_positions(rows: np.ndarray, lpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The LOCAL_POSITION_NED each row used (by its time_boot) and when it arrived (wall time)."""
    us = np.round(rows[:, 0] * 1e6).astype(np.int64)
    lp = lpos[np.argsort(lpos[:, 0], kind="stable")]
    _, first = np.unique(lp[:, 0], return_index=True)
    lp = lp[first]
    j = np.clip(np.searchsorted(lp[:, 0], us), 0, len(lp) - 1)
    ok = lp[j, 0] == us
    return np.where(ok[:, None], lp[j, 2:5], np.nan), np.where(ok, lp[j, 1], np.nan)


def stats_of(e: np.ndarray) -> dict[str, float]:
    e = e[np.isfinite(e)]
    return {"max_abs_m": float(np.max(np.abs(e))), "mean_abs_m": float(np.mean(np.abs(e))),
            "rms_m": float(np.sqrt(np.mean(e**2))), "mean_m": float(np.mean(e))}  # fmt: skip


def analyze(out: Path) -> dict[str, Any]:
    meta = json.loads((out / "flight.json").read_text())
    run = out / "run"
    rows = [load_rows(run, 1), load_rows(run, 2)]
    stats = [json.loads((run / f"offboard{v}_stats.json").read_text()) for v in (1, 2)]
    k = int(meta["first_instance"])
    tl = [read_tlog(run / f"offboard{v}_vehicle.tlog", k + v) for v in (1, 2)]
    truth = read_truth(out / "truth.csv", k)
    r1, r2 = rows
    r2 = r2[np.clip(np.searchsorted(r2[:, 1], r1[:, 1]), 0, len(r2) - 1)]  # one process, one clock: align
    p1, w1 = used_positions(r1, tl[0]["lpos"])
    p2, w2 = used_positions(r2, tl[1]["lpos"])
    # the controllers' frame: each LOCAL_POSITION_NED shifted by its vehicle's offset into the formation frame
    # (gps: its EKF origin about vehicle 1's; mocap: zero), as flightstack.frame applied it
    offsets = [np.array((s.get("frame") or {}).get("latest", {}).get("offset_ned_m", [0.0, 0.0, 0.0])) for s in stats]
    p1, p2 = p1 + offsets[0], p2 + offsets[1]
    # controller clock -> monotonic: a tick runs after the position it used arrived (wall) + the clock offset
    wall_off = np.nanpercentile(np.concatenate([w1 - r1[:, 1], w2 - r2[:, 1]]), 99)
    mono = r1[:, 1] + wall_off + meta["mono_minus_wall_s"]
    mission, L_d = r1[:, 2], r1[:, LD_COL]
    both = (r1[:, 3] == ENGAGED) & (r2[:, 3] == ENGAGED)
    win = both & np.isfinite(mission) & (mission > SKIP_S)
    q = [np.column_stack([np.interp(mono, t[:, 0], t[:, k]) for k in (1, 2, 3)]) for t in truth]
    L_ctrl = np.linalg.norm(p1 - p2, axis=1)
    L_true = np.linalg.norm(q[0] - q[1], axis=1)
    res: dict[str, Any] = {
        "meta": meta,
        "frame_offsets_ned_m": [o.tolist() for o in offsets],
        "window_ticks": int(win.sum()),
        "window_mission_s": [float(np.nanmin(mission[win])), float(np.nanmax(mission[win]))],
    }
    res["L_ctrl_minus_Ld"] = stats_of((L_ctrl - L_d)[win])
    res["L_true_minus_Ld"] = stats_of((L_true - L_d)[win])
    res["L_ctrl_minus_L_true"] = stats_of((L_ctrl - L_true)[win])
    res["estimate_error_m"] = [stats_of(np.linalg.norm(p - qq, axis=1)[win]) for p, qq in ((p1, q[0]), (p2, q[1]))]
    res["vehicles"] = [{
        "setpoints": s["setpoints"],
        "tilt_limited_pct": 100.0 * s["tilt_limited"] / max(1, s["setpoints"]),
        "thrust_limited_pct": 100.0 * s["thrust_limited"] / max(1, s["setpoints"]),
        "phase": s["phase"], "handed_back_because": s["handed_back_because"],
        "hold_confirmed": s["hold_confirmed"], "final_mode": s["final_mode"],
        "frame_engaged_on": (s.get("frame") or {}).get("engaged_on"),
    } for s in stats]  # fmt: skip
    log = (out / "offboard.log").read_text(errors="replace").splitlines()
    res["velocity_trips"] = [ln for ln in log if "speed" in ln and "handing back" in ln]
    res["log_warnings"] = [ln for ln in log if re.search(r"WARNING|ERROR|refus|Traceback", ln)][:40]
    (out / "summary.json").write_text(json.dumps(res, indent=1, default=str))
    np.savez(out / "series.npz", mission=mission, L_d=L_d, L_ctrl=L_ctrl, L_true=L_true, win=win, p1=p1, p2=p2,
             q1=q[0], q2=q[1])  # fmt: skip
    return res


def report(res: dict[str, Any]) -> None:
    m = res["meta"]
    print(
        f"frame {m['frame']} (gate {m['gate']}), vehicle 2's home {m['home_east_m']:.3f} m east; window mission "
        f"{res['window_mission_s'][0]:.1f}-{res['window_mission_s'][1]:.1f} s ({res['window_ticks']} ticks)"
    )
    for key, label in (("L_ctrl_minus_Ld", "controller's L - L_d (LOCAL_POSITION_NED)"),
                       ("L_true_minus_Ld", "true L - L_d (SIH truth)"),
                       ("L_ctrl_minus_L_true", "controller's L - true L")):  # fmt: skip
        s = res[key]
        print(
            f"  {label:44s} max {100 * s['max_abs_m']:6.1f} cm, mean |.| {100 * s['mean_abs_m']:5.1f} cm, "
            f"rms {100 * s['rms_m']:5.1f} cm, mean {100 * s['mean_m']:+5.1f} cm"
        )
    for v, e in enumerate(res["estimate_error_m"]):
        print(
            f"  vehicle {v + 1} |estimate - truth|: max {100 * e['max_abs_m']:.1f} cm, "
            f"mean {100 * e['mean_abs_m']:.1f} cm"
        )
    for v, s in enumerate(res["vehicles"]):
        print(
            f"  vehicle {v + 1}: {s['setpoints']} setpoints, tilt-limited {s['tilt_limited_pct']:.1f} %, "
            f"thrust-limited {s['thrust_limited_pct']:.1f} %; {s['phase']} ({s['handed_back_because']}), "
            f"hold confirmed {s['hold_confirmed']}, final {s['final_mode']}"
        )
    print(f"  velocity trips: {len(res['velocity_trips'])}; frame offsets {res['frame_offsets_ned_m']}")
    for v, s in enumerate(res["vehicles"]):
        f = s["frame_engaged_on"] or {}
        if f:
            rel, h, vv = (
                100 * f.get(k, math.nan) for k in ("relative_error_m", "relative_error_h_m", "relative_error_v_m")
            )
            print(
                f"  vehicle {v + 1} engaged on the {f.get('source')} frame: gate {f.get('decision')}, relative error "
                f"bound {rel:.1f} cm (h {h:.1f}, v {vv:.1f}) vs limit {100 * f.get('threshold_m', math.nan):.1f} cm"
            )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="a new folder for this flight")
    ap.add_argument("--frame", choices=("mocap", "gps"), default="mocap")
    ap.add_argument("--frame-gate", choices=("enforce", "warn"), default="enforce")
    ap.add_argument("--home-east-m", type=float, default=0.0, help="vehicle 2's SIH home east of vehicle 1's")
    ap.add_argument("--scenario", default="scenario1")
    ap.add_argument("--offboard-gains", type=Path, default=None, help="fly this instead of configs/offboard_gains.toml")
    ap.add_argument(
        "--px4-param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a PX4 parameter set at boot on both instances (repeatable)",
    )
    ap.add_argument("--first-instance", type=int, default=4, help="PX4 instances K and K+1 (system ids K+1, K+2)")
    ap.add_argument("--analyze", type=Path, default=None, help="only analyse this earlier flight's folder")
    args = ap.parse_args()
    if args.analyze is not None:
        report(analyze(args.analyze))
        return 0
    if px4_dir() is None:
        print(SKIP_REASON, file=sys.stderr)
        return 2
    if args.out is None:
        ap.error("--out is required to fly")
    fly(args)
    report(analyze(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
