"""Tests of :class:`flightstack.telemetry_monitor.TelemetryMonitor`: sample checks, staleness, rates, ODOMETRY."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flightstack.telemetry_monitor import (
    ATTITUDE,
    MAV_FRAME_BODY_FRD,
    MAV_FRAME_LOCAL_FRD,
    MAV_FRAME_LOCAL_NED,
    ODOMETRY,
    POSITION,
)
from flightstack.telemetry_monitor import TelemetryMonitor as Monitor
from flightstack.vehicle import Measurements
from ground.kinematics import quat_from_euler

HZ = 100.0
STALE_S = 0.3
WINDOW_S = 1.0
FRACTION = 0.6
JUMP_M = 1.0
MAX_BAD = 5
LEVEL = (1.0, 0.0, 0.0, 0.0)
ZERO3 = (0.0, 0.0, 0.0)
NAN = math.nan
INF = math.inf
MAV_FRAME_BODY_NED = 8  # not accepted as ODOMETRY's child frame


def monitor() -> Monitor:
    return Monitor({POSITION: HZ, ATTITUDE: HZ}, STALE_S, WINDOW_S, FRACTION, JUMP_M, MAX_BAD)


def feed(mon: Monitor, t: float, pos=(1.0, 2.0, -3.0), vel=ZERO3, q=LEVEL, rates=ZERO3) -> tuple[bool, bool]:
    return mon.on_position(t, t, pos, vel), mon.on_attitude(t, q, rates)


def primed(t_end: float = 0.2) -> Monitor:
    """A monitor that has had good samples at HZ from t=0 up to t_end."""
    mon = monitor()
    for k in range(int(round(t_end * HZ)) + 1):
        assert feed(mon, k / HZ) == (True, True)
    return mon


# --- samples ------------------------------------------------------------------------------------
def test_good_samples_are_accepted_and_filled() -> None:
    mon = monitor()
    q = quat_from_euler(0.1, -0.2, 1.3)
    assert mon.on_position(0.5, 12.0, (1.0, 2.0, -3.0), (0.1, 0.2, 0.3))
    assert mon.on_attitude(0.5, q, (0.01, 0.02, 0.03))
    meas = mon.fill(Measurements(), 0.5)
    assert meas.t_s == 0.5
    np.testing.assert_array_equal(meas.pos_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_array_equal(meas.vel_ned_m_s, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(meas.euler_rad, [0.1, -0.2, 1.3], atol=1e-12)
    np.testing.assert_array_equal(meas.omega_b_rad_s, [0.01, 0.02, 0.03])
    assert mon.pos_boot_s == 12.0
    assert mon.health(0.5) == (True, "")
    assert mon.counts["accepted"] == 2


@pytest.mark.parametrize(
    ("pos", "vel"),
    [
        ((NAN, 2.0, -3.0), ZERO3),
        ((1.0, INF, -3.0), ZERO3),
        ((1.0, 2.0, -INF), ZERO3),
        ((1.0, 2.0, -3.0), (0.0, NAN, 0.0)),
        ((1.0, 2.0, -3.0), (INF, 0.0, 0.0)),
        ((1.0, 2.0), ZERO3),  # malformed
    ],
)
def test_non_finite_position_rejected_last_good_kept(pos: tuple[float, ...], vel: tuple[float, ...]) -> None:
    mon = primed()
    assert not mon.on_position(0.21, 0.21, pos, vel)
    np.testing.assert_array_equal(mon.pos_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_array_equal(mon.vel_ned_m_s, ZERO3)
    assert mon.pos_rx_s == pytest.approx(0.2)  # a rejected sample does not refresh staleness
    assert mon.counts["non_finite"] == 1 and mon.bad_in_row["position"] == 1
    assert all(math.isfinite(v) for v in mon.fill(Measurements(), 0.21).pos_ned_m)


@pytest.mark.parametrize(
    ("q", "rates", "why"),
    [
        ((NAN, 0.0, 0.0, 0.0), ZERO3, "non_finite"),
        ((1.0, 0.0, INF, 0.0), ZERO3, "non_finite"),
        (LEVEL, (0.0, NAN, 0.0), "non_finite"),
        ((0.5, 0.0, 0.0, 0.0), ZERO3, "bad_quaternion"),
        ((0.0, 0.0, 0.0, 0.0), ZERO3, "bad_quaternion"),
        ((1.2, 0.0, 0.0, 0.0), ZERO3, "bad_quaternion"),
        ((1.0, 0.0, 0.0), ZERO3, "non_finite"),  # malformed
    ],
)
def test_bad_attitude_rejected_last_good_kept(q: tuple[float, ...], rates: tuple[float, ...], why: str) -> None:
    mon = monitor()
    assert mon.on_attitude(0.0, quat_from_euler(0.1, 0.2, 0.3), (0.5, 0.5, 0.5))
    assert not mon.on_attitude(0.01, q, rates)
    np.testing.assert_allclose(mon.euler_rad, [0.1, 0.2, 0.3], atol=1e-12)
    np.testing.assert_array_equal(mon.omega_b_rad_s, [0.5, 0.5, 0.5])
    assert mon.att_rx_s == 0.0
    assert mon.counts[why] == 1 and mon.bad_in_row["attitude"] == 1


def test_slightly_unnormalized_quaternion_is_accepted_and_normalized() -> None:
    mon = monitor()
    q = tuple(1.05 * c for c in quat_from_euler(0.0, 0.0, 0.5))
    assert mon.on_attitude(0.0, q, ZERO3)
    np.testing.assert_allclose(mon.euler_rad, [0.0, 0.0, 0.5], atol=1e-12)


def test_jump_rejected_against_velocity_prediction() -> None:
    mon = monitor()
    assert mon.on_position(0.0, 0.0, (0.0, 0.0, -1.0), (10.0, 0.0, 0.0))
    # 0.1 s at 10 m/s: 1 m further along x is exactly where it should be, even though it is 1 m away
    assert mon.on_position(0.1, 0.1, (1.0, 0.0, -1.0), (10.0, 0.0, 0.0))
    # still in place although moving at 10 m/s: 1.5 m from the prediction
    assert not mon.on_position(0.25, 0.25, (1.0, 0.0, -1.0), (10.0, 0.0, 0.0))
    assert mon.counts["jump"] == 1
    np.testing.assert_array_equal(mon.pos_ned_m, [1.0, 0.0, -1.0])
    assert mon.pos_rx_s == 0.1


def test_isolated_jumps_do_not_make_the_stream_unhealthy() -> None:
    mon = primed()
    for k in range(MAX_BAD - 1):
        t = 0.21 + 0.01 * k
        assert not mon.on_position(t, t, (50.0, 2.0, -3.0), ZERO3)
        mon.on_attitude(t, LEVEL, ZERO3)
        assert mon.health(t)[0]
    assert mon.on_position(0.3, 0.3, (1.0, 2.0, -3.0), ZERO3)
    assert mon.bad_in_row["position"] == 0


def test_max_bad_jumps_make_unhealthy_then_rebaseline() -> None:
    mon = primed()
    far = (101.0, 2.0, -3.0)
    for k in range(MAX_BAD):
        t = 0.21 + 0.01 * k
        assert not mon.on_position(t, t, far, ZERO3)
        mon.on_attitude(t, LEVEL, ZERO3)
    t_last_bad = t = 0.21 + 0.01 * (MAX_BAD - 1)
    ok, problem = mon.health(t)
    assert not ok and problem == f"{MAX_BAD} bad position samples in a row"
    np.testing.assert_array_equal(mon.pos_ned_m, [1.0, 2.0, -3.0])
    # an estimator reset: the next sample is the new baseline, and jumps are measured from it ...
    t += 0.01
    assert mon.on_position(t, t, far, ZERO3)
    mon.on_attitude(t, LEVEL, ZERO3)
    np.testing.assert_array_equal(mon.pos_ned_m, far)
    t += 0.01
    assert mon.on_position(t, t, (101.2, 2.0, -3.0), ZERO3)
    # ... but the verdict stays unhealthy for one stale timeout after the run's last bad sample
    while t < t_last_bad + STALE_S - 0.005:
        assert mon.health(t) == (False, f"{MAX_BAD} bad position samples in a row"), t
        t += 0.01
        feed(mon, t, pos=(101.2, 2.0, -3.0))
    t = t_last_bad + STALE_S + 0.01
    feed(mon, t, pos=(101.2, 2.0, -3.0))
    assert mon.health(t) == (True, "")


def test_a_burst_between_two_ticks_is_not_missed() -> None:
    """max_bad + 1 jumps delivered at once (a buffered link): the last one re-baselines, and the
    next tick's health still reports the run (it used to read healthy: CI saw it)."""
    mon = primed()
    t = 0.21
    accepted = [mon.on_position(t, t, (6.0, 2.0, -3.0), ZERO3) for _ in range(MAX_BAD + 1)]
    assert accepted == [False] * MAX_BAD + [True]
    assert mon.bad_in_row["position"] == 0
    mon.on_attitude(t, LEVEL, ZERO3)
    assert mon.health(t + 0.01) == (False, f"{MAX_BAD} bad position samples in a row")


