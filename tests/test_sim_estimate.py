"""The simulated vehicles' estimate (sim_plant.sim_estimate, configs/sim_estimate.toml): own EKF origins, seeded
GPS-like errors, and what a Px4Vehicle reports of them on its MAVLink port."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_px4_vehicle import POS1, POS2, Rig

from flightstack.frame import ESTIMATOR_POS_HORIZ_ABS, ESTIMATOR_POS_VERT_ABS, FormationFrame
from ground.config_file import CONFIG_DIR, ConfigError
from ground.geodesy import ned_from_geodetic
from ground.offboard_config import FrameConfig
from ground.peer_packet import PeerPacket
from ground.sim_estimate_config import SimEstimateConfig, load_sim_estimate
from sim_plant.sim_estimate import EstimateModel

GPS = replace(SimEstimateConfig(), source="gps", gps_sigma_h_m=0.4, gps_sigma_v_m=0.7, gps_tau_s=20.0)
START = np.array([3.0, -2.0, -1.0])
ABS_FLAGS = ESTIMATOR_POS_HORIZ_ABS | ESTIMATOR_POS_VERT_ABS


def test_the_repo_file_loads_and_bad_values_name_file_and_key(tmp_path: Path) -> None:
    cfg = load_sim_estimate()
    assert cfg.source == "mocap" and cfg.plant_origin == (47.397742, 8.545594, 489.4)
    text = (CONFIG_DIR / "sim_estimate.toml").read_text()
    for pattern, repl, key in ((r'^source = "mocap"', 'source = "rtk"', "source"),
                               (r"^plant_origin = .*$", "plant_origin = [95.0, 8.5, 400.0]", "plant_origin"),
                               (r"^sigma_h_m = .*$", "sigma_h_m = -1.0", "gps.sigma_h_m"),
                               (r"^seed = .*$", "seed = 1.5", "seed")):  # fmt: skip
        bad = tmp_path / "sim_estimate.toml"
        new, n = re.subn(pattern, repl, text, flags=re.M)
        assert n == 1
        bad.write_text(new)
        with pytest.raises(ConfigError) as info:
            load_sim_estimate(bad)
        assert str(bad) in str(info.value) and key in str(info.value)


def test_the_bias_is_seeded_and_has_its_configured_statistics() -> None:
    a, b = EstimateModel(GPS, 0, START), EstimateModel(GPS, 0, START)
    other = EstimateModel(GPS, 1, START)
    series = []
    for k in range(1, 20001):  # 2000 s in 0.1 s steps: 100 correlation times
        for m in (a, b, other):
            m.advance_to(0.1 * k)
        assert np.array_equal(a.bias_ned_m, b.bias_ned_m)  # the same seed and vehicle: the same errors
        series.append(a.bias_ned_m.copy())
    assert not np.array_equal(a.bias_ned_m, other.bias_ned_m)  # the other vehicle's errors are its own
    x = np.array(series)
    std = x.std(axis=0)
    # 100 independent stretches: the sample sigma is within ~25 % of the configured one (a 3.5-sigma bound)
    assert std[:2] == pytest.approx([0.4, 0.4], rel=0.25) and std[2] == pytest.approx(0.7, rel=0.25)
    lag = int(round(GPS.gps_tau_s / GPS.gps_step_s))  # correlation exp(-1) one tau apart, ~0 far apart
    r = np.corrcoef(x[:-lag, 2], x[lag:, 2])[0, 1]
    assert 0.2 < r < 0.55


def test_mapped_through_its_origin_the_estimate_is_off_by_exactly_its_bias() -> None:
    """local = true - start + b(t) - b(0), origin = start + b(0): mapped back, true + b(t)."""
    m = EstimateModel(GPS, 1, START)
    m.advance_to(37.0)
    true = START + np.array([0.5, 0.25, -2.0])
    local = m.local_ned_m(true).copy()
    origin = ned_from_geodetic(*m.origin_geodetic, *GPS.plant_origin)
    mapped = np.array(origin) + local
    assert mapped - true == pytest.approx(m.bias_ned_m, abs=1e-6)
    assert m.local_ned_m(np.array([START[0], START[1], 0.0])) == pytest.approx(m.bias_ned_m - m.origin_bias_ned_m)


def test_mocap_shares_the_plant_frame_with_tiny_noise() -> None:
    m = EstimateModel(replace(SimEstimateConfig(), mocap_noise_m=0.0002), 0, START)
    samples = np.array([m.local_ned_m(START).copy() for _ in range(2000)])
    assert np.abs(samples.mean(axis=0) - START).max() < 3e-5
    assert (samples - START).std() == pytest.approx(0.0002, rel=0.1)


@pytest.mark.network
def test_gps_vehicles_report_their_own_origins_and_the_frame_reconciles_them() -> None:
    """Two Px4Vehicles on real sockets, source = "gps": GPS_GLOBAL_ORIGIN, HOME_POSITION, GPS_RAW_INT and
    ESTIMATOR_STATUS as PX4 sends them; each LOCAL_POSITION_NED starts at its own origin, and the frame maps
    vehicle 2 1 m west of vehicle 1 (the scenario), up to the simulated GPS errors."""
    cfg = replace(SimEstimateConfig(), source="gps", gps_sigma_h_m=0.001, gps_sigma_v_m=0.002)
    rig = Rig(estimate=cfg)
    try:
        for c in rig.clients:
            for msg_id in (
                "GPS_GLOBAL_ORIGIN",
                "HOME_POSITION",
                "GPS_RAW_INT",
                "ESTIMATOR_STATUS",
                "LOCAL_POSITION_NED",
            ):
                c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, getattr(mavlink, f"MAVLINK_MSG_ID_{msg_id}"))
        rig.service_only()
        frames = [FormationFrame(FrameConfig(source="gps"), vid, 0.414) for vid in (1, 2)]
        local = []
        for c, f, v in zip(rig.clients, frames, rig.vehicles, strict=True):
            assert c.acks(mavlink.MAV_CMD_REQUEST_MESSAGE) == [mavlink.MAV_RESULT_ACCEPTED] * 5
            (o,) = c.of_type("GPS_GLOBAL_ORIGIN")
            (home,) = c.of_type("HOME_POSITION")
            (raw,) = c.of_type("GPS_RAW_INT")
            (est,) = c.of_type("ESTIMATOR_STATUS")
            lp = c.of_type("LOCAL_POSITION_NED")[-1]  # also streamed
            assert raw.fix_type == 3 and raw.satellites_visible == 14
            assert raw.h_acc == round(math.sqrt(2) * 1.0) and raw.v_acc == 2  # mm
            assert est.flags & ABS_FLAGS == ABS_FLAGS
            want = (math.sqrt(2) * 0.001, 0.002)  # float32 on the wire
            assert (est.pos_horiz_accuracy, est.pos_vert_accuracy) == pytest.approx(want, rel=1e-6)
            assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)  # home at the origin, on the ground
            assert (home.latitude, home.longitude) == (o.latitude, o.longitude)
            assert (lp.x, lp.y, lp.z) == pytest.approx((0.0, 0.0, -1.0), abs=0.01)  # at its own origin
            f.on_ekf_origin(o.latitude * 1e-7, o.longitude * 1e-7, o.altitude * 1e-3)
            f.on_estimator_status(0.0, est.pos_horiz_accuracy, est.pos_vert_accuracy, est.flags)
            f.on_gps_raw(0.0, raw.fix_type, raw.h_acc * 1e-3, raw.v_acc * 1e-3)
            local.append(np.array([lp.x, lp.y, lp.z]))
            assert v.estimate.gps
        p1 = PeerPacket(vehicle_id=1)
        p1.xi[1:4] = local[0] + frames[0].offset_ned_m
        frames[0].fill_packet(p1, 0.0)
        frames[1].adopt_peer_origin(p1)
        acc = frames[1].accuracy(0.0)
        assert acc is not None
        mapped_d = (local[1] + frames[1].offset_ned_m) - (local[0] + frames[0].offset_ned_m)
        true_d = np.array(POS2) - np.array(POS1)
        assert np.abs(mapped_d - true_d)[:2].max() <= 2 * acc[0] and abs(mapped_d[2] - true_d[2]) <= 2 * acc[1]
        assert abs(np.linalg.norm(local[1] - local[0]) - 1.0) > 0.95  # raw: the whole metre wrong
    finally:
        rig.close()


@pytest.mark.network
def test_mocap_vehicles_have_no_gps_origin() -> None:
    rig = Rig()
    try:
        c = rig.clients[0]
        for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                       mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS):  # fmt: skip
            c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id)
        rig.service_only()
        assert c.acks(mavlink.MAV_CMD_REQUEST_MESSAGE) == [mavlink.MAV_RESULT_DENIED] * 2 + [
            mavlink.MAV_RESULT_ACCEPTED
        ]
        (est,) = c.of_type("ESTIMATOR_STATUS")
        assert est.pos_horiz_accuracy == pytest.approx(SimEstimateConfig().mocap_accuracy_m)
    finally:
        rig.close()


def test_mocap_estimate_error_wanders_as_configured_and_its_rate_is_the_velocity_error() -> None:
    """The EKF-on-mocap error: stationary sigma and 1/e correlation time as configured (within sampling
    error over 600 s), velocity error = the position error's rate, the same for the same seed."""
    cfg = replace(load_sim_estimate(), mocap_noise_m=0.0)
    model = EstimateModel(cfg, 0, START)
    zero = np.zeros(3)
    pos, vel = [], []
    for k in range(60_000):  # 600 s at 100 Hz
        model.advance_to(k * 0.01)
        pos.append(model.local_ned_m(zero).copy())
        vel.append(model.local_vel_ned_m_s(zero).copy())
    p, v = np.array(pos), np.array(vel)
    expected = [cfg.mocap_estimator_sigma_h_m] * 2 + [cfg.mocap_estimator_sigma_v_m]
    assert np.allclose(p.std(axis=0), expected, rtol=0.2)
    x = p[:, 0] - p[:, 0].mean()
    ac = np.correlate(x[:20_000], x[:20_000], "full")[19_999:]
    t_corr = np.argmax(ac / ac[0] < math.exp(-1)) * 0.01
    assert t_corr == pytest.approx(cfg.mocap_estimator_corr_s, rel=0.25)
    assert np.allclose(np.diff(p, axis=0), 0.01 * v[1:], atol=2e-5)  # p(k+1) - p(k) = dt * v(k+1)
    again = EstimateModel(cfg, 0, START)
    again.advance_to(5.0)
    model2 = EstimateModel(cfg, 0, START)
    model2.advance_to(5.0)
    assert np.array_equal(again.local_ned_m(zero), model2.local_ned_m(zero))
    other = EstimateModel(cfg, 1, START)  # the other vehicle: its own errors
    other.advance_to(5.0)
    assert not np.allclose(other.local_ned_m(zero), again.local_ned_m(zero))


def test_mocap_estimate_shows_the_vehicle_estimator_delay_s_late() -> None:
    """EKF2's output lags the vehicle (configs/sim_estimate.toml estimator_delay_s): the estimate of a vehicle
    moving at 1 m/s is the position of that long ago; an exact estimate has no delay."""
    cfg = replace(load_sim_estimate(), mocap_noise_m=0.0, mocap_estimator_sigma_h_m=0.0, mocap_estimator_sigma_v_m=0.0)
    model = EstimateModel(cfg, 0, START)
    got = []
    for k in range(100):  # 1 s at 100 Hz, moving north at 1 m/s
        t = 0.01 * k
        model.advance_to(t)
        pos, vel = model.delayed(np.array([t, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]))
        got.append(float(model.local_ned_m(pos)[0]))
    assert got[-1] == pytest.approx(0.99 - cfg.mocap_estimator_delay_s, abs=1e-9)
    exact = EstimateModel(replace(cfg, mocap_estimator_delay_s=0.0), 0, START)
    exact.advance_to(0.5)
    assert float(exact.delayed(np.array([0.5, 0.0, -1.0]), np.zeros(3))[0][0]) == 0.5
