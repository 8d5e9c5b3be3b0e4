"""The motion-capture setup on real PX4 SITL: two SIH instances whose homes are 1 m apart (east), the
mocap relay (``ycable mocap-relay``) feeding each its ground truth as external vision in ONE lab
frame, EKF2 on vision only (configs/mocap.toml [px4], set at boot).

Shows (a) both become armable (PREARM_CHECK) on vision with GPS not fused; (b) each
LOCAL_POSITION_NED is its truth in the lab frame: no offset beyond FRAME_TOL_M, each sample within
SAMPLE_TOL_M, so the two positions subtract to the true separation within SEPARATION_TOL_M; (c) with
the relay stopped PX4 declares its position invalid within LOSS_TIMEOUT_S. The measured figures are printed (``-s``) and
written to ``mocap_figures.json`` in the test's folder; docs/px4.md "Motion-capture setup" quotes them.

Truth for the comparison is the relay's own record (``--record``): each sample's arrival time on this
host's monotonic clock, its raw lat/lon/alt and its lab-frame position; PX4's LOCAL_POSITION_NED is
stamped with its arrival time on the same clock and compared with the truth interpolated there.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import REPO, stop
from px4_sitl import SKIP_REASON, Px4Instance, px4_dir, px4_sih, sih_homes
from pymavlink import mavutil

from ground.geodesy import ned_from_geodetic
from ground.mocap_config import load_mocap

pytestmark = [pytest.mark.processes, pytest.mark.skipif(px4_dir() is None, reason=SKIP_REASON)]

MAV = mavutil.mavlink
CFG = load_mocap()
# SIH_LOC_* are float32 parameters: the homes are float32 values. Instance 0 at the lab origin (the
# stock SIH home), instance 1 14 float32 steps of longitude east: 1.008 m (one step is 7.2 cm here).
(HOME_LAT, HOME0_LON, HOME_ALT), (_, HOME1_LON, _) = sih_homes(CFG.origin.lat_deg, CFG.origin.lon_deg,
                                                               CFG.origin.alt_m, 1.0)  # fmt: skip
TRUE_EAST_M = ned_from_geodetic(HOME_LAT, HOME1_LON, HOME_ALT, HOME_LAT, HOME0_LON, HOME_ALT)[1]

HOVER_ALT_M = 2.0
HOVER_S = 30.0
CLIMB_TIMEOUT_S = 40.0  # SIH climbs 2 m in ~5 s; generous for a loaded 2-core machine
MOTION_NORTH_M = 2.0
MOTION_SPEED_M_S = 0.5
MOTION_HOLD_S = 3.0
SETPOINT_PERIOD_S = 0.05  # OFFBOARD needs > 2 Hz
# Tolerances, per vehicle. The frame: the mean of LOCAL_POSITION_NED - truth over the hover, per axis
# (a frame offset would show here; the truth reaches the relay in 1e-7 deg / 1 mm steps, decoded
# without bias). The two vehicles' separation: the mean of (p2 - p1) - (truth2 - truth1). Each sample:
# the norm of the 3-D error, which PX4's EKF2 itself sets: its output predictor pulls the estimate
# towards the fused state with EKF2_TAU_POS = 0.25 s, so the hover wobble of SIH's vehicle (+-0.2 m at
# ~0.1 m/s) shows as 1-2.7 cm rms of error, best matched with the truth 0.25 s earlier; measured over
# four runs: max 8.8 cm in the hover, 6.0 cm in the motion. That bound is EKF2's, not the frame's.
FRAME_TOL_M = 0.01  # measured: below 2.2 mm
SEPARATION_TOL_M = 0.01  # measured: 0.4-1.9 mm
SAMPLE_TOL_M = 0.15
SAMPLE_RMS_TOL_M = 0.04  # per axis
# EKF2 stops vision after 2 x EV_MAX_INTERVAL = 0.4 s without samples; the flag then reaches us at
# ESTIMATOR_STATUS 10 Hz (measured 0.57-0.61 s). At the latest EKF2_NOAID_TOUT (1 s) of dead reckoning
# later the position is invalid anyway: ~1.5 s; 5 s allows for a loaded machine.
LOSS_TIMEOUT_S = 5.0
READY_TIMEOUT_S = 90.0  # two instances booting on 2 cores beside the relay
ESTIMATOR_POS_HORIZ_REL = MAV.ESTIMATOR_POS_HORIZ_REL
PX4_MAIN_MODE_OFFBOARD = 6
POSITION_ONLY = 0b100111111000  # SET_POSITION_TARGET_LOCAL_NED: position + yaw


@dataclass
class Track:
    """What the test saw of one vehicle on its offboard link."""

    lpos: list[tuple[float, float, float, float]] = field(default_factory=list)  # host s, x, y, z
    est_flags: int = 0
    prearm: bool = False
    armed: bool = False
    offboard: bool = False


@dataclass
class Rig:
    handles: list[Px4Instance]
    relay: subprocess.Popen[bytes]
    record: Path
    relay_log: Path
    tracks: list[Track]
    figures: dict[str, Any]
    out: Path

    def pump(self, seconds: float, targets: Callable[[float], list[tuple[float, float, float]]] | None,
             until: Callable[[], bool] | None = None) -> bool:  # fmt: skip
        """Stream setpoints (``targets(t)``) and read telemetry for ``seconds``; True if ``until`` came true."""
        t0 = time.monotonic()
        next_sp = t0
        while (now := time.monotonic()) - t0 < seconds:
            if targets is not None and now >= next_sp:
                for h, p in zip(self.handles, targets(now - t0), strict=True):
                    send = h.mav.mav.set_position_target_local_ned_send
                    send(0, h.sysid, 1, MAV.MAV_FRAME_LOCAL_NED, POSITION_ONLY, *p, 0, 0, 0, 0, 0, 0, 0.0, 0)
                next_sp = now + SETPOINT_PERIOD_S
            for h, tr in zip(self.handles, self.tracks, strict=True):
                while (m := h.mav.recv_match(blocking=False)) is not None:
                    _on_message(m, h, tr, time.monotonic())
            if until is not None and until():
                return True
            time.sleep(0.002)
        return False


def _on_message(m: Any, h: Px4Instance, tr: Track, now: float) -> None:
    if m.get_srcSystem() != h.sysid or m.get_srcComponent() != 1:
        return
    kind = m.get_type()
    if kind == "LOCAL_POSITION_NED":
        tr.lpos.append((now, m.x, m.y, m.z))
    elif kind == "ESTIMATOR_STATUS":
        tr.est_flags = m.flags
    elif kind == "SYS_STATUS":
        tr.prearm = bool(m.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK)
    elif kind == "HEARTBEAT":
        tr.armed = bool(m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
        tr.offboard = (m.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD


def _command(h: Px4Instance, cmd: int, *params: float) -> None:
    p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
    h.mav.mav.command_long_send(h.sysid, 1, cmd, 0, *p)


def _stream(h: Px4Instance, msg_id: int, hz: float) -> None:
    _command(h, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)


def _read_record(path: Path) -> dict[int, np.ndarray]:
    """instance -> array of rows (arrived_s, truth n, e, d) of the relay's record."""
    rows: dict[int, list[list[float]]] = {}
    with path.open() as f:
        for r in csv.DictReader(f):
            rows.setdefault(int(r["instance"]), []).append(
                [float(r["arrived_s"]), float(r["truth_n_m"]), float(r["truth_e_m"]), float(r["truth_d_m"])]
            )
    return {k: np.array(v) for k, v in rows.items()}


