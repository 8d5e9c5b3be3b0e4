"""The mocap relay's pure parts: truth decoding and the lab frame, the ODOMETRY PX4 fuses, the
imperfections, the config and the CLI's parameter listing (no sockets, no processes)."""

from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest

from ground.config_file import ConfigError
from ground.geodesy import geodetic_from_ned
from ground.mocap_config import Imperfections, LabOrigin, load_mocap
from mavlink_bridge.vision_odometry import DIAGONAL, odometry_fields
from ycable.cli import main
from ycable.mocap.imperfections import MocapChannel
from ycable.mocap.lab_frame import BadTruth, LabSample, Truth, lab_sample, untruncate

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402  (MAVLink 2: ODOMETRY)

CFG = load_mocap()
ORIGIN = LabOrigin(47.397743225097656, 8.545594215393066, 489.3999938964844)
LEVEL = (1.0, 0.0, 0.0, 0.0)


def _truth(lat_deg: float, lon_deg: float, alt_m: float, q: tuple[float, ...] = LEVEL,
           vel_cm_s: tuple[int, int, int] = (0, 0, 0)) -> Truth:  # fmt: skip
    """What PX4's HIL_STATE_QUATERNION stream makes of a true position: C casts, truncating."""
    return Truth(int(lat_deg * 1e7), int(lon_deg * 1e7), int(alt_m * 1e3), q, vel_cm_s, (0.01, -0.02, 0.03))  # type: ignore[arg-type]


def test_untruncate_removes_the_bias_of_a_c_cast() -> None:
    assert untruncate(0, 1e-7) == 0.0
    assert untruncate(473977432, 1e-7) == pytest.approx(47.39774325, abs=1e-12)
    assert untruncate(-5, 1e-2) == pytest.approx(-0.055)
    # over many true values the decoded error averages to zero (the raw truncation: -half a step)
    trues = [8.5455942 + k * 1.37e-9 for k in range(1000)]
    raw = [int(t * 1e7) * 1e-7 - t for t in trues]
    fixed = [untruncate(int(t * 1e7), 1e-7) - t for t in trues]
    assert sum(raw) / len(raw) == pytest.approx(-0.5e-7, rel=0.05)
    assert abs(sum(fixed) / len(fixed)) < 0.02e-7
    assert max(abs(e) for e in fixed) <= 0.5e-7 + 1e-15


@pytest.mark.parametrize("ned", [(0.0, 0.0, 0.0), (3.0, -2.0, -1.5), (-40.0, 25.0, -12.0), (0.3, 1.008, 0.0)])
def test_lab_sample_is_ned_about_the_origin_within_the_truth_resolution(ned: tuple[float, float, float]) -> None:
    lat, lon, alt = geodetic_from_ned(*ned, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m)
    s = lab_sample(_truth(lat, lon, alt), ORIGIN)
    # half a step of 1e-7 deg: 5.6 mm north, 3.8 mm east at 47.4 deg; 0.5 mm of altitude
    assert abs(s.pos_ned_m[0] - ned[0]) <= 0.0056
    assert abs(s.pos_ned_m[1] - ned[1]) <= 0.0038
    assert abs(s.pos_ned_m[2] - ned[2]) <= 0.0005 + 1e-9


def test_two_homes_one_frame_subtract_to_their_true_offset() -> None:
    """Two vehicles with different SIH homes: in the lab frame their difference is the true one."""
    a, b = (2.0, 1.0, -2.0), (2.0, 2.008, -2.0)
    sa = lab_sample(_truth(*geodetic_from_ned(*a, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m)), ORIGIN)
    sb = lab_sample(_truth(*geodetic_from_ned(*b, ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m)), ORIGIN)
    diff = [q - p for p, q in zip(sa.pos_ned_m, sb.pos_ned_m, strict=True)]
    assert diff == pytest.approx([0.0, 1.008, 0.0], abs=0.012)


def test_lab_sample_normalises_the_quaternion_and_decodes_velocity() -> None:
    q = (0.7072, 0.0, 0.0, 0.7072)  # 90 deg yaw, norm 1.00014
    s = lab_sample(_truth(ORIGIN.lat_deg, ORIGIN.lon_deg, ORIGIN.alt_m, q, (150, -3, 0)), ORIGIN)
    assert math.sqrt(sum(c * c for c in s.q_wxyz)) == pytest.approx(1.0, abs=1e-12)
    assert s.vel_ned_m_s == pytest.approx((1.505, -0.035, 0.0))
    assert s.rates_rad_s == (0.01, -0.02, 0.03)


