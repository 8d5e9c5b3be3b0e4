"""``ycable px4-position``: the baseline a PX4 (or ArduPilot) user tries first -- each vehicle flies its reference
with the autopilot's own position control, no cooperative controller.

One process for both vehicles (a ground-station script): it arms both, takes both off with the autopilot's
own take-off (MAV_CMD_NAV_TAKEOFF to ``[mode] takeoff_height_m`` above home; ArduCopter in GUIDED), anchors
the scenario's reference at vehicle 1's position (as ``ycable offboard`` does when it engages), switches
both to OFFBOARD (PX4; ArduCopter stays in GUIDED) and streams SET_POSITION_TARGET_LOCAL_NED at
``RATE_HZ``: vehicle 1 the reference (position, velocity, acceleration feed-forward, yaw), vehicle 2 the
reference plus the formation offset of (31)-(33) (``flightstack.laws.formation_offset``, 0 L sin psi,
-L cos psi). Each target is in its vehicle's own local frame: vehicle 2's is shifted by where its EKF
origin lies in vehicle 1's (from both GPS_GLOBAL_ORIGIN; zero when they are one, as under motion capture).
After the mission both are handed back to a hold that needs no pilot: PX4's AUTO.LOITER, ArduCopter's BRAKE
(its LOITER follows the throttle stick, and without one it descends).

It leaves the same records as ``ycable offboard`` (``offboard<N>_rows.npy`` in the recorder's layout,
with NaN where there is no attitude setpoint or UDE, ``offboard<N>_stats.json``, one .tlog per vehicle),
so the launcher builds the same run table from them.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil

from flightstack import laws
from flightstack.offboard_supervisor import MISSION_COMPLETE, Phase
from flightstack.trajectory import mission_trajectory
from ground.config_file import ConfigError
from ground.geodesy import ned_from_geodetic
from ground.offboard_config import load_offboard
from ground.runconfig import load_run_configs
from mavlink_bridge import autopilot as ap
from mavlink_bridge.modes import COPTER_BRAKE, COPTER_GUIDED
from mavlink_bridge.tlog import TlogWriter
from ycable.offboard.recorder import PHASES, ROW, WIDTH, rows_path, stats_path
from ycable.process import install_stop_handlers

log = logging.getLogger("px4-position")
RATE_HZ = 50.0  # setpoint stream (PX4 needs > 2 Hz in OFFBOARD)
PRE_STREAM_S = 1.0  # setpoints before the switch to OFFBOARD (PX4 refuses the switch without a stream)
TAKEOFF_TIMEOUT_S = 60.0
TYPE_MASK_POS_VEL_ACC_YAW = 0b0000_1000_0000_0000  # use x y z, vx vy vz, ax ay az, yaw; ignore yaw rate
M = mavutil.mavlink


def build_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--vehicle", action="append", required=True, help="MAVLink URL of vehicle 1, then vehicle 2")
    p.add_argument("--sysid", action="append", type=int, required=True, help="system id of vehicle 1, then 2")
    p.add_argument("--scenario", required=True, help="vehicle 1's reference (a scenario name or TOML path)")
    p.add_argument("--out", type=Path, required=True, help="folder for the tlogs, rows and stats")
    p.add_argument("--config-dir", type=Path, default=None)
    p.add_argument("--duration", type=float, default=None, help="mission duration (default: the scenario's)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    return p


class Vehicle:
    """One vehicle's link: its latest local position and HEARTBEAT state, our commands."""

    def __init__(self, index: int, url: str, sysid: int, tlog: Path, autopilot: int) -> None:
        self.index, self.sysid, self.autopilot = index, sysid, autopilot
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=M.MAV_COMP_ID_MISSIONPLANNER)
        self.conn.mav.robust_parsing = True
        self.tlog = TlogWriter(tlog)
        self.lpos: Any = None
        self.alt_amsl_m = math.nan
        self.armed = False
        self.custom_mode = 0
        self.origin: tuple[float, float, float] | None = None  # GPS_GLOBAL_ORIGIN: lat, lon deg, alt m
        self.rows: list[np.ndarray] = []

    def drain(self) -> None:
        while (m := self.conn.recv_msg()) is not None:
            if m.get_type() == "BAD_DATA" or m.get_srcSystem() != self.sysid:
                continue
            self.tlog.write(int(time.time() * 1e6), m.get_msgbuf())
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.lpos = m
            elif kind == "GLOBAL_POSITION_INT":
                self.alt_amsl_m = m.alt / 1000.0
            elif kind == "GPS_GLOBAL_ORIGIN":
                self.origin = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            elif kind == "HEARTBEAT" and m.autopilot == self.autopilot:
                self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.custom_mode = m.custom_mode
            elif kind == "STATUSTEXT":
                log.info("vehicle %d says: %s", self.index + 1, m.text)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)

    def position_target(self, t_boot_ms: int, pva: np.ndarray, yaw: float) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            t_boot_ms, self.sysid, 1, M.MAV_FRAME_LOCAL_NED, TYPE_MASK_POS_VEL_ACC_YAW,
            *map(float, pva[0]), *map(float, pva[1]), *map(float, pva[2]), float(yaw), 0.0,
        )  # fmt: skip

    def close(self) -> None:
        self.conn.close()
        self.tlog.close()