def _errors(track: Track, truth: np.ndarray, t_from: float, t_to: float) -> np.ndarray:
    """LOCAL_POSITION_NED - truth (n x 3) for the samples that arrived in [t_from, t_to]."""
    lp = np.array([s for s in track.lpos if t_from <= s[0] <= t_to])
    assert len(lp) > 10, f"too few LOCAL_POSITION_NED samples in [{t_from}, {t_to}]"
    tru = np.column_stack([np.interp(lp[:, 0], truth[:, 0], truth[:, k]) for k in (1, 2, 3)])
    return lp[:, 1:] - tru


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    out = tmp_path_factory.mktemp("px4_mocap")
    record, relay_log = out / "mocap_record.csv", out / "mocap_relay.log"
    params = dict(CFG.px4_params)
    boot = [{**params, "SIH_LOC_LAT0": HOME_LAT, "SIH_LOC_LON0": lon, "SIH_LOC_H0": HOME_ALT}
            for lon in (HOME0_LON, HOME1_LON)]  # fmt: skip
    argv = [sys.executable, "-m", "ycable", "mocap-relay", "--instances", "2", "--record", str(record)]
    with ExitStack() as stack, relay_log.open("wb") as err:
        relay = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        stack.callback(stop, relay)
        t0 = time.monotonic()
        handles = stack.enter_context(px4_sih(2, out, boot_params=boot, timeout_s=READY_TIMEOUT_S))
        figures: dict[str, Any] = {"ready_s": [round(h.ready_s, 2) for h in handles],
                                   "ready_after_relay_start_s": round(time.monotonic() - t0, 2)}  # fmt: skip
        yield Rig(handles, relay, record, relay_log, [Track(), Track()], figures, out)
        (out / "mocap_figures.json").write_text(json.dumps(figures, indent=2))
        print("\nmocap figures:", json.dumps(figures, indent=2), f"\nrelay log: {relay_log}")


