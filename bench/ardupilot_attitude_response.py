"""Real ArduCopter's attitude response to SET_ATTITUDE_TARGET in GUIDED_NOGPS, beside the stand-in's.

    YCABLE_ARDUPILOT_DIR=/path/to/ardupilot .venv/bin/python bench/ardupilot_attitude_response.py [--out DIR]

One reference ArduCopter (``arducopter --model +``, ArduPilot's SITL copter defaults: its ATC_ANG_* / ATC_RAT_* /
ATC_INPUT_TC are the firmware's defaults, as the stand-in's are: sim_plant/ardupilot_attitude_control.py) takes
off in GUIDED to 10 m, switches to GUIDED_NOGPS and flies the pattern of ``ycable.tools.attitude_response``
(roll and pitch steps 0 -> +A -> 0 -> -A -> 0 of 5 and 10 deg held 1 s each, roll sinusoids of 4 deg at 0.5, 1,
2 Hz), 1.5 s level between blocks, thrust 0.5 (ArduCopter's climb-rate meaning: hold the altitude), setpoints
at 100 Hz; then BRAKE. ATTITUDE is asked for at 200 Hz. Time base: ATTITUDE's ``time_boot_ms`` against the
wall time it arrived at; the offset with the least latency (their minimum difference; loopback) maps each
setpoint's send time onto ArduCopter's clock. The same analysis as for PX4 (step delay to 5 %, rise 10-90 %,
overshoot, settling to 5 %, the sinusoids' gain and lag, a delay + second-order fit to the steps) is printed
for both, the stand-in's flown in process on our airframe (``response_of("ardupilot")``).

The two airframes differ (SITL's ``+`` frame against Table 2's vehicle); with ATC_INPUT_TC's input shaping
and the stock rate loop the response is mostly the controller's, which is what this compares.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402

from ycable.launcher import ardupilot_process as apx  # noqa: E402
from ycable.launcher import ardupilot_reference as ref  # noqa: E402
from ycable.tools.attitude_response import (  # noqa: E402
    LEVEL_S,
    SINE_CYCLES,
    Block,
    fit_model,
    flight_plan,
    response_of,
    sine_fit,
    step_figures,
)

M = mavutil.mavlink
HOME = (-35.363261, 149.165230, 584.0)
SINES_HZ = (0.5, 1.0, 2.0)  # 4 Hz: the response (~0.5 deg) is in the hover's wander
SETPOINT_PERIOD_S = 0.01
TAKEOFF_M = 10.0


def quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr, cp, sp, cy, sy = (math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2),
                              math.cos(yaw / 2), math.sin(yaw / 2))  # fmt: skip
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)  # fmt: skip


class Recorder:
    """Every ATTITUDE (boot s, roll, pitch) with its wall arrival time; our setpoints with their send time."""

    def __init__(self, conn: object, sysid: int) -> None:
        self.conn, self.sysid = conn, sysid
        self.att: list[tuple[float, float, float, float]] = []  # wall, boot, roll, pitch
        self.sp: list[tuple[float, float, float]] = []  # wall, roll, pitch

    def drain(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:  # type: ignore[attr-defined]
            if m.get_type() == "ATTITUDE" and m.get_srcSystem() == self.sysid:
                self.att.append((time.time(), m.time_boot_ms * 1e-3, m.roll, m.pitch))

    def send(self, roll: float, pitch: float, yaw: float) -> None:
        self.conn.mav.set_attitude_target_send(0, self.sysid, 1, 7, quat(roll, pitch, yaw), 0, 0, 0, 0.5)  # type: ignore[attr-defined]
        self.sp.append((time.time(), roll, pitch))


def fly(rec: Recorder, blocks: list[Block], yaw: float) -> list[tuple[str, float, float]]:
    """Each block after LEVEL_S of level flight; returns (name, wall start, wall end) of each pattern."""
    spans = []
    for b in blocks:
        t_level = time.time()
        while time.time() - t_level < LEVEL_S:
            rec.send(0.0, 0.0, yaw)
            rec.drain()
            time.sleep(SETPOINT_PERIOD_S)
        t0 = time.time()
        k = 0
        while True:
            angle, running = b.angle_deg(k * SETPOINT_PERIOD_S)
            if not running:
                break
            a = math.radians(angle)
            rec.send(a if b.axis == "roll" else 0.0, a if b.axis == "pitch" else 0.0, yaw)
            rec.drain()
            k += 1
            delay = t0 + k * SETPOINT_PERIOD_S - time.time()
            if delay > 0:
                time.sleep(delay)
        spans.append((b.name, t0, time.time()))
    return spans


def analyse(rec: Recorder, blocks: list[Block], spans: list[tuple[str, float, float]]) -> dict[str, object]:
    att = np.array(rec.att)
    sp = np.array(rec.sp)
    offset = float(np.min(att[:, 0] - att[:, 1]))  # wall - boot at the least latency
    t_m, roll_m, pitch_m = att[:, 1], att[:, 2], att[:, 3]
    t_sp = sp[:, 0] - offset
    steps, sines, segs = [], [], {"roll": [], "pitch": []}
    for b, (_name, w0, w1) in zip(blocks, spans, strict=True):
        y_all = roll_m if b.axis == "roll" else pitch_m
        u_all = sp[:, 1] if b.axis == "roll" else sp[:, 2]
        b0, b1 = w0 - offset, w1 - offset
        ks = (t_sp >= b0 - 0.5) & (t_sp <= b1)
        km = (t_m >= b0 - 0.5) & (t_m <= b1 + 0.3)
        t, u, tm, y = t_sp[ks] - b0, u_all[ks], t_m[km] - b0, y_all[km]
        if b.kind == "step":
            segs[b.axis].append((t, u, tm, y))
            change = np.nonzero(np.abs(np.diff(u)) > 1e-9)[0] + 1
            ends = [*[float(t[c]) for c in change[1:]], float(tm[-1])]
            for c, t_end in zip(change, ends, strict=True):
                steps.append(step_figures(b.axis, float(t[c]), float(u[c - 1]), float(u[c]), t_end, tm, y))
        else:
            f = b.freq_hz
            sel_m = (tm >= 1.0 / f) & (tm <= SINE_CYCLES[f] / f)
            sel_u = (t >= 1.0 / f) & (t <= SINE_CYCLES[f] / f)
            h = sine_fit(tm[sel_m], y[sel_m], f) / sine_fit(t[sel_u], u[sel_u], f)
            sines.append((f, 20 * math.log10(abs(h)), (-math.degrees(float(np.angle(h)))) % 360.0))
    fits = {ax: fit_model(ax, segs[ax]) for ax in ("roll", "pitch")}
    rate_hz = (len(att) - 1) / (att[-1, 1] - att[0, 1])
    return {"steps": steps, "sines": sines, "fits": fits, "attitude_rate_hz": rate_hz}


def median(steps: list, axis: str, name: str) -> float:
    return float(np.nanmedian([getattr(s, name) for s in steps if s.axis == axis]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs") / time.strftime("ardupilot-attitude-%Y%m%d-%H%M%S"))
    ap.add_argument("--instance", type=int, default=12)
    args = ap.parse_args()
    root = apx.ardupilot_dir()
    if root is None:
        print(f"set {apx.ARDUPILOT_DIR_ENV} to an ArduPilot checkout with an ArduCopter SITL build", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    blocks = [b for b in flight_plan() if b.kind == "step" or b.freq_hz in SINES_HZ]
    copters = ref.start_reference_copters(root, args.out, [HOME], args.instance, [1], frame="gps")
    try:
        conn = apx.connect(args.instance)
        rec = Recorder(conn, 1)
        apx.command(conn, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, float(M.MAVLINK_MSG_ID_ATTITUDE), 5000.0)
        assert apx.command(conn, 1, M.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == M.MAV_RESULT_ACCEPTED  # GUIDED
        assert apx.command(conn, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == M.MAV_RESULT_ACCEPTED
        assert apx.command(conn, 1, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, TAKEOFF_M) == M.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline:
            p = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if p is not None and p.z < -(TAKEOFF_M - 0.3):
                break
        time.sleep(3.0)
        yaw = conn.recv_match(type="ATTITUDE", blocking=True, timeout=2.0).yaw
        assert apx.command(conn, 1, M.MAV_CMD_DO_SET_MODE, 1.0, 20.0) == M.MAV_RESULT_ACCEPTED  # GUIDED_NOGPS
        spans = fly(rec, blocks, yaw)
        apx.command(conn, 1, M.MAV_CMD_DO_SET_MODE, 1.0, 17.0)  # BRAKE
        names = ("ATC_INPUT_TC", "ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_RAT_RLL_P", "ATC_RAT_RLL_I", "ATC_RAT_RLL_D")
        params = {n: apx.read_param(conn, 1, n) for n in names}
        conn.close()
    finally:
        ref.stop_reference_copters(copters)
    real = analyse(rec, blocks, spans)
    np.savez(args.out / "ardupilot_attitude_response.npz", att=np.array(rec.att), sp=np.array(rec.sp))
    flown: dict[str, tuple[np.ndarray, ...]] = {}
    standin = response_of("ardupilot", SINES_HZ, flown=flown)
    sfits = {ax: fit_model(ax, [(t, u, t, y) for n, (t, u, y) in flown.items() if n.startswith(f"{ax} steps")])
             for ax in ("roll", "pitch")}  # fmt: skip
    out: dict[str, object] = {"params": params, "attitude_rate_hz": real["attitude_rate_hz"]}
    print(f"real ArduCopter (SITL +, stock ATC: {params}) vs the stand-in; ATTITUDE at "
          f"{real['attitude_rate_hz']:.0f} Hz")  # fmt: skip
    for axis in ("roll", "pitch"):
        row = {}
        for name, scale in (("delay_s", 1e3), ("rise_s", 1e3), ("overshoot_pct", 1.0), ("settle5_s", 1e3)):
            r = median(real["steps"], axis, name) * scale  # type: ignore[arg-type]
            row[name] = (r, standin.median(axis, name) * scale)
        print(f"  {axis:5s} " + ", ".join(f"{n} {r:.1f} (stand-in {s:.1f})" for n, (r, s) in row.items()))
        fr, fs = real["fits"][axis], sfits[axis]  # type: ignore[index]
        print(f"  {axis:5s} fit: real delay {fr.delay_s * 1e3:.1f} ms, wn {fr.wn_rad_s:.2f}, zeta {fr.zeta:.3f} "
              f"(rms {fr.rms_deg:.3f} deg); stand-in {fs.delay_s * 1e3:.1f} ms, {fs.wn_rad_s:.2f}, "
              f"{fs.zeta:.3f}")  # fmt: skip
        out[axis] = {"steps": row, "fit_real": vars(fr), "fit_standin": vars(fs)}
    for (f, g, lag), (_, gs, lags) in zip(real["sines"], standin.sines, strict=True):  # type: ignore[arg-type]
        print(f"  roll {f:g} Hz: gain {g:+.2f} dB (stand-in {gs:+.2f}), lag {lag:.1f} deg (stand-in {lags:.1f})")
    out["sines"] = {"real": real["sines"], "standin": standin.sines}
    (args.out / "figures.json").write_text(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