def test_max_bad_attitude_samples_make_unhealthy() -> None:
    mon = primed()
    for k in range(MAX_BAD):
        t = 0.21 + 0.01 * k
        mon.on_position(t, t, (1.0, 2.0, -3.0), ZERO3)
        assert not mon.on_attitude(t, (NAN, 0.0, 0.0, 0.0), ZERO3)
    ok, problem = mon.health(0.25)
    assert not ok and "attitude" in problem
    assert mon.on_attitude(0.26, LEVEL, ZERO3)
    assert not mon.health(0.26)[0]  # latched for STALE_S after the last bad sample (0.25)
    t = 0.26
    while t < 0.25 + STALE_S + 0.01:
        t += 0.01
        feed(mon, t)
    assert mon.health(t) == (True, "")


# --- staleness and rate -------------------------------------------------------------------------
def test_no_samples_is_unhealthy() -> None:
    mon = monitor()
    assert mon.health(0.0) == (False, "no position")
    mon.on_position(0.0, 0.0, ZERO3, ZERO3)
    assert mon.health(0.0) == (False, "no attitude")


def test_position_stale_after_timeout() -> None:
    mon = primed()  # last position at 0.2
    for k in range(1, 40):  # attitude keeps coming, position stops
        mon.on_attitude(0.2 + 0.01 * k, LEVEL, ZERO3)
    assert mon.health(0.2 + STALE_S - 0.01)[0]
    assert mon.health(0.2 + STALE_S + 0.01) == (False, "position stale")