@pytest.mark.parametrize(
    "truth, why",
    [
        (Truth(473977432, 85455942, 489400, (math.nan, 0, 0, 0), (0, 0, 0), (0, 0, 0)), "non-finite"),
        (Truth(473977432, 85455942, 489400, (1, 0, 0, 0), (0, 0, 0), (math.inf, 0, 0)), "non-finite"),
        (Truth(473977432, 85455942, 489400, (0, 0, 0, 0), (0, 0, 0), (0, 0, 0)), "norm"),
        (Truth(0, 0, 0, (1, 0, 0, 0), (0, 0, 0), (0, 0, 0)), "no global ground truth"),
        (Truth(950000000, 85455942, 489400, (1, 0, 0, 0), (0, 0, 0), (0, 0, 0)), "out of range"),
    ],
)
def test_bad_truth_is_refused(truth: Truth, why: str) -> None:
    with pytest.raises(BadTruth, match=why):
        lab_sample(truth, ORIGIN)


def test_truth_from_a_real_hil_state_quaternion() -> None:
    mav = mavlink.MAVLink(None)
    msg = mavlink.MAVLink_hil_state_quaternion_message(0, [1, 0, 0, 0], 0.1, 0.2, 0.3, 473977432, 85455942, 489400,
                                                       12, -4, 0, 0, 0, 0, 0, 0)  # fmt: skip
    decoded = mav.decode(bytearray(msg.pack(mav)))
    t = Truth.from_message(decoded)
    assert (t.lat_e7, t.lon_e7, t.alt_mm, t.vel_cm_s) == (473977432, 85455942, 489400, (12, -4, 0))
    assert t.rates_rad_s == pytest.approx((0.1, 0.2, 0.3))


def _sample() -> LabSample:
    return LabSample((1.0, 2.0, -3.0), (0.5, 0.5, 0.5, 0.5), (0.1, -0.2, 0.3), (0.01, 0.02, 0.03))


def test_odometry_is_what_ekf2_fuses_as_vision() -> None:
    f = odometry_fields(_sample(), 123_456_789, CFG)
    assert f["estimator_type"] == mavlink.MAV_ESTIMATOR_TYPE_VISION  # EKF2 reads vehicle_visual_odometry only
    assert f["frame_id"] == mavlink.MAV_FRAME_LOCAL_NED and f["child_frame_id"] == mavlink.MAV_FRAME_LOCAL_NED
    assert (f["x"], f["y"], f["z"]) == (1.0, 2.0, -3.0) and f["q"] == [0.5, 0.5, 0.5, 0.5]
    assert (f["vx"], f["vy"], f["vz"]) == (0.1, -0.2, 0.3)
    assert f["time_usec"] == 123_456_789 and f["quality"] == CFG.quality and f["reset_counter"] == 0
    pose, vel = f["pose_covariance"], f["velocity_covariance"]
    assert DIAGONAL == (0, 6, 11, 15, 18, 20) and len(pose) == len(vel) == 21
    # the elements PX4's handle_message_odometry reads: x y z at 0 6 11, roll pitch yaw at 15 18 20
    assert [pose[i] for i in (0, 6, 11)] == pytest.approx([CFG.position_std_m**2] * 3)
    assert [pose[i] for i in (15, 18, 20)] == pytest.approx([CFG.attitude_std_rad**2] * 3)
    assert [vel[i] for i in (0, 6, 11)] == pytest.approx([CFG.velocity_std_m_s**2] * 3)
    assert sum(1 for v in pose if v != 0) == 6
    # and it packs into a real MAVLink 2 ODOMETRY that decodes to the same values
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
    m = mav.decode(bytearray(mavlink.MAVLink_odometry_message(**f).pack(mav)))
    assert (m.x, m.y, m.z, m.estimator_type, m.quality) == (1.0, 2.0, -3.0, 2, CFG.quality)


def test_odometry_without_velocity_says_unknown() -> None:
    f = odometry_fields(_sample(), 0, replace(CFG, send_velocity=False))
    assert all(math.isnan(f[k]) for k in ("vx", "vy", "vz")) and math.isnan(f["velocity_covariance"][0])