def _wait(vs: list[Vehicle], what: str, ok: Any, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(ok(v) for v in vs):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout_s:g} s")
        for v in vs:
            v.drain()
        time.sleep(0.01)


def fly(args: argparse.Namespace) -> dict[str, Any]:
    cfgs = load_run_configs(args.scenario, args.config_dir, args.duration)
    ocfg = load_offboard((args.config_dir / "offboard.toml") if args.config_dir else None)
    dialect = ap.Dialect(args.autopilot, hold_mode=COPTER_BRAKE)
    args.out.mkdir(parents=True, exist_ok=True)
    vs = [Vehicle(i, u, s, args.out / f"offboard{i + 1}_vehicle.tlog", dialect.autopilot_id) for i, (u, s) in
          enumerate(zip(args.vehicle, args.sysid, strict=True))]  # fmt: skip
    stats: dict[str, Any] = {"handed_back_because": None, "setpoints": [0, 0]}
    try:
        for v in vs:  # the position and altitude at 50 Hz, the EKF origin once
            for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                v.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / RATE_HZ)
            v.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
        _wait(vs, "a local position and altitude", lambda v: v.lpos is not None and math.isfinite(v.alt_amsl_m), 30)
        if args.autopilot == "ardupilot":  # ArduCopter arms and takes off in GUIDED (and flies the targets there)
            for v in vs:
                v.command(M.MAV_CMD_DO_SET_MODE, *dialect.guided_params())
            _wait(vs, "GUIDED", lambda v: v.custom_mode == COPTER_GUIDED, 10)
        for v in vs:
            v.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        _wait(vs, "armed", lambda v: v.armed, 10)
        for v in vs:
            v.command(M.MAV_CMD_NAV_TAKEOFF, *dialect.takeoff_params(v.alt_amsl_m, ocfg.takeoff_height_m))
        z0 = [v.lpos.z for v in vs]
        tol = ocfg.takeoff_tolerance_m
        _wait(vs, "at take-off height", lambda v: v.lpos.z <= z0[v.index] - ocfg.takeoff_height_m + tol
              and abs(v.lpos.vz) < 0.2, TAKEOFF_TIMEOUT_S)  # fmt: skip
        log.info("both at take-off height: anchoring the reference at vehicle 1, streaming position targets")
        stats["mission"] = _mission(vs, cfgs, dialect, stats)
        stats["handed_back_because"] = MISSION_COMPLETE
    finally:
        for v in vs:
            v.command(M.MAV_CMD_DO_SET_MODE, *dialect.hold_params())
        for v in vs:
            _save(args.out, v, stats)
            v.close()
    return stats


def origin_offset_ned_m(vs: list[Vehicle]) -> np.ndarray:
    """Where vehicle 2's EKF origin lies in vehicle 1's local frame (zero without both origins: one frame)."""
    a, b = vs[0].origin, vs[1].origin
    if a is None or b is None:
        return np.zeros(3)
    return np.array(ned_from_geodetic(*b, *a))