def test_armable_on_vision_without_gps(rig: Rig) -> None:
    """(a) px4_sih returned: both sent PREARM_CHECK, with GPS not fused and vision on (read back)."""
    for h in rig.handles:
        assert h.read_param("EKF2_GPS_CTRL") == 0
        assert h.read_param("EKF2_EV_CTRL") == 15
        assert h.read_param("EKF2_HGT_REF") == 3
        assert math.isclose(h.read_param("SIH_LOC_LON0"), (HOME0_LON, HOME1_LON)[h.instance], rel_tol=1e-9)
        assert math.isfinite(h.ready_s) and h.ready_s < READY_TIMEOUT_S
    for h in rig.handles:
        _stream(h, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0)
        _stream(h, MAV.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 10.0)
        _stream(h, MAV.MAVLINK_MSG_ID_SYS_STATUS, 5.0)
    rig.pump(2.0, None)
    for h, tr in zip(rig.handles, rig.tracks, strict=True):
        assert tr.prearm, f"instance {h.instance}: PREARM_CHECK not set"
        assert tr.est_flags & ESTIMATOR_POS_HORIZ_REL, f"instance {h.instance}: flags 0x{tr.est_flags:x}"


def test_local_position_is_the_lab_frame(rig: Rig) -> None:
    """(b) on the ground, in a 30 s hover and in a short motion: LOCAL_POSITION_NED = lab-frame truth."""
    rig.pump(1.0, None)
    starts = [tr.lpos[-1][1:] for tr in rig.tracks]
    # On the ground already: instance 1 reports ~1 m east, which only the shared lab frame gives (each
    # EKF on its own GPS would put itself at 0, 0).
    assert abs(starts[1][1] - starts[0][1] - TRUE_EAST_M) < SEPARATION_TOL_M, starts
    hover = [(s[0], s[1], -HOVER_ALT_M) for s in starts]
    rig.pump(1.5, lambda t: hover)
    ok = False
    for _ in range(5):  # OFFBOARD and arm, resent until the HEARTBEATs show both
        for h in rig.handles:
            _command(h, MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_MODE_OFFBOARD)
            _command(h, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        ok = rig.pump(1.0, lambda t: hover, until=lambda: all(tr.armed and tr.offboard for tr in rig.tracks))
        if ok:
            break
    assert ok, f"not armed in OFFBOARD: {[(tr.armed, tr.offboard) for tr in rig.tracks]}"

    def at_altitude() -> bool:
        return all(tr.lpos and abs(tr.lpos[-1][3] + HOVER_ALT_M) < 0.1 for tr in rig.tracks)

    assert rig.pump(CLIMB_TIMEOUT_S, lambda t: hover, until=at_altitude), "did not reach the hover altitude"
    rig.pump(3.0, lambda t: hover)  # settle
    t_hover = time.monotonic()
    rig.pump(HOVER_S, lambda t: hover)
    t_motion = time.monotonic()
    ramp_s = MOTION_NORTH_M / MOTION_SPEED_M_S

    def moving(t: float) -> list[tuple[float, float, float]]:
        d = MOTION_NORTH_M * min(t / ramp_s, 1.0)
        return [(p[0] + d, p[1], p[2]) for p in hover]

    rig.pump(ramp_s + MOTION_HOLD_S, moving)
    t_end = time.monotonic()
    rig.figures["motion_target"] = moving(1e9)

    truth = _read_record(rig.record)
    fig = rig.figures
    for i, tr in enumerate(rig.tracks):
        tru = truth[i]
        in_hover = tru[(tru[:, 0] >= t_hover) & (tru[:, 0] <= t_motion)]
        fig[f"relay_rate_hz_{i}"] = round((len(in_hover) - 1) / (in_hover[-1, 0] - in_hover[0, 0]), 1)
        gaps = np.diff(in_hover[:, 0])
        fig[f"relay_gap_ms_median_p99_max_{i}"] = [round(float(np.percentile(gaps, q)) * 1e3, 1) for q in (50, 99, 100)]
        v_h, v_m = _errors(tr, tru, t_hover, t_motion), _errors(tr, tru, t_motion, t_end)
        e_h, e_m = np.linalg.norm(v_h, axis=1), np.linalg.norm(v_m, axis=1)
        fig[f"hover_mean_error_ned_m_{i}"] = [round(float(v), 4) for v in v_h.mean(axis=0)]  # a frame offset
        fig[f"hover_error_std_ned_m_{i}"] = [round(float(v), 4) for v in v_h.std(axis=0)]
        np.savez(rig.out / f"track_{i}.npz", lpos=np.array(tr.lpos), truth=tru, t=[t_hover, t_motion, t_end])
        fig[f"hover_error_m_mean_max_{i}"] = [round(float(e_h.mean()), 4), round(float(e_h.max()), 4)]
        fig[f"motion_error_m_mean_max_{i}"] = [round(float(e_m.mean()), 4), round(float(e_m.max()), 4)]
        moved = max(s[1] for s in tr.lpos if s[0] >= t_motion) - hover[i][0]
        fig[f"motion_north_m_{i}"] = round(moved, 3)
    # the separation: vehicle 2 minus vehicle 1, both estimated and true, at vehicle 2's sample times
    lp0 = np.array([s for s in rig.tracks[0].lpos if t_hover <= s[0] <= t_motion])
    lp1 = np.array([s for s in rig.tracks[1].lpos if t_hover <= s[0] <= t_motion])
    est = lp1[:, 1:] - np.column_stack([np.interp(lp1[:, 0], lp0[:, 0], lp0[:, k]) for k in (1, 2, 3)])
    tru = np.column_stack([np.interp(lp1[:, 0], truth[1][:, 0], truth[1][:, k])
                           - np.interp(lp1[:, 0], truth[0][:, 0], truth[0][:, k]) for k in (1, 2, 3)])  # fmt: skip
    sep_err = np.linalg.norm((est - tru).mean(axis=0))
    fig["true_home_separation_east_m"] = round(TRUE_EAST_M, 4)
    fig["hover_separation_est_m"] = [round(float(v), 4) for v in est.mean(axis=0)]
    fig["hover_separation_true_m"] = [round(float(v), 4) for v in tru.mean(axis=0)]
    fig["hover_separation_error_m"] = round(float(sep_err), 4)

    for i in (0, 1):
        assert fig[f"relay_rate_hz_{i}"] > CFG.min_rate_fraction * CFG.truth_rate_hz, fig
        assert max(abs(v) for v in fig[f"hover_mean_error_ned_m_{i}"]) < FRAME_TOL_M, fig
        assert max(fig[f"hover_error_std_ned_m_{i}"]) < SAMPLE_RMS_TOL_M, fig
        assert fig[f"hover_error_m_mean_max_{i}"][1] < SAMPLE_TOL_M, fig
        assert fig[f"motion_error_m_mean_max_{i}"][1] < SAMPLE_TOL_M, fig
        assert abs(fig[f"motion_north_m_{i}"] - MOTION_NORTH_M) < 0.3, fig  # it did move
    assert sep_err < SEPARATION_TOL_M, fig


def test_relay_stopped_loses_vision(rig: Rig) -> None:
    """(c) the relay stops: each PX4 declares its horizontal position invalid within LOSS_TIMEOUT_S."""
    hold = [tr.lpos[-1][1:] for tr in rig.tracks]
    rig.pump(1.0, lambda t: hold)
    assert all(tr.est_flags & ESTIMATOR_POS_HORIZ_REL for tr in rig.tracks)
    t_stop = time.monotonic()
    stop(rig.relay)
    lost: dict[int, float] = {}

    def all_lost() -> bool:
        for i, tr in enumerate(rig.tracks):
            if i not in lost and not tr.est_flags & ESTIMATOR_POS_HORIZ_REL:
                lost[i] = time.monotonic() - t_stop
        return len(lost) == 2

    rig.pump(3 * LOSS_TIMEOUT_S, lambda t: hold, until=all_lost)
    rig.figures["vision_loss_to_position_invalid_s"] = {k: round(v, 2) for k, v in sorted(lost.items())}
    rig.figures["prearm_after_loss"] = [tr.prearm for tr in rig.tracks]
    assert len(lost) == 2, f"position still valid {3 * LOSS_TIMEOUT_S:g} s after the relay stopped: {rig.figures}"
    assert max(lost.values()) < LOSS_TIMEOUT_S, rig.figures
    relay_log = rig.relay_log.read_text(errors="replace")
    assert "truth rate 100 Hz accepted" in relay_log and "summary: instance 1" in relay_log, relay_log[-2000:]
