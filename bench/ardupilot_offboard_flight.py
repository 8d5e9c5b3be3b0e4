"""Fly ``ycable offboard --autopilot ardupilot`` on two real ArduCopter SITL instances (their own physics) and
print the figures against the simulator's truth.

    YCABLE_ARDUPILOT_DIR=/path/to/ardupilot .venv/bin/python bench/ardupilot_offboard_flight.py --out DIR \
        [--thrust-meaning climb_rate|thrust] [--duration S] [--disarm-at S | --mode-change-at S [--mode N]]

Two ``arducopter --model +`` instances, homes 1 m apart as scenario 1 places the vehicles, one shared frame
(SITL's simulated motion capture: ycable/launcher/ardupilot_reference.py), default parameters otherwise
(``GUID_OPTIONS`` 8 for the thrust meaning). One ``ycable offboard --takeoff --exit-at-end`` process flies
both: GUIDED take-off, GUIDED_NOGPS formation, BRAKE at the end. ``--disarm-at S``: a second ground station
on SERIAL1 force-disarms vehicle 1 S seconds into the mission (MAV_CMD_COMPONENT_ARM_DISARM, 21196), and the
figures say how many setpoints reached the disarmed vehicle. ``--mode-change-at S``: that ground station
switches vehicle 1 to mode N (default LAND, 9), as an autopilot-side failsafe does. Prints one JSON object;
writes it to ``DIR/figures.json``.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402

from flightstack.trajectory import Trajectory  # noqa: E402
from ground.config_file import CONFIG_DIR  # noqa: E402
from ground.runconfig import load_run_configs  # noqa: E402
from ycable.launcher import ardupilot_process as apx  # noqa: E402
from ycable.launcher import ardupilot_reference as ref  # noqa: E402
from ycable.launcher import ardupilot_truth as truth  # noqa: E402
from ycable.launcher.children import ycable_argv  # noqa: E402
from ycable.offboard.recorder import PHASES, load_rows  # noqa: E402

HOME1 = (-35.363261, 149.165230, 584.0)  # ArduPilot's CMAC field
FORCE_DISARM = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in flight
HOLD_WATCH_S = 8.0  # the hand-back hold is watched this long in the simulator's truth


def offboard_config(out: Path, meaning: str, hover: float | None) -> Path:
    """offboard.toml with the thrust meaning (and, for real thrust, the vehicle's own hover thrust)."""
    text = (CONFIG_DIR / "offboard.toml").read_text()
    text, n = re.subn(r'(?m)^thrust_meaning = "\w+"', f'thrust_meaning = "{meaning}"', text)
    assert n == 1
    if hover is not None:
        text, n = re.subn(r'(?m)^hover_thrust = "model"', f"hover_thrust = {hover:.4f}", text)
        assert n == 1
    path = out / "offboard.toml"
    path.write_text(text)
    return path


def wait_line(log: Path, pattern: str, proc: subprocess.Popen[bytes], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    rx = re.compile(pattern)
    while time.monotonic() < deadline and proc.poll() is None:
        if log.exists() and rx.search(log.read_text(errors="replace")):
            return True
        time.sleep(0.05)
    return False


def second_gcs_command(c: ref.ReferenceCopter, command: int, p1: float, p2: float) -> float:
    """A command from a second ground station on SERIAL1 (TCP 5762 + 10 N); the wall time it was sent."""
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{apx.SERIAL0_BASE + 2 + 10 * c.instance}", source_system=250)
    try:
        t = time.time()
        conn.mav.command_long_send(c.sysid, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0)
        print(f"command {command} to system {c.sysid}: {ack}", file=sys.stderr)
        return t
    finally:
        conn.close()


def setpoints_after_event(tlog: Path, sysid: int, mode: int | None) -> dict[str, float]:
    """From the controller's tlog of vehicle 1: the first HEARTBEAT that shows the event (disarmed in GUIDED_NOGPS,
    or, with ``mode``, that mode), and what we sent after it (setpoints, and commands: none is expected)."""
    mlog = mavutil.mavlink_connection(str(tlog), dialect="ardupilotmega")
    t_disarmed = None
    last_sp = None
    after = commands_after = 0
    while (m := mlog.recv_match()) is not None:
        t = getattr(m, "_timestamp", 0.0)
        kind = m.get_type()
        if kind == "HEARTBEAT" and m.get_srcSystem() == sysid and t_disarmed is None:
            armed = m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            if (mode is None and not armed and m.custom_mode == 20) or (mode is not None and m.custom_mode == mode):
                t_disarmed = t
        elif kind == "COMMAND_LONG" and t_disarmed is not None:
            commands_after += 1
        elif kind == "SET_ATTITUDE_TARGET":
            last_sp = t
            if t_disarmed is not None:
                after += 1
    return {"first_event_heartbeat_wall_s": t_disarmed or float("nan"), "setpoints_after_it": after,
            "commands_after_it": commands_after, "last_setpoint_wall_s": last_sp or float("nan")}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--thrust-meaning", choices=("climb_rate", "thrust"), default="climb_rate")
    ap.add_argument("--duration", type=float, default=None, help="mission seconds (default: scenario 1's 80)")
    ap.add_argument("--disarm-at", type=float, default=None, help="force-disarm vehicle 1 this far into the mission")
    ap.add_argument("--mode-change-at", type=float, default=None, help="switch vehicle 1 to --mode this far in")
    ap.add_argument("--mode", type=int, default=9, help="with --mode-change-at: the mode number (default LAND)")
    ap.add_argument("--first-instance", type=int, default=4)
    args = ap.parse_args()
    root = apx.ardupilot_dir()
    if root is None:
        print(f"set {apx.ARDUPILOT_DIR_ENV} to an ArduPilot checkout with an ArduCopter SITL build", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=False)
    cfgs = load_run_configs("scenario1", None, args.duration)
    sc = cfgs.scenario
    offsets = [(0.0, 0.0), (sc.pos2_ned_m[0] - sc.pos1_ned_m[0], sc.pos2_ned_m[1] - sc.pos1_ned_m[1])]
    homes = ref.homes_apart(HOME1, offsets)
    extra = {"GUID_OPTIONS": 8} if args.thrust_meaning == "thrust" else {}
    k = args.first_instance
    copters = ref.start_reference_copters(root, args.out, homes, k, [1, 2], params=extra)  # type: ignore[arg-type]
    figures: dict[str, object] = {"thrust_meaning": args.thrust_meaning, "homes": homes}
    try:
        hover = None
        if args.thrust_meaning == "thrust":  # the + frame's own hover thrust, as a user sets it for a real vehicle
            conn = apx.connect(k)
            hover = apx.read_param(conn, 1, "MOT_THST_HOVER")
            conn.close()
            figures["MOT_THST_HOVER"] = hover
        cfg = offboard_config(args.out, args.thrust_meaning, hover)
        argv = ycable_argv("offboard", "--instance", "0", "--instance", "1", "--vehicle", copters[0].url,
                           "--vehicle", copters[1].url, "--sysid", "1", "--sysid", "2", "--autopilot", "ardupilot",
                           "--takeoff", "--exit-at-end", "--scenario", "scenario1", "--offboard-config", str(cfg),
                           "--out", str(args.out))  # fmt: skip
        if args.duration is not None:
            argv += ["--duration", repr(args.duration)]
        log = args.out / "offboard.log"
        t0 = time.monotonic()
        with log.open("wb") as f:
            proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            event_at = args.disarm_at if args.disarm_at is not None else args.mode_change_at
            if event_at is not None and wait_line(log, "mission clock started", proc, 120.0):
                time.sleep(event_at)
                m = mavutil.mavlink
                if args.disarm_at is not None:
                    cmd = (m.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
                else:
                    cmd = (m.MAV_CMD_DO_SET_MODE, float(m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(args.mode))
                figures["event_sent_wall_s"] = second_gcs_command(copters[0], *cmd)
            code = proc.wait(timeout=(sc.duration_s + 180.0))
        finally:
            if proc.poll() is None:
                proc.kill()
        figures["offboard_exit_code"] = code
        figures["offboard_wall_s"] = time.monotonic() - t0
        time.sleep(HOLD_WATCH_S)  # the hold after the hand-back, in the simulator's log
    finally:
        ref.stop_reference_copters(copters)
    tracks = [truth.sim_track(ref.dataflash_logs(c)) for c in copters]
    res = truth.formation_truth(args.out, tracks, homes, Trajectory(sc.reference))  # type: ignore[arg-type]
    figures.update(res.figures)
    stats = [json.loads((args.out / f"offboard{i}_stats.json").read_text()) for i in (1, 2)]
    figures["handed_back_because"] = [s["handed_back_because"] for s in stats]
    figures["final_mode"] = [s["final_mode"] for s in stats]
    holds = []
    for i, tr in enumerate(tracks):
        rows = load_rows(args.out, i + 1)
        engaged = rows[rows[:, 3] == PHASES.index(truth.Phase.ENGAGED)]
        if len(engaged):
            holds.append(truth.hold_after(tr, float(engaged[-1, 0]), HOLD_WATCH_S - 1.0))
    figures["hold_after_hand_back"] = holds
    if args.disarm_at is not None or args.mode_change_at is not None:
        mode = None if args.disarm_at is not None else args.mode
        d = setpoints_after_event(args.out / "offboard1_vehicle.tlog", 1, mode)
        sent = float(figures.get("event_sent_wall_s", float("nan")))  # type: ignore[arg-type]
        d["event_to_heartbeat_s"] = d["first_event_heartbeat_wall_s"] - sent  # the autopilot's report
        d["event_to_last_setpoint_s"] = d["last_setpoint_wall_s"] - sent  # our control's end
        figures["event"] = d
    text = json.dumps(figures, indent=2, default=float)
    (args.out / "figures.json").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