def test_odometry_refuses_non_finite_samples() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        odometry_fields(replace(_sample(), pos_ned_m=(math.nan, 0.0, 0.0)), 0, CFG)
    with pytest.raises(ValueError, match="time_usec"):
        odometry_fields(_sample(), -1, CFG)


def test_channel_off_is_a_pass_through() -> None:
    ch = MocapChannel(Imperfections(), 0)
    for k in range(5):
        assert ch.push(_sample(), k * 0.01)
    due = ch.pop_due(0.04)
    assert [d.arrived_s for d in due] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    assert all(d.sample == _sample() for d in due)


def test_channel_latency_holds_samples_back() -> None:
    ch = MocapChannel(Imperfections(latency_s=0.02), 0)
    ch.push(_sample(), 1.00)
    ch.push(_sample(), 1.01)
    assert ch.pop_due(1.015) == [] and ch.next_due_s() == pytest.approx(1.02)
    assert [d.arrived_s for d in ch.pop_due(1.025)] == [1.00]
    assert [d.arrived_s for d in ch.pop_due(1.03)] == [1.01]


def test_channel_rate_limit() -> None:
    ch = MocapChannel(Imperfections(rate_hz=50.0), 0)
    kept = [ch.push(_sample(), k * 0.01) for k in range(100)]  # 100 Hz in, 1 s
    assert sum(kept) == 50


def test_channel_noise_is_seeded_and_has_its_sigma() -> None:
    def noise(seed: int, instance: int) -> list[float]:
        ch = MocapChannel(Imperfections(seed=seed, position_sigma_m=0.01), instance)
        for k in range(2000):
            ch.push(_sample(), k * 0.01)
        return [d.sample.pos_ned_m[0] - 1.0 for d in ch.pop_due(100.0)]

    a = noise(7, 0)
    assert a == noise(7, 0)  # deterministic
    assert a != noise(7, 1) and a != noise(8, 0)  # independent per vehicle and seed
    mean = sum(a) / len(a)
    sigma = math.sqrt(sum((x - mean) ** 2 for x in a) / len(a))
    assert abs(mean) < 0.001 and sigma == pytest.approx(0.01, rel=0.1)


def test_config_names_the_file_and_key(tmp_path: Path) -> None:
    text = Path("configs/mocap.toml").read_text()
    assert dict(CFG.px4_params)["EKF2_EV_CTRL"] == 15 and dict(CFG.px4_params)["EKF2_GPS_CTRL"] == 0
    bad = tmp_path / "mocap.toml"
    bad.write_text(text.replace("truth_rate_hz = 100.0", "truth_rate_hz = -1"))
    with pytest.raises(ConfigError, match=r"mocap.toml: relay.truth_rate_hz: must be > 0"):
        load_mocap(bad)
    bad.write_text(text.replace("EKF2_EV_CTRL = 15", "ekf2_ev_ctrl = 15"))
    with pytest.raises(ConfigError, match=r"px4.ekf2_ev_ctrl: is not a PX4 parameter name"):
        load_mocap(bad)
    bad.write_text(text.replace("latency_s = 0.0", "latency_s = 0.5"))
    with pytest.raises(ConfigError, match=r"imperfections.latency_s"):
        load_mocap(bad)
    bad.write_text(text.replace("[relay]", "[relay]\nrate = 3"))
    with pytest.raises(ConfigError, match=r"relay.rate: unknown key"):
        load_mocap(bad)


def test_cli_prints_the_px4_parameters(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["mocap-relay", "--print-params"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "export PX4_PARAM_EKF2_EV_CTRL=15" in out and "export PX4_PARAM_EKF2_EVP_NOISE=0.01" in out
    assert len(out) == len(CFG.px4_params)


def test_cli_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["mocap-relay", "--latency", "0.5", "--print-params"]) == 2
    assert "stale_timeout_s" in capsys.readouterr().err
    assert main(["mocap-relay", "--origin", "95,8,400"]) == 2
    assert main(["mocap-relay", "--instances", "0", "--print-params"]) == 2


def test_truth_from_message_refuses_a_short_quaternion() -> None:
    m = SimpleNamespace(lat=1, lon=1, alt=1, attitude_quaternion=[1, 0, 0], vx=0, vy=0, vz=0,
                        rollspeed=0, pitchspeed=0, yawspeed=0)  # fmt: skip
    with pytest.raises(BadTruth, match="3 elements"):
        Truth.from_message(m)
