"""Real PX4 v1.16's attitude response to MAVLink SET_ATTITUDE_TARGET in OFFBOARD, at stock parameters.

Usage: .venv/bin/python bench/px4_attitude_response.py [--out DIR] [--altitude-m 5]
       .venv/bin/python bench/px4_attitude_response.py --analyze DIR/px4_attitude_response.npz
Flies one PX4 SIH instance (tests/px4_sitl.py; the PX4 checkout named by YCABLE_PX4_DIR) and prints
what a simulated stand-in (sim_plant/px4_vehicle.py) is to be fitted to: per step the delay, rise
time, overshoot, settling time and steady-state error; per sinusoid the gain and phase lag of the
measured roll against the commanded; a delay + second-order model fitted to the steps; the PX4
parameters that shape the response, read back from the instance.

The flight: ATTITUDE, ATTITUDE_QUATERNION, ATTITUDE_TARGET and LOCAL_POSITION_NED requested at
250 Hz (MAV_CMD_SET_MESSAGE_INTERVAL; the rates PX4 delivers are measured and printed), arm,
MAV_CMD_NAV_TAKEOFF to ``--altitude-m``, a few seconds of AUTO.LOITER hover, whose mean
ATTITUDE_TARGET.thrust (the thrust PX4's own position loop holds the hover with, i.e. its hover thrust
estimate) is the hover thrust used below; then SET_ATTITUDE_TARGET at 100 Hz (type_mask 7: body rates
ignored, quaternion + thrust) for 1.5 s and DO_SET_MODE OFFBOARD (main 6). In OFFBOARD, blocks of:
roll steps 0 -> +A -> 0 -> -A -> 0 (A = 5, 10 deg, each held 1 s), the same in pitch, and roll
sinusoids of 4 deg at 0.5, 1, 2, 4 Hz. Before each block a slow PD loop on position (tilt <= 8 deg)
brings the vehicle back over its start and then holds it level for 1.5 s, so every block starts level
and at rest. The thrust is ``hover (1 + a_z / g) / (cos roll cos pitch)`` with a gentle PD altitude
hold in ``a_z`` (1 /s^2, 1.5 /s: it touches only the thrust, never the attitude). Yaw is held at its
value on entering OFFBOARD. Drifting more than 10 m from the start, descending below 1 m or leaving
OFFBOARD ends the blocks; the vehicle is then handed to AUTO.LOITER (main 4, sub 3) and landed.

Time base: the measured samples carry PX4's ``time_boot_ms``, our setpoints only our send time
(``time.monotonic``). SIH runs in lockstep: PX4's clock is simulation time, moving in 4 ms steps,
paced to wall time but not locked to it (here it runs about 1 % slow and stalls now and then, so one
offset or one straight line is off by tens of ms). So each setpoint is put on PX4's clock by its own
echo: in OFFBOARD PX4 publishes every SET_ATTITUDE_TARGET as its attitude setpoint, stamped with the
instant its MAVLink receiver took it in, and streams that back as ATTITUDE_TARGET, whose
``time_boot_ms`` is that stamp. Echoes are matched to sends by content (quaternion and thrust as
float32; the altitude hold makes the thrust of nearly every setpoint unique), nearest to where
TIMESYNC puts the send; the few setpoints without an echo take the offset (PX4 time - send time) of
their matched neighbours. TIMESYNC, sent at 10 Hz all flight (PX4 answers ``tc1`` = its clock when it
handled it), maps send times independently (running median of ``tc1 - (send + receive) / 2`` over
the exchanges with the shortest round trips); its disagreement with the echoes is printed as the
check. On loopback PX4 takes a setpoint in about half a TIMESYNC round trip after we send it (~0.35
ms, printed), so "from the send" and "from PX4's receipt" are the same to well under one 4 ms step.
The same lockstep makes PX4's clock ~1 % slower than ours, so a sine sent at f is fitted (and
printed) at its frequency in PX4 time, f * (host span / PX4 span) of its block.
Ground truth (SIH's HIL_STATE_QUATERNION on 19410+N, requested at 250 Hz) has no timestamp; it is
recorded with its arrival time only, to compare the estimate's noise, error and lag with the truth.
Every figure above is of the estimate (ATTITUDE), what an offboard controller sees and PX4 controls.

Everything recorded is saved to ``--out``/px4_attitude_response.npz (setpoint send times and values,
ATTITUDE with time_boot_ms, ATTITUDE_QUATERNION, ATTITUDE_TARGET, LOCAL_POSITION_NED, TIMESYNC pairs,
the blocks, the parameters), so ``--analyze`` redoes every figure and the fit without flying.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")  # PX4 speaks MAVLink 2; mavutil picks the wire version on import

from px4_sitl import GCS_COMPID, GCS_SYSID, PX4_DIR_ENV, SKIP_REASON, Px4Instance, px4_dir, px4_sih  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from ground.kinematics import euler_from_quat, quat_from_euler  # noqa: E402
from mavlink_bridge.modes import (  # noqa: E402
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_CUSTOM_MODE_HOLD,
    PX4_CUSTOM_MODE_OFFBOARD,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    px4_mode_name,
)
from ycable.tools.attitude_response import (  # noqa: E402  (the analysis, shared with the stand-in's bench)
    PRE_STEP_S,
    SETPOINT_HZ,
    STEP_HOLD_S,
    Block,
    StepFigures,
    fit_model,
    flight_plan,
    fmt,
    sine_fit,
    step_figures,
)

NPZ_NAME = "px4_attitude_response.npz"
G_M_S2 = 9.80665
ML = mavutil.mavlink

# --- what we ask of PX4 --------------------------------------------------------------------------------
STREAM_HZ = 250.0
STREAMS = {"ATTITUDE": ML.MAVLINK_MSG_ID_ATTITUDE, "ATTITUDE_QUATERNION": ML.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
           "ATTITUDE_TARGET": ML.MAVLINK_MSG_ID_ATTITUDE_TARGET,
           "LOCAL_POSITION_NED": ML.MAVLINK_MSG_ID_LOCAL_POSITION_NED}  # fmt: skip
TRUTH_PORT_BASE = 19410  # SIH ground truth: PX4 sends HIL_STATE_QUATERNION from 19450+N to 19410+N
TYPE_MASK = 7  # SET_ATTITUDE_TARGET: body roll/pitch/yaw rates ignored; quaternion and thrust used
PRE_OFFBOARD_S = 1.5  # setpoints streamed this long (PX4: > 1 s) before asking for OFFBOARD
TIMESYNC_HZ = 10.0
HEARTBEAT_HZ = 1.0
PARAMS = ["MC_ROLL_P", "MC_PITCH_P", "MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_K",
          "MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D", "MC_PITCHRATE_K", "MC_ROLLRATE_MAX",
          "MPC_THR_HOVER", "MPC_TILTMAX_AIR", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"]  # fmt: skip
EXTRA_PARAMS = ["MC_ROLLRATE_FF", "MC_PITCHRATE_MAX", "IMU_GYRO_CUTOFF", "IMU_DGYRO_CUTOFF", "IMU_GYRO_RATEMAX",
                "MPC_USE_HTE", "SIH_MASS", "SIH_IXX", "SIH_IYY", "SIH_T_MAX", "SIH_T_TAU", "SIH_L_ROLL"]  # fmt: skip

# --- the flight ----------------------------------------------------------------------------------------
HOVER_MEASURE_S = 5.0  # AUTO.LOITER hover over which ATTITUDE_TARGET.thrust is averaged
HOVER_MAX_SPEED_M_S = 0.5  # "hovering": in AUTO.LOITER, near the takeoff height and slower than this
RECENTER_S, LEVEL_S = 5.0, 1.5  # before each block: PD back over the start, then level
RECENTER_KP, RECENTER_KD, RECENTER_TILT_DEG = 0.8, 1.6, 8.0  # 1/s^2, 1/s
ALT_KP, ALT_KD = 1.0, 1.5  # 1/s^2, 1/s: the altitude hold in the thrust
THRUST_MIN, THRUST_MAX = 0.15, 0.85
MAX_DRIFT_M, MIN_HEIGHT_M = 10.0, 1.0

# --- the analysis --------------------------------------------------------------------------------------
OFFSET_WINDOW_S = 0.5  # TIMESYNC offset: running median over +-this
ECHO_WINDOW_S = 0.15  # an echo is looked for within this of where TIMESYNC puts the send


# ================================================================================================
# flying
# ================================================================================================
class Abort(Exception):
    """The vehicle left the box or OFFBOARD: stop the blocks, hand it back."""


@dataclass
class Recorder:
    """Every sample of the flight, in lists; ``arrays()`` for the .npz."""

    sp: list[tuple[float, ...]] = field(default_factory=list)  # t_host, roll, pitch, yaw, thrust, q0..q3, block
    att: list[tuple[float, ...]] = field(default_factory=list)  # t_boot_ms, roll, pitch, yaw, p, q, r, t_host
    attq: list[tuple[float, ...]] = field(default_factory=list)  # t_boot_ms, q0..q3, t_host
    atgt: list[tuple[float, ...]] = field(default_factory=list)  # t_boot_ms, q0..q3, thrust, t_host
    lpos: list[tuple[float, ...]] = field(default_factory=list)  # t_boot_ms, x, y, z, vx, vy, vz, t_host
    ts: list[tuple[float, ...]] = field(default_factory=list)  # t_host_send, t_host_recv, px4_ns
    hb: list[tuple[float, ...]] = field(default_factory=list)  # t_host, custom_mode, armed
    truth: list[tuple[float, ...]] = field(default_factory=list)  # t_host, roll, pitch, yaw (SIH ground truth)

    def arrays(self) -> dict[str, np.ndarray]:
        widths = {"sp": 10, "att": 8, "attq": 6, "atgt": 7, "lpos": 8, "ts": 3, "hb": 3, "truth": 4}
        return {k: np.array(getattr(self, k), dtype=float).reshape(-1, w) for k, w in widths.items()}


class Flight:
    """Our side of the offboard link: one loop that drains PX4, records, and streams setpoints at 100 Hz."""

    def __init__(self, h: Px4Instance) -> None:
        self.h, self.mav = h, h.mav
        self.truth = mavutil.mavlink_connection(f"udpin:127.0.0.1:{TRUTH_PORT_BASE + h.instance}",
                                                source_system=GCS_SYSID, source_component=GCS_COMPID)  # fmt: skip
        self.rec = Recorder()
        self.t_start_s = time.monotonic()
        self.custom_mode, self.armed = 0, False
        self.pos_ned_m, self.vel_ned_m_s = np.zeros(3), np.zeros(3)
        self.euler_rad = np.zeros(3)
        self.acks: dict[int, int] = {}
        self.texts: list[str] = []
        self.setpoint: Callable[[float], tuple[float, float]] | None = None  # t_host -> roll, pitch [rad]
        self.block_index = -1
        self.hover_thrust = 0.5
        self.yaw_sp_rad = 0.0
        self.z_sp_m = 0.0
        self.guard = False  # abort checks on (in OFFBOARD)
        self.start_ned_m = np.zeros(3)
        self._ts_sent: dict[int, float] = {}
        self._next_tick = self._next_ts = self._next_hb = 0.0
        self._atgt_thrust: list[float] = []

    # --- in ---------------------------------------------------------------------------------------
    def pump(self) -> None:
        for _ in range(500):
            m = self.truth.recv_msg()
            if m is None:
                break
            if m.get_type() == "HIL_STATE_QUATERNION":
                self.rec.truth.append((time.monotonic(), *euler_from_quat(*m.attitude_quaternion)))
        for _ in range(2000):
            m = self.mav.recv_msg()
            if m is None:
                return
            if m.get_srcSystem() != self.h.sysid:
                continue
            now, kind = time.monotonic(), m.get_type()
            if kind == "ATTITUDE":
                self.rec.att.append((m.time_boot_ms, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed,
                                     now))  # fmt: skip
                self.euler_rad[:] = m.roll, m.pitch, m.yaw
            elif kind == "ATTITUDE_QUATERNION":
                self.rec.attq.append((m.time_boot_ms, m.q1, m.q2, m.q3, m.q4, now))
            elif kind == "ATTITUDE_TARGET":
                self.rec.atgt.append((m.time_boot_ms, *m.q, m.thrust, now))
                self._atgt_thrust.append(m.thrust)
            elif kind == "LOCAL_POSITION_NED":
                self.rec.lpos.append((m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy, m.vz, now))
                self.pos_ned_m[:] = m.x, m.y, m.z
                self.vel_ned_m_s[:] = m.vx, m.vy, m.vz
            elif kind == "TIMESYNC":
                sent = self._ts_sent.pop(m.ts1, None)
                if m.tc1 != 0 and sent is not None:
                    self.rec.ts.append((sent, now, float(m.tc1)))
            elif kind == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.custom_mode = m.custom_mode
                self.armed = bool(m.base_mode & ML.MAV_MODE_FLAG_SAFETY_ARMED)
                self.rec.hb.append((now, m.custom_mode, self.armed))
            elif kind == "COMMAND_ACK":
                self.acks[m.command] = m.result
            elif kind == "STATUSTEXT":
                text = m.text.rstrip("\x00")
                self.texts.append(text)
                print(f"    PX4 [{m.severity}] {text}")

    # --- out --------------------------------------------------------------------------------------
    def _tick(self, now: float) -> None:
        if self.setpoint is None:
            return
        roll, pitch = self.setpoint(now)
        ez, vz = self.pos_ned_m[2] - self.z_sp_m, self.vel_ned_m_s[2]  # NED: positive ez = too low
        a_up = ALT_KP * ez + ALT_KD * vz
        thrust = self.hover_thrust * (1.0 + a_up / G_M_S2) / (math.cos(roll) * math.cos(pitch))
        thrust = min(THRUST_MAX, max(THRUST_MIN, thrust))
        q = quat_from_euler(roll, pitch, self.yaw_sp_rad)
        t_send = time.monotonic()
        self.mav.mav.set_attitude_target_send(int(1e3 * (t_send - self.t_start_s)) & 0xFFFFFFFF, self.h.sysid, 1,
                                              TYPE_MASK, q, 0.0, 0.0, 0.0, thrust)  # fmt: skip
        self.rec.sp.append((t_send, roll, pitch, self.yaw_sp_rad, thrust, *q, self.block_index))

    def _check(self) -> None:
        if not self.guard:
            return
        drift = float(np.hypot(*(self.pos_ned_m[:2] - self.start_ned_m[:2])))
        if drift > MAX_DRIFT_M:
            raise Abort(f"drifted {drift:.1f} m from the start")
        if -self.pos_ned_m[2] < MIN_HEIGHT_M:
            raise Abort(f"height {-self.pos_ned_m[2]:.2f} m")
        if self.custom_mode != PX4_CUSTOM_MODE_OFFBOARD:
            raise Abort(f"PX4 left OFFBOARD for {px4_mode_name(self.custom_mode)}")

    def run(self, duration_s: float, until: Callable[[], bool] | None = None) -> bool:
        """Loop for ``duration_s`` (or until ``until()``): drain, stream due setpoints, TIMESYNC, HEARTBEAT."""
        end = time.monotonic() + duration_s
        dt = 1.0 / SETPOINT_HZ
        while (now := time.monotonic()) < end:
            self.pump()
            self._check()
            if until is not None and until():
                return True
            if now >= self._next_tick:
                self._tick(now)
                self._next_tick = max(self._next_tick + dt, now - 2 * dt)  # no burst after a stall
            if now >= self._next_ts:
                ns = time.monotonic_ns()
                self._ts_sent[ns] = ns * 1e-9
                self.mav.mav.timesync_send(0, ns)
                self._next_ts = now + 1.0 / TIMESYNC_HZ
                if len(self._ts_sent) > 100:  # unanswered ones
                    self._ts_sent = dict(list(self._ts_sent.items())[-20:])
            if now >= self._next_hb:
                self.mav.mav.heartbeat_send(ML.MAV_TYPE_GCS, ML.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                self._next_hb = now + 1.0 / HEARTBEAT_HZ
            time.sleep(max(0.0, min(self._next_tick - time.monotonic(), 0.0005)))
        return until is None

    def command(self, cmd: int, *params: float, timeout_s: float = 5.0) -> int:
        """COMMAND_LONG (resent each second) and the result of its COMMAND_ACK."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.acks.pop(cmd, None)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.mav.mav.command_long_send(self.h.sysid, 1, cmd, 0, *p)
            if self.run(1.0, lambda: cmd in self.acks):
                return self.acks[cmd]
        raise TimeoutError(f"no COMMAND_ACK for command {cmd}")

    def set_mode(self, main: int, sub: int = 0) -> int:
        return self.command(ML.MAV_CMD_DO_SET_MODE, ML.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def mean_recent_target_thrust(self) -> tuple[float, float]:
        x = np.array(self._atgt_thrust)
        return float(x.mean()), float(x.std())


def measure_rates(f: Flight, window_s: float = 3.0) -> dict[str, tuple[float, float]]:
    """Per stream: (rate in PX4 time from time_boot_ms, rate of arrival in host time) over ``window_s``."""
    n0 = {k: len(getattr(f.rec, k)) for k in ("att", "attq", "atgt", "lpos")}
    f.run(window_s)
    out = {}
    for name, key in zip(STREAMS, ("att", "attq", "atgt", "lpos"), strict=True):
        rows = np.array(getattr(f.rec, key)[n0[key] :])
        if len(rows) < 2:
            out[name] = (0.0, 0.0)
            continue
        span_px4 = (rows[-1, 0] - rows[0, 0]) * 1e-3
        out[name] = ((len(rows) - 1) / span_px4 if span_px4 > 0 else math.nan, (len(rows) - 1) / window_s)
    return out


def recenter_pd(f: Flight) -> Callable[[float], tuple[float, float]]:
    """Roll and pitch of a slow PD loop on horizontal position back to the start (tilt-limited)."""

    def sp(_t: float) -> tuple[float, float]:
        a_ne = -RECENTER_KP * (f.pos_ned_m[:2] - f.start_ned_m[:2]) - RECENTER_KD * f.vel_ned_m_s[:2]
        c, s = math.cos(f.yaw_sp_rad), math.sin(f.yaw_sp_rad)
        a_fwd, a_right = c * a_ne[0] + s * a_ne[1], -s * a_ne[0] + c * a_ne[1]
        lim = math.radians(RECENTER_TILT_DEG)
        pitch = min(lim, max(-lim, -math.atan2(a_fwd, G_M_S2)))
        roll = min(lim, max(-lim, math.atan2(a_right, G_M_S2)))
        return roll, pitch

    return sp


def fly(h: Px4Instance, altitude_m: float) -> tuple[Recorder, dict[str, Any]]:
    """The whole flight; returns the recording and what was learnt on the way (rates, hover, params)."""
    f = Flight(h)
    try:
        return _fly(f, h, altitude_m)
    finally:
        f.truth.close()


def _fly(f: Flight, h: Px4Instance, altitude_m: float) -> tuple[Recorder, dict[str, Any]]:
    meta: dict[str, Any] = {}
    params = {}
    for name in PARAMS + EXTRA_PARAMS:
        try:
            params[name] = h.read_param(name)
        except TimeoutError:
            params[name] = math.nan
    meta["params"] = params
    for name, msg_id in STREAMS.items():
        res = f.command(ML.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / STREAM_HZ)
        print(f"  SET_MESSAGE_INTERVAL {name} {STREAM_HZ:g} Hz: result {res}")
    truth_id = ML.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
    for _ in range(3):  # the ground-truth link: no ACK awaited (it is PX4's display link for SIH)
        f.truth.mav.command_long_send(h.sysid, 1, ML.MAV_CMD_SET_MESSAGE_INTERVAL, 0, truth_id, 1e6 / STREAM_HZ,
                                      0, 0, 0, 0, 0)  # fmt: skip
        f.run(0.2)
    meta["rates_ground"] = measure_rates(f)

    # --- arm, take off, hover in AUTO.LOITER ---
    f.run(1.0)
    home_z = float(f.pos_ned_m[2])
    gpi = h.mav.messages.get("GLOBAL_POSITION_INT")
    amsl_m = (gpi.alt - gpi.relative_alt) * 1e-3 + altitude_m if gpi is not None else math.nan
    res = f.command(ML.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    print(f"  arm: result {res}")
    if res != ML.MAV_RESULT_ACCEPTED:
        raise RuntimeError(f"arming refused ({res}): {f.texts[-3:]}")
    res = f.command(ML.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, amsl_m)
    print(f"  takeoff to {altitude_m:g} m ({amsl_m:.1f} m AMSL): result {res}")
    t_to = time.monotonic()

    def hovering() -> bool:  # PX4's hold wanders at 0.2-0.5 m/s in SIH (GPS-aided EKF): a loose test
        return (f.custom_mode == PX4_CUSTOM_MODE_HOLD and home_z - f.pos_ned_m[2] > altitude_m - 0.5
                and float(np.linalg.norm(f.vel_ned_m_s)) < HOVER_MAX_SPEED_M_S)  # fmt: skip

    if not f.run(45.0, hovering):
        raise RuntimeError(
            f"no steady hover after takeoff: mode {px4_mode_name(f.custom_mode)}, z {f.pos_ned_m[2]:.2f}"
        )
    print(f"  hovering at {home_z - f.pos_ned_m[2]:.2f} m in {px4_mode_name(f.custom_mode)}, "
          f"{time.monotonic() - t_to:.1f} s after the takeoff command")  # fmt: skip
    f.run(2.0)
    f._atgt_thrust.clear()
    f.run(HOVER_MEASURE_S)
    hover, hover_sd = f.mean_recent_target_thrust()
    meta["hover_thrust"], meta["hover_thrust_sd"] = hover, hover_sd
    meta["rates_air"] = measure_rates(f)
    print(f"  hover thrust (mean ATTITUDE_TARGET.thrust in AUTO.LOITER, {HOVER_MEASURE_S:g} s): {hover:.4f} "
          f"(sd {hover_sd:.4f}); MPC_THR_HOVER {params['MPC_THR_HOVER']:.4f}")  # fmt: skip

    # --- OFFBOARD ---
    f.hover_thrust = hover
    f.yaw_sp_rad = float(f.euler_rad[2])
    f.z_sp_m = float(f.pos_ned_m[2])
    f.start_ned_m = f.pos_ned_m.copy()
    f.setpoint = lambda _t: (0.0, 0.0)
    f.run(PRE_OFFBOARD_S)
    res = f.set_mode(PX4_MAIN_MODE_OFFBOARD)
    print(f"  DO_SET_MODE OFFBOARD: result {res}")
    if not f.run(3.0, lambda: f.custom_mode == PX4_CUSTOM_MODE_OFFBOARD):
        raise RuntimeError(f"PX4 did not enter OFFBOARD: {px4_mode_name(f.custom_mode)}; {f.texts[-3:]}")
    f.guard = True
    blocks = flight_plan()
    meta["aborted"] = ""
    try:
        for i, b in enumerate(blocks):
            f.block_index = -1
            f.setpoint = recenter_pd(f)
            f.run(RECENTER_S)
            f.setpoint = lambda _t: (0.0, 0.0)
            f.run(LEVEL_S)
            f.block_index = i
            b.t0_host_s = time.monotonic()
            running = [True]

            def sp(t: float, b: Block = b, running: list[bool] = running) -> tuple[float, float]:
                a_deg, running[0] = b.angle_deg(t - b.t0_host_s)
                a = math.radians(a_deg)
                return (a, 0.0) if b.axis == "roll" else (0.0, a)

            f.setpoint = sp
            f.run(60.0, lambda running=running: not running[0])
            b.t1_host_s = time.monotonic()
            off = np.hypot(*(f.pos_ned_m[:2] - f.start_ned_m[:2]))
            print(f"  {b.name}: done, {off:.1f} m from the start, height {home_z - f.pos_ned_m[2]:.2f} m")
            f.block_index = -1
            f.setpoint = lambda _t: (0.0, 0.0)
            f.run(0.5)
    except Abort as exc:
        meta["aborted"] = str(exc)
        print(f"  ABORT: {exc}")
    f.guard = False
    meta["blocks"] = blocks

    # --- hand back, land ---
    res = f.set_mode(PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_MODE_LOITER)
    f.run(2.0, lambda: f.custom_mode == PX4_CUSTOM_MODE_HOLD)
    f.setpoint = None
    print(f"  DO_SET_MODE AUTO.LOITER: result {res}; mode {px4_mode_name(f.custom_mode)}")
    res = f.command(ML.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
    landed = f.run(30.0, lambda: not f.armed)
    print(f"  land: result {res}; {'landed and disarmed' if landed else 'still armed after 30 s'}")
    return f.rec, meta


# ================================================================================================
# analysis
# ================================================================================================
def save(path: Path, rec: Recorder, meta: dict[str, Any]) -> None:
    blocks: list[Block] = meta["blocks"]
    names = list(meta["params"])
    rates = meta["rates_ground"], meta["rates_air"]
    np.savez_compressed(
        path, **rec.arrays(),
        block_name=np.array([b.name for b in blocks]), block_kind=np.array([b.kind for b in blocks]),
        block_axis=np.array([b.axis for b in blocks]), block_amp_deg=np.array([b.amplitude_deg for b in blocks]),
        block_freq_hz=np.array([b.freq_hz for b in blocks]),
        block_t_host=np.array([[b.t0_host_s, b.t1_host_s] for b in blocks]),
        param_name=np.array(names), param_value=np.array([meta["params"][n] for n in names]),
        stream_name=np.array(list(STREAMS)), stream_requested_hz=np.full(len(STREAMS), STREAM_HZ),
        stream_rates=np.array([[r[n] for n in STREAMS] for r in rates]),  # [ground|air, stream, px4|host]
        hover_thrust=np.array([meta["hover_thrust"], meta["hover_thrust_sd"]]),
        aborted=np.array(meta["aborted"]),
    )  # fmt: skip


def clock_map(ts: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """host monotonic s -> PX4 boot s, from the TIMESYNC exchanges with short round trips.

    Per exchange the offset is ``tc1 - (send + receive) / 2``; only round trips within the best
    half are kept; the offset is smoothed by a running median over +-``OFFSET_WINDOW_S`` and
    interpolated linearly (held at the ends).
    """
    send, recv, px4_s = ts[:, 0], ts[:, 1], ts[:, 2] * 1e-9
    rtt = recv - send
    keep = rtt <= np.quantile(rtt, 0.5)
    mid, off = 0.5 * (send + recv)[keep], (px4_s - 0.5 * (send + recv))[keep]
    smooth = np.array([np.median(off[np.abs(mid - t) <= OFFSET_WINDOW_S]) for t in mid])
    return lambda t_host: np.asarray(t_host) + np.interp(t_host, mid, smooth)


def clock_report(ts: np.ndarray) -> str:
    send, recv, px4_s = ts[:, 0], ts[:, 1], ts[:, 2] * 1e-9
    rtt = recv - send
    keep = rtt <= np.quantile(rtt, 0.5)
    mid, off = 0.5 * (send + recv)[keep], (px4_s - 0.5 * (send + recv))[keep]
    slope = np.polyfit(mid - mid[0], px4_s[keep] - px4_s[keep][0], 1)[0]
    lin = np.polyval(np.polyfit(mid, off, 1), mid)
    return (f"{len(ts)} TIMESYNC exchanges, round trip median {1e3 * np.median(rtt):.2f} ms (max "
            f"{1e3 * rtt.max():.1f}); PX4 clock / host clock {slope:.5f}; offset about a straight line: "
            f"rms {1e3 * np.sqrt(np.mean((off - lin) ** 2)):.2f} ms, "
            f"max {1e3 * np.abs(off - lin).max():.2f} ms")  # fmt: skip


def echo_times(d: dict[str, np.ndarray], t_ts: np.ndarray) -> np.ndarray:
    """Per setpoint: PX4's receipt, the ``time_boot_ms`` of its ATTITUDE_TARGET echo [s]; NaN if none.

    The echo of a setpoint has the same quaternion and thrust (float32); of the echoes with that
    content, the one nearest ``t_ts`` (where TIMESYNC puts the send), within ``ECHO_WINDOW_S``.
    """
    sp, at = d["sp"], d["atgt"]
    out = np.full(len(sp), np.nan)
    by_key: dict[bytes, list[float]] = {}
    for t_ms, *key in np.column_stack([at[:, 0], at[:, 1:6]]):
        by_key.setdefault(np.array(key, dtype=np.float32).tobytes(), []).append(t_ms * 1e-3)
    keys = np.column_stack([sp[:, 5:9], sp[:, 4]]).astype(np.float32)
    for i in range(len(sp)):
        cands = by_key.get(keys[i].tobytes())
        if cands:
            c = np.asarray(cands)
            j = int(np.argmin(np.abs(c - t_ts[i])))
            if abs(c[j] - t_ts[i]) <= ECHO_WINDOW_S:
                out[i] = c[j]
    return out


def setpoint_times(d: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Setpoint times on PX4's clock [s]: (by echo, gaps filled from neighbours' offsets; echo only; TIMESYNC)."""
    host = d["sp"][:, 0]
    t_ts = clock_map(d["ts"])(host)
    t_echo = echo_times(d, t_ts)
    ok = np.isfinite(t_echo)
    if ok.sum() < 2:
        return t_ts, t_echo, t_ts
    t = np.where(ok, t_echo, host + np.interp(host, host[ok], (t_echo - host)[ok]))
    outside = (host < host[ok][0]) | (host > host[ok][-1])  # before OFFBOARD nothing is echoed
    return np.where(outside, t_ts, t), t_echo, t_ts


def analyze(path: Path) -> None:
    d = dict(np.load(path, allow_pickle=False))
    print(f"\n=== PX4 attitude response ({path}) ===")
    params = dict(zip(d["param_name"].tolist(), d["param_value"].tolist(), strict=True))
    print("PX4 parameters read back:")
    for names in (PARAMS, EXTRA_PARAMS):
        print("  " + "  ".join(f"{n} {params.get(n, math.nan):g}" for n in names))
    print(f"streams requested at {d['stream_requested_hz'][0]:g} Hz: delivered [Hz, by time_boot_ms / by arrival]")
    for i, name in enumerate(d["stream_name"].tolist()):
        g, a = d["stream_rates"][0, i], d["stream_rates"][1, i]
        print(f"  {name:20s} on the ground {g[0]:6.1f} / {g[1]:6.1f}   hovering {a[0]:6.1f} / {a[1]:6.1f}")
    att_t = d["att"][:, 0] * 1e-3
    dt_att = np.diff(np.unique(att_t))
    print(f"  ATTITUDE sample spacing (whole flight): median {1e3 * np.median(dt_att):.1f} ms, "
          f"95 % {1e3 * np.quantile(dt_att, 0.95):.1f} ms, max {1e3 * dt_att.max():.1f} ms")  # fmt: skip
    print(f"hover thrust: {d['hover_thrust'][0]:.4f} (sd {d['hover_thrust'][1]:.4f}; mean ATTITUDE_TARGET.thrust "
          f"in AUTO.LOITER), MPC_THR_HOVER {params.get('MPC_THR_HOVER', math.nan):g}")  # fmt: skip
    if str(d["aborted"]):
        print(f"ABORTED: {d['aborted']}")

    print("time base: " + clock_report(d["ts"]))
    sp = d["sp"]
    t_sp, t_echo, t_ts = setpoint_times(d)
    sp_dt = np.diff(sp[:, 0])
    print(f"setpoints: {len(sp)} sent, interval median {1e3 * np.median(sp_dt):.1f} ms, max {1e3 * sp_dt.max():.1f}")
    offb = np.isfinite(t_echo)
    in_blocks = sp[:, 9] >= 0
    chk = (t_echo - t_ts)[offb]
    print(f"setpoints echoed (ATTITUDE_TARGET in OFFBOARD): {offb.sum()} of {len(sp)}, in the blocks "
          f"{(offb & in_blocks).sum()} of {in_blocks.sum()}; PX4 receipt - TIMESYNC-mapped send: median "
          f"{1e3 * np.median(chk):.1f} ms, 5-95 % {1e3 * np.quantile(chk, 0.05):.1f} .. "
          f"{1e3 * np.quantile(chk, 0.95):.1f} ms (the check; 4 ms = one lockstep step)")  # fmt: skip
    rtt = d["ts"][:, 1] - d["ts"][:, 0]
    print(f"  send -> PX4 receipt on loopback: about half a TIMESYNC round trip, {0.5e3 * np.median(rtt):.2f} ms")
    at_in = (d["atgt"][:, 0] * 1e-3 >= t_sp[offb][0]) & (d["atgt"][:, 0] * 1e-3 <= t_sp[offb][-1])
    span = t_sp[offb][-1] - t_sp[offb][0]
    print(f"  ATTITUDE_TARGET in OFFBOARD: {at_in.sum() / span:.1f} Hz (one per setpoint received)")
    lvl = in_blocks & (np.abs(sp[:, 1]) < 1e-9) & (np.abs(sp[:, 2]) < 1e-9)
    print(f"  OFFBOARD level thrust x cos(tilt) (the altitude hold's hover): "
          f"{np.mean(sp[in_blocks, 4] * np.cos(sp[in_blocks, 1]) * np.cos(sp[in_blocks, 2])):.4f} "
          f"(level setpoints only {np.mean(sp[lvl, 4]):.4f})")  # fmt: skip
    att = {"roll": d["att"][:, 1], "pitch": d["att"][:, 2]}
    cmd = {"roll": sp[:, 1], "pitch": sp[:, 2]}

    steps: list[StepFigures] = []
    fit_segments: dict[str, list[tuple[np.ndarray, ...]]] = {"roll": [], "pitch": []}
    sines = []
    quiet: list[tuple[float, float]] = []  # host-time windows of level flight in the step blocks
    busy: list[tuple[float, float]] = []  # host-time spans of the step blocks
    for i, (kind, axis) in enumerate(zip(d["block_kind"].tolist(), d["block_axis"].tolist(), strict=True)):
        idx = np.nonzero(sp[:, 9] == i)[0]
        if len(idx) < 10:
            continue
        t_b, u_b = t_sp[idx], cmd[axis][idx]
        t_end_block = t_b[-1] + 1.0 / SETPOINT_HZ
        win = (att_t >= t_b[0] - PRE_STEP_S) & (att_t <= t_end_block + 0.5)
        t_m, y_m = att_t[win], att[axis][win]
        if kind == "step":
            change = np.nonzero(np.abs(np.diff(u_b)) > 1e-6)[0] + 1
            bounds = [*change.tolist(), len(u_b)]
            for k, j in enumerate(change):
                t_next = t_b[bounds[k + 1]] if bounds[k + 1] < len(u_b) else t_end_block + 0.5
                steps.append(step_figures(axis, t_b[j], u_b[j - 1], u_b[j], t_next, t_m, y_m))
            # the fit sees the block from level to level, with the commanded level before the block
            t_cmd = np.concatenate([[t_b[0] - 10.0], t_b])
            u_cmd = np.concatenate([[u_b[0]], u_b])
            fit_segments[axis].append((t_cmd, u_cmd, t_m, y_m))
            h0 = sp[idx[0], 0]
            quiet.append((h0 + 0.2, h0 + STEP_HOLD_S))
            busy.append((h0, sp[idx[-1], 0] + 0.5))
        else:
            # PX4's clock runs ~1 % slow: the sine sent at f_host is f_host * (host span / PX4 span) in PX4 time
            f_hz = float(d["block_freq_hz"][i]) * (sp[idx[-1], 0] - sp[idx[0], 0]) / (t_b[-1] - t_b[0])
            t_a = t_b[0] + 1.0 / f_hz  # skip the first cycle
            sel_c = t_b >= t_a
            sel_m = (t_m >= t_a) & (t_m <= t_b[-1])
            pc, pm = sine_fit(t_b[sel_c], u_b[sel_c], f_hz), sine_fit(t_m[sel_m], y_m[sel_m], f_hz)
            sines.append((f_hz, math.degrees(abs(pc)), pm / pc))

    print("\nsteps (measured ATTITUDE vs commanded; t = 0: PX4's receipt of the first new setpoint)")
    print("  axis    from     to  delay5%ms  rise10-90ms  overshoot%  settle2%ms  settle5%ms  ss_err_deg")
    for s in steps:
        print(f"  {s.axis:5s} {s.from_deg:6.1f} {s.to_deg:6.1f} {fmt(s.delay_s, 1e3, 10)} {fmt(s.rise_s, 1e3, 12)} "
              f"{fmt(s.overshoot_pct, 1, 11)} {fmt(s.settle_s, 1e3, 11, 0)} {fmt(s.settle5_s, 1e3, 11, 0)} "
              f"{fmt(s.ss_error_deg, 1, 11, 3)}")  # fmt: skip
    print(
        "  (overshoot: peak over the final value; settling: within 2 % / 5 % of the step around the final value, "
        "n/a = not within the 1 s hold; final value and ss_err: mean of the last 30 % of the hold)"
    )
    for axis in ("roll", "pitch"):
        sel = [s for s in steps if s.axis == axis]
        if sel:
            med = {k: np.nanmedian([getattr(s, k) for s in sel])
                   for k in ("delay_s", "rise_s", "overshoot_pct", "settle5_s")}  # fmt: skip
            print(f"  {axis} median: delay {1e3 * med['delay_s']:.1f} ms, rise {1e3 * med['rise_s']:.1f} ms, "
                  f"overshoot {med['overshoot_pct']:.1f} %, settling (5 %) {1e3 * med['settle5_s']:.0f} ms, "
                  f"|ss error| {np.mean([abs(s.ss_error_deg) for s in sel]):.3f} deg")  # fmt: skip

    fits = {axis: fit_model(axis, segs) for axis, segs in fit_segments.items() if segs}
    print("\nmodel: angle = wn^2 / (s^2 + 2 zeta wn s + wn^2) exp(-s tau) angle_cmd, least squares on the step blocks")
    for m in fits.values():
        print(f"  {m.axis:5s}: tau {1e3 * m.delay_s:.1f} ms, wn {m.wn_rad_s:.2f} rad/s "
              f"({m.wn_rad_s / (2 * math.pi):.2f} Hz), zeta {m.zeta:.3f}; "
              f"rms error {m.rms_deg:.3f} deg over {m.n_samples} samples")  # fmt: skip

    if sines:
        print("\nroll sinusoids (measured vs commanded, first cycle skipped; f in PX4 time; model: the roll fit above)")
        print("  f_Hz   amp_deg  gain_dB  phase_lag_deg  lag_ms   model_gain_dB  model_lag_deg")
        m = fits.get("roll")
        for f_hz, amp, h in sines:
            lag_deg = (-math.degrees(np.angle(h))) % 360.0
            mg, ml = math.nan, math.nan
            if m is not None:
                mr = m.response(f_hz)
                mg, ml = 20 * math.log10(abs(mr)), (-math.degrees(np.angle(mr))) % 360.0
            print(f"  {f_hz:5.3f} {amp:7.2f} {20 * math.log10(abs(h)):8.2f} {lag_deg:14.1f} "
                  f"{1e3 * lag_deg / 360 / f_hz:7.1f} {mg:14.2f} {ml:14.1f}")  # fmt: skip
    truth_report(d, quiet, busy)


def truth_report(d: dict[str, np.ndarray], quiet: list[tuple[float, float]], busy: list[tuple[float, float]]) -> None:
    """The estimate (ATTITUDE) against SIH's ground truth, both on their arrival times: noise, error and lag.

    The lag is the shift that best aligns the two angular rates (derivatives), which the estimate's
    slowly varying tilt error does not bias.
    """
    tr, at = d.get("truth", np.zeros((0, 4))), d["att"]
    if len(tr) < 100 or not busy:
        print("\nground truth: not received")
        return
    print(f"\nground truth (SIH HIL_STATE_QUATERNION, arrival times only): {1 / np.median(np.diff(tr[:, 0])):.0f} Hz")
    sd_est, sd_tru = [], []
    for h0, h1 in quiet:
        e = (at[:, 7] >= h0) & (at[:, 7] < h1)
        g = (tr[:, 0] >= h0) & (tr[:, 0] < h1)
        if e.sum() > 10 and g.sum() > 10:
            sd_est.append(np.degrees(at[e, 1:3].std(axis=0)))
            sd_tru.append(np.degrees(tr[g, 1:3].std(axis=0)))
    if sd_est:
        se, st = np.mean(sd_est, axis=0), np.mean(sd_tru, axis=0)
        print(f"  level hold, sd about the mean [deg]: estimate roll {se[0]:.3f} pitch {se[1]:.3f}; "
              f"truth roll {st[0]:.3f} pitch {st[1]:.3f}")  # fmt: skip
    h0, h1 = busy[0][0], max(b[1] for b in busy)
    grid = np.arange(h0, h1, 0.01)
    for col, name in ((1, "roll"), (2, "pitch")):
        err = np.degrees(np.interp(grid, at[:, 7], at[:, col]) - np.interp(grid, tr[:, 0], tr[:, col]))
        print(f"  estimate - truth, {name}, first to last step block: mean {err.mean():+.2f} sd {err.std():.2f} "
              f"max |.| {np.abs(err).max():.2f} deg")  # fmt: skip
    lags = []
    shifts = np.arange(-20, 21)
    for b0, b1 in busy:
        grid = np.arange(b0, b1, 0.001)
        for col in (1, 2):
            de = np.gradient(np.interp(grid, at[:, 7], at[:, col]))
            dg = np.gradient(np.interp(grid, tr[:, 0], tr[:, col]))
            if np.ptp(np.interp(grid, tr[:, 0], tr[:, col])) > math.radians(2):
                lags.append(
                    int(shifts[np.argmin([np.mean((de[20:-20] - np.roll(dg, k)[20:-20]) ** 2) for k in shifts])])
                )
    if lags:
        print(f"  estimate lags the truth by {np.median(lags):.0f} ms (rates aligned on arrival times; per block "
              f"{min(lags)} .. {max(lags)} ms)")  # fmt: skip


# ================================================================================================
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="folder for the .npz and PX4's files (default: a temp dir)")
    ap.add_argument("--altitude-m", type=float, default=5.0)
    ap.add_argument("--analyze", type=Path, default=None, help="redo the figures from a saved .npz; no flight")
    args = ap.parse_args()
    if args.analyze is not None:
        analyze(args.analyze)
        return
    if not os.environ.get(PX4_DIR_ENV):
        sys.exit(SKIP_REASON)
    root = px4_dir()
    if root is None:
        sys.exit(f"no PX4 SITL build at {os.environ[PX4_DIR_ENV]} (need build/px4_sitl_default/bin/px4)")
    print(f"PX4: {root}")
    out = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="px4_attitude_"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"output folder: {out}")
    with px4_sih(1, out / "px4") as (h,):
        print(f"  PX4 instance 0 (sys {h.sysid}, pid {h.pid}) ready {h.ready_s:.1f} s after start")
        rec, meta = fly(h, args.altitude_m)
    path = out / NPZ_NAME
    save(path, rec, meta)
    print(f"saved {path}")
    analyze(path)


if __name__ == "__main__":
    main()