def _mission(vs: list[Vehicle], cfgs: Any, dialect: ap.Dialect, stats: dict[str, Any]) -> dict[str, float]:
    traj = mission_trajectory(cfgs.scenario, cfgs.vehicle)
    ref0 = traj.sample(0.0).copy()
    p1 = vs[0].lpos
    shift = np.array([p1.x, p1.y, p1.z]) - ref0[0:3, 0]  # the reference rows: x, y, z, yaw, L
    frame2 = origin_offset_ned_m(vs)
    log.info("vehicle 2's EKF origin in vehicle 1's frame: %s m", np.round(frame2, 3).tolist())
    offset = np.zeros((3, 4))
    pva = np.zeros((3, 3))
    period = 1.0 / RATE_HZ
    duration = cfgs.scenario.duration_s
    t_switch = time.monotonic() + PRE_STREAM_S
    t_start: float | None = None
    next_tick = time.monotonic()
    while True:
        now = time.monotonic()
        if t_start is None and now >= t_switch:
            if dialect.name == "px4":  # ArduCopter flies position targets in GUIDED, where it already is
                for v in vs:
                    v.command(M.MAV_CMD_DO_SET_MODE, *dialect.offboard_params())
            t_start = now
        mission_s = 0.0 if t_start is None else now - t_start
        if mission_s > duration:
            return {"flown_s": mission_s}
        ref = traj.sample(mission_s)
        laws.formation_offset(ref[4, 0], ref[4, 1], ref[4, 2], ref[3, 0], ref[3, 1], ref[3, 2], offset)
        for v in vs:
            v.drain()
            pva[:] = ref[0:3].T  # rows: position, velocity, acceleration (NED)
            pva[0] += shift
            if v.index == 1:
                pva += offset[:, 1:4]  # laws' xi order: psi, x, y, z
                pva[0] -= frame2  # into vehicle 2's own local frame
            t_boot_ms = int(v.lpos.time_boot_ms) if v.lpos is not None else 0
            v.position_target(t_boot_ms, pva, float(ref[3, 0]))
            stats["setpoints"][v.index] += 1
            row = np.full(WIDTH, np.nan)
            engaged = t_start is not None
            row[:4] = (t_boot_ms / 1000.0, now, mission_s if engaged else 0.0,
                       PHASES.index(Phase.ENGAGED if engaged else Phase.STREAMING))  # fmt: skip
            row[ROW + 7 : ROW + 11] = (ref[3, 0], *pva[0])
            row[ROW + 11] = ref[4, 0]
            v.rows.append(row)
        next_tick += period
        time.sleep(max(0.0, next_tick - time.monotonic()))


def _save(out: Path, v: Vehicle, stats: dict[str, Any]) -> None:
    rows = np.array(v.rows) if v.rows else np.zeros((0, WIDTH))
    np.save(rows_path(out, v.index + 1), rows)
    mine = {"handed_back_because": stats["handed_back_because"], "setpoints": stats["setpoints"][v.index],
            "fallback_setpoints": 0, "tilt_limited": 0, "thrust_limited": 0, "telemetry": {},
            "max_tick_late_wall_s": None, "controller": "px4-position",
            "peer_packets_missing": 0, "nan_rejects": 0,
            "limit_ticks": {}}  # no peer link, no law: nothing to miss, reject or limit  # fmt: skip
    stats_path(out, v.index + 1).write_text(json.dumps(mine, indent=2))


def run(args: argparse.Namespace) -> int:
    install_stop_handlers()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s.%(msecs)03d px4-position %(levelname)s %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)  # fmt: skip
    if len(args.vehicle) != 2 or len(args.sysid) != 2:
        print("error: give --vehicle and --sysid twice (vehicle 1, then vehicle 2)", file=sys.stderr)
        return 2
    try:
        stats = fly(args)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TimeoutError as exc:
        log.error("%s", exc)
        return 3
    except KeyboardInterrupt:
        return 130
    log.info("done: %s", stats["handed_back_because"])
    return 0