def test_attitude_stale_after_timeout() -> None:
    mon = primed()
    for k in range(1, 40):
        t = 0.2 + 0.01 * k
        mon.on_position(t, t, (1.0, 2.0, -3.0), ZERO3)
    assert mon.health(0.2 + STALE_S - 0.01)[0]
    assert mon.health(0.2 + STALE_S + 0.01) == (False, "attitude stale")


def test_rejected_samples_do_not_keep_the_stream_fresh() -> None:
    mon = primed()
    for k in range(1, 40):
        t = 0.2 + 0.01 * k
        mon.on_position(t, t, (NAN, 0.0, 0.0), ZERO3)
        mon.on_attitude(t, LEVEL, ZERO3)
    ok, _ = mon.health(0.2 + STALE_S + 0.05)
    assert not ok


def test_rate_none_before_a_full_window_then_measured() -> None:
    mon = monitor()
    for k in range(50):
        feed(mon, k / HZ)
        assert mon.rate_hz(POSITION, k / HZ) is None
    assert mon.rate_hz(ODOMETRY, 10.0) is None  # never seen
    for k in range(50, 201):
        feed(mon, k / HZ)
    rate = mon.rate_hz(POSITION, 2.0)
    assert rate == pytest.approx(HZ, abs=2.0)
    assert mon.health(2.0) == (True, "")


def test_low_rate_is_unhealthy_and_names_the_stream() -> None:
    mon = monitor()
    t = 0.0
    for k in range(300):  # 3 s: attitude at 100 Hz, position at 40 Hz (below 0.6 * 100)
        t = k / HZ
        mon.on_attitude(t, LEVEL, ZERO3)
        if k % 5 in (0, 2):
            mon.on_position(t, t, (1.0, 2.0, -3.0), ZERO3)
        if t < WINDOW_S:
            assert mon.rate_hz(POSITION, t) is None
    ok, problem = mon.health(t)
    assert not ok
    assert POSITION in problem and ATTITUDE not in problem
    assert mon.rate_hz(POSITION, t) == pytest.approx(40.0, abs=2.0)
    assert mon.rate_hz(ATTITUDE, t) == pytest.approx(100.0, abs=2.0)


def test_rate_recovers_when_the_stream_is_back_at_rate() -> None:
    mon = monitor()
    t = 0.0
    for k in range(200):
        t = k / HZ
        mon.on_attitude(t, LEVEL, ZERO3)
        if k % 4 == 0:  # 25 Hz
            mon.on_position(t, t, (1.0, 2.0, -3.0), ZERO3)
    assert not mon.health(t)[0]
    for k in range(200, 320):
        t = k / HZ
        feed(mon, t)
    assert mon.health(t) == (True, "")


# --- ODOMETRY -----------------------------------------------------------------------------------
def odometry(mon: Monitor, t: float, child: int, euler: tuple[float, float, float], vel: tuple[float, ...], **kw):
    frame = kw.get("frame", MAV_FRAME_LOCAL_NED)
    pos = kw.get("pos", (1.0, 2.0, -3.0))
    q = kw.get("q", quat_from_euler(*euler))
    return mon.on_odometry(t, t, frame, child, pos, q, vel, (0.0, 0.0, 0.1))


