"""Against real PX4 v1.16 SITL (SIH): what ``ycable offboard``'s autopilot link reads from a real PX4.

Skipped, with the reason, where no build is found (``YCABLE_PX4_DIR``: tests/px4_sitl.py). Each test
starts its own PX4 instance in its own folder and stops it by its own process group.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from px4_sitl import SKIP_REASON, px4_dir, px4_sih, sih_homes

from flightstack.autopilot_checks import check
from flightstack.frame import FormationFrame
from flightstack.telemetry_monitor import TelemetryMonitor
from flightstack.vehicle import Measurements
from ground.config import load_vehicle
from ground.geodesy import ned_from_geodetic
from ground.offboard_config import load_offboard
from ground.peer_packet import PeerPacket
from mavlink_bridge.autopilot import Dialect
from ycable.offboard.autopilot_link import AutopilotLink

pytestmark = [
    pytest.mark.processes,  # real PX4 processes
    pytest.mark.skipif(px4_dir() is None, reason=SKIP_REASON),
]
HOST = "127.0.0.1"
FRAME_FIRST_INSTANCE = 4  # the two-instance frame test runs PX4 instances 4 and 5 (others may use 0 and 1)
READ_TIMEOUT_S = 20.0  # PX4 answers within milliseconds; generous for a loaded machine


def _link(tmp_path: Path, port: int, events: list[tuple[str, str]]) -> AutopilotLink:
    ocfg = load_offboard()
    tel = TelemetryMonitor(dict(ocfg.stream_rates_hz), ocfg.stale_timeout_s, ocfg.rate_window_s,
                           ocfg.min_rate_fraction, ocfg.max_position_jump_m, ocfg.max_bad_samples)  # fmt: skip
    return AutopilotLink(1, f"udpin:{HOST}:{port}", Dialect("px4"), 1, ocfg, tel, tmp_path / "link.tlog",
                         lambda level, text: events.append((level, text)), lambda sev, text: None,
                         lambda ok, result: None)  # fmt: skip


def _read(link: AutopilotLink) -> str:
    t0 = time.monotonic()
    state = "pending"
    while time.monotonic() - t0 < READ_TIMEOUT_S:
        now = time.monotonic() - t0
        link.drain(now)
        link.request_home(now)
        state = link.read_params(now)
        if state != "pending" and link.home_ned_m is not None:
            break
        time.sleep(0.01)
    return state


@pytest.mark.parametrize("loss_t_s", [None, 5.0])
def test_the_safety_parameters_of_a_real_px4_are_read_and_judged(tmp_path: Path, loss_t_s: float | None) -> None:
    """Stock PX4: COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0 (an INT32, sent byte-wise), MPC_THR_HOVER 0.5: accepted.
    COM_OF_LOSS_T set to 5 s: refused. Its home (HOME_POSITION) is where it stands, on the ground."""
    params = None if loss_t_s is None else {"COM_OF_LOSS_T": loss_t_s}
    with px4_sih(1, tmp_path, params=params) as (px4,):
        port = px4.mav.port.getsockname()[1]
        px4.mav.close()  # our autopilot link takes the offboard port
        events: list[tuple[str, str]] = []
        link = _link(tmp_path, port, events)
        try:
            assert _read(link) == "read", (link.params, px4.log())
            assert link.target == (1, 1) and link.dialect.name == "px4"
            assert link.params == pytest.approx(
                {"COM_OF_LOSS_T": loss_t_s or 1.0, "COM_OBL_RC_ACT": 0.0, "MPC_THR_HOVER": 0.5}
            )
            assert link.home_ned_m is not None and abs(link.home_ned_m[2]) < 0.5  # on the ground, at the origin
        finally:
            link.close()
    ocfg = load_offboard()
    refusals, warnings = check("px4", link.params, ocfg, ocfg.hover_thrust_for(load_vehicle()), "thrust")
    if loss_t_s is None:
        assert refusals == []
        assert len(warnings) == 1 and "MPC_THR_HOVER 0.500" in warnings[0]  # SIH's airframe is not ours
    else:
        assert len(refusals) == 1 and "COM_OF_LOSS_T 5 s" in refusals[0]


def test_two_real_ekf_origins_1_m_apart_are_reconciled(tmp_path: Path) -> None:
    """Two SIH instances whose homes (SIH_LOC_LAT0/LON0/H0, set at boot) are 1 m apart east: each EKF2 puts its
    origin (GPS_GLOBAL_ORIGIN) where it stands, so both report LOCAL_POSITION_NED near (0, 0, 0). The frame
    (flightstack.frame) reconciles them: vehicle 2's origin, and its position, lie 1 m east of vehicle 1's
    within the accuracy both report (ESTIMATOR_STATUS, GPS_RAW_INT). SIH_LOC_LON0 is a float32 parameter
    (7 cm steps here): the expected offset is computed from the values PX4 stores."""
    lat0, lon0, h0 = 47.397742, 8.545594, 489.4
    (lat_f, lon_f, _), (_, lon2_f, _) = sih_homes(lat0, lon0, h0, 1.0)
    expect_east_m = ned_from_geodetic(lat_f, lon2_f, h0, lat_f, lon_f, h0)[1]
    assert abs(expect_east_m - 1.0) < 0.08  # the nearest float32 longitude
    boot = [{"SIH_LOC_LAT0": lat0, "SIH_LOC_LON0": lon0, "SIH_LOC_H0": h0},
            {"SIH_LOC_LAT0": lat0, "SIH_LOC_LON0": lon2_f, "SIH_LOC_H0": h0}]  # fmt: skip
    ocfg = load_offboard()
    ocfg = replace(ocfg, frame=replace(ocfg.frame, source="gps"))
    with px4_sih(2, tmp_path, boot_params=boot, first=FRAME_FIRST_INSTANCE) as handles:
        ports = [h.mav.port.getsockname()[1] for h in handles]
        sysids = [h.sysid for h in handles]
        for h in handles:
            h.mav.close()  # our autopilot links take the offboard ports
        frames = [FormationFrame(ocfg.frame, vid, 0.414) for vid in (1, 2)]
        links: list[AutopilotLink] = []
        try:
            for vid, port, sysid in zip((1, 2), ports, sysids, strict=True):
                o = ocfg
                tel = TelemetryMonitor(dict(o.stream_rates_hz), o.stale_timeout_s, o.rate_window_s,
                                       o.min_rate_fraction, o.max_position_jump_m, o.max_bad_samples)  # fmt: skip
                tel.frame = frames[vid - 1]
                links.append(AutopilotLink(vid, f"udpin:{HOST}:{port}", Dialect("px4"), sysid, ocfg, tel,
                                           tmp_path / f"link{vid}.tlog", lambda level, text: None,
                                           lambda sev, text: None, lambda ok, result: None))  # fmt: skip
            t0 = time.monotonic()
            verdict = ("not yet", "")
            meas = [Measurements(), Measurements()]
            while time.monotonic() - t0 < READ_TIMEOUT_S:
                now = time.monotonic() - t0
                for k, link in enumerate(links):
                    link.drain(now)
                    link.request_frame(now)
                    link.request_home(now)
                    link.tel.fill(meas[k], now)
                p1 = PeerPacket(vehicle_id=1)
                p1.xi[1:4] = meas[0].pos_ned_m
                frames[0].fill_packet(p1, now)
                verdict = frames[1].verdict(now, meas[1].pos_ned_m, p1)
                if frames[1].last.get("relative_error_h_m") is not None and links[1].tel.pos_rx_s > now - 0.2:
                    break
                time.sleep(0.02)
            n = frames[1].last
            assert n.get("relative_error_h_m") is not None, (verdict, n, [h.log() for h in handles])
        finally:
            for link in links:
                link.close()
    print(f"real PX4 SIH: origins {frames[0].ekf_origin}, {frames[1].ekf_origin}; vehicle 2's origin at "
          f"{frames[1].offset_ned_m} m, positions {meas[0].pos_ned_m}, {meas[1].pos_ned_m}; accuracy h/v "
          f"{frames[0].accuracy(now)}, {frames[1].accuracy(now)}; expected {expect_east_m:.4f} m east")  # fmt: skip
    assert frames[0].ekf_origin_from == frames[1].ekf_origin_from == "GPS_GLOBAL_ORIGIN"
    e_h, e_v = float(n["relative_error_h_m"]), float(n["relative_error_v_m"])
    off = frames[1].offset_ned_m
    # the origins themselves carry the GPS error of the fix that set them (SIH's GPS is noisy: one run had
    # vehicle 2's 0.69 m higher), each EKF's local position the compensating part: only their sum counts
    assert abs(off[1] - expect_east_m) <= e_h + abs(e_v)  # roughly east by a metre, whatever the noise
    d = meas[1].pos_ned_m - meas[0].pos_ned_m  # both on the ground at their homes, in the one frame
    assert abs(d[1] - expect_east_m) <= e_h and abs(d[0]) <= e_h and abs(d[2]) <= e_v
    raw = np.array(n["position_ned_m"]) - np.array(n["offset_ned_m"])  # what vehicle 2's EKF itself reports
    assert abs(raw[1]) < abs(d[1])  # unmapped, vehicle 2 would stand on vehicle 1