@pytest.mark.parametrize(
    ("euler_deg", "v_body", "v_ned"),
    [
        ((0.0, 0.0, 90.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # heading east: forward is east
        ((0.0, 0.0, 90.0), (1.0, 2.0, 0.0), (-2.0, 1.0, 0.0)),  # ... and right is south
        ((0.0, 0.0, 180.0), (1.0, 0.0, 0.5), (-1.0, 0.0, 0.5)),
        ((90.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),  # rolled right 90 deg: body down is west
        ((0.0, 90.0, 0.0), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),  # pitched up 90 deg: body down is north
        ((0.0, 30.0, 0.0), (2.0, 0.0, 0.0), (2.0 * math.cos(math.radians(30)), 0.0, -1.0)),  # climbing
    ],
)
def test_odometry_body_velocity_rotated_into_ned(euler_deg, v_body, v_ned) -> None:
    mon = monitor()
    euler = tuple(math.radians(a) for a in euler_deg)
    assert odometry(mon, 0.0, MAV_FRAME_BODY_FRD, euler, v_body)
    np.testing.assert_allclose(mon.vel_ned_m_s, v_ned, atol=1e-9)
    np.testing.assert_array_equal(mon.pos_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_allclose(mon.omega_b_rad_s, [0.0, 0.0, 0.1])
    if abs(euler_deg[1]) < 89:
        np.testing.assert_allclose(mon.euler_rad, euler, atol=1e-9)


def test_odometry_local_ned_velocity_unchanged() -> None:
    mon = monitor()
    assert odometry(mon, 0.0, MAV_FRAME_LOCAL_NED, (0.0, 0.0, math.pi / 2), (1.0, 2.0, 0.5))
    np.testing.assert_array_equal(mon.vel_ned_m_s, [1.0, 2.0, 0.5])


def test_odometry_feeds_staleness_and_its_own_rate() -> None:
    mon = monitor()
    for k in range(151):
        assert odometry(mon, k / HZ, MAV_FRAME_LOCAL_NED, (0.0, 0.0, 0.0), ZERO3)
    assert mon.rate_hz(ODOMETRY, 1.5) == pytest.approx(HZ, abs=2.0)
    assert mon.rate_hz(POSITION, 1.5) is None
    assert mon.health(1.5) == (True, "")


@pytest.mark.parametrize(
    ("frame", "child"),
    [
        (MAV_FRAME_BODY_FRD, MAV_FRAME_BODY_FRD),  # pose in the body frame: meaningless
        (0, MAV_FRAME_LOCAL_NED),  # MAV_FRAME_GLOBAL
        (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED),
        (MAV_FRAME_LOCAL_NED, 0),
        # LOCAL_FRD is earth-fixed but turned by the vehicle's heading at its origin: not NED, and the
        # turn is not in the message, so neither a pose nor a velocity in it can be used
        (MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD),
        (MAV_FRAME_LOCAL_FRD, MAV_FRAME_LOCAL_NED),
        (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD),
    ],
)
def test_odometry_bad_frames_rejected(frame: int, child: int) -> None:
    mon = primed()
    before = (mon.pos_ned_m.copy(), mon.vel_ned_m_s.copy(), mon.euler_rad.copy(), mon.pos_rx_s, mon.att_rx_s)
    assert not odometry(mon, 0.21, child, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), frame=frame, pos=(5.0, 5.0, -5.0))
    assert mon.counts["bad_frame"] == 1
    after = (mon.pos_ned_m, mon.vel_ned_m_s, mon.euler_rad, mon.pos_rx_s, mon.att_rx_s)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)


def test_odometry_with_bad_quaternion_changes_nothing() -> None:
    mon = primed()
    assert not odometry(mon, 0.21, MAV_FRAME_BODY_FRD, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), q=(NAN, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(mon.pos_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_array_equal(mon.vel_ned_m_s, ZERO3)
    assert mon.pos_rx_s == pytest.approx(0.2)


def test_odometry_non_finite_body_velocity_rejected() -> None:
    mon = primed()
    assert not odometry(mon, 0.21, MAV_FRAME_BODY_FRD, (0.0, 0.0, 0.0), (NAN, 0.0, 0.0))
    assert mon.counts["non_finite"] == 1
    np.testing.assert_array_equal(mon.vel_ned_m_s, ZERO3)
    assert all(math.isfinite(v) for v in mon.vel_ned_m_s)


def test_unchecked_odometry_arrivals_do_not_accumulate() -> None:
    """ODOMETRY is not a requested stream (offboard_config.TELEMETRY_STREAMS), so health() never asks its rate.

    Its arrival times must still be bounded to the rate window, or a controller fed ODOMETRY grows its
    memory for the whole flight. Fails until TelemetryMonitor prunes arrivals on arrival (it prunes only
    in rate_hz()).
    """
    mon = monitor()
    for k in range(3000):  # 30 s at 100 Hz
        t = k / HZ
        odometry(mon, t, MAV_FRAME_LOCAL_NED, (0.0, 0.0, 0.0), ZERO3)
        assert mon.health(t)[0] or t < 0.01
    assert len(mon._arrivals[ODOMETRY]) <= WINDOW_S * HZ + 2
