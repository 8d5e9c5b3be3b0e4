"""flightstack.frame: two EKF frames mapped into one, the accuracy gate, and the faults (pure logic)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from flightstack.frame import (
    ESTIMATOR_GPS_GLITCH,
    ESTIMATOR_POS_HORIZ_ABS,
    ESTIMATOR_POS_VERT_ABS,
    FormationFrame,
    gate_length_m,
    origin_quantization_m,
)
from flightstack.offboard_supervisor import Inputs, OffboardSupervisor, Phase
from flightstack.telemetry_monitor import TelemetryMonitor
from flightstack.trajectory import Trajectory, formation_size_range
from flightstack.vehicle import Measurements
from ground.geodesy import geodetic_from_ned, ned_from_geodetic
from ground.offboard_config import FrameConfig
from ground.peer_packet import ACCURACY_UNKNOWN_M, FRAME_GPS, FRAME_UNKNOWN, PeerPacket
from ground.scenario import load_scenario

ORIGIN = (47.397742, 8.545594, 489.4)
GPS = FrameConfig(source="gps")
MOCAP = FrameConfig(source="mocap", mocap_accuracy_m=0.005)
GATE_M = 0.414  # scenario 1: min(L_d 0.5, 2 * 0.707 - 1.0)
ABS = ESTIMATOR_POS_HORIZ_ABS | ESTIMATOR_POS_VERT_ABS


def origin_at(n: float, e: float, d: float) -> tuple[float, float, float]:
    return geodetic_from_ned(n, e, d, *ORIGIN)


def accurate(frame: FormationFrame, now_s: float, h_m: float = 0.002, v_m: float = 0.003) -> None:
    frame.on_estimator_status(now_s, h_m, v_m, ABS)
    frame.on_gps_raw(now_s, 6, h_m, v_m)


def packet_of(frame: FormationFrame, vid: int, pos_ned_m: np.ndarray, now_s: float) -> PeerPacket:
    """The peer packet ``frame``'s controller would send with its vehicle at ``pos_ned_m`` (formation frame)."""
    p = PeerPacket(vehicle_id=vid)
    p.xi[1:4] = pos_ned_m
    frame.fill_packet(p, now_s)
    assert p.is_valid()
    return p


def two_gps_vehicles(east_apart_m: float = 1.0) -> tuple[FormationFrame, FormationFrame]:
    """Vehicle 1's EKF origin at ORIGIN, vehicle 2's ``east_apart_m`` east of it (homes apart)."""
    f1, f2 = FormationFrame(GPS, 1, GATE_M), FormationFrame(GPS, 2, GATE_M)
    f1.on_ekf_origin(*ORIGIN)
    f2.on_ekf_origin(*origin_at(0.0, east_apart_m, 0.0))
    return f1, f2


def test_two_ekf_origins_one_metre_apart_are_reconciled() -> None:
    """Both vehicles report LOCAL_POSITION_NED (0, 0, -1): each at its own origin. Subtracted raw, L = 0;
    mapped, L is the true 1 m east (this is the mix-up the frame exists to prevent)."""
    f1, f2 = two_gps_vehicles(1.0)
    local = np.array([0.0, 0.0, -1.0])
    accurate(f1, 0.0)
    accurate(f2, 0.0)
    p1 = packet_of(f1, 1, local + f1.offset_ned_m, 0.0)
    assert p1.frame_kind == FRAME_GPS and tuple(p1.frame_origin) == ORIGIN
    problem, fault = f2.verdict(0.0, local + f2.offset_ned_m, p1)  # vehicle 2 learns vehicle 1's origin here
    assert "just learned" in problem and fault == ""  # this tick's position was mapped without it
    assert f2.verdict(0.01, local + f2.offset_ned_m, p1) == ("", "")
    assert f2.offset_ned_m == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)
    raw_l = float(np.linalg.norm(local - local))
    assert raw_l == 0.0  # without the mapping: 1 m wrong
    assert f2.last["distance_m"] == pytest.approx(1.0, abs=1e-6)
    p2 = packet_of(f2, 2, local + f2.offset_ned_m, 0.0)
    assert f1.verdict(0.0, local + f1.offset_ned_m, p2) == ("", "")
    assert f1.last["distance_m"] == pytest.approx(1.0, abs=1e-6) and f1.last["decision"] == "pass"


def test_the_telemetry_monitor_maps_every_position_and_keeps_its_own_frame() -> None:
    f1, f2 = two_gps_vehicles(0.0)
    f2.on_ekf_origin(*origin_at(3.0, -2.0, -0.5))  # not locked: the origin may still move (a warning)
    assert f2.events and f2.events[0][0] == "warning"
    f2.formation_origin = ORIGIN
    f2.on_ekf_origin(*origin_at(3.0, -2.0, -0.5))  # same origin again: nothing changes
    f2._remap()
    tel = TelemetryMonitor({}, 0.3, 1.0, 0.6, 1.0, 5)
    tel.frame = f2
    tel.on_position(0.0, 0.0, (1.0, 1.0, -2.0), (0.0, 0.0, 0.0))
    meas = tel.fill(Measurements(), 0.0)
    assert meas.pos_ned_m == pytest.approx([4.0, -1.0, -2.5], abs=1e-6)
    assert tel.pos_ned_m == pytest.approx([1.0, 1.0, -2.0])  # the EKF's own frame, as its HOME_POSITION


def test_vehicle_2_waits_for_vehicle_1s_origin() -> None:
    f2 = FormationFrame(GPS, 2, GATE_M)
    accurate(f2, 0.0)
    problem, _ = f2.verdict(0.0, np.zeros(3), None)
    assert "no EKF origin" in problem and not f2.mapped
    f2.on_ekf_origin(*ORIGIN)
    problem, _ = f2.verdict(0.0, np.zeros(3), None)
    assert "no formation origin" in problem
    mocap_peer = PeerPacket(vehicle_id=1)
    problem, _ = f2.verdict(0.0, np.zeros(3), mocap_peer)  # the peer's frame kind is still unknown
    assert "no formation origin" in problem
    unmapped = PeerPacket(vehicle_id=2)
    f2.fill_packet(unmapped, 0.0)
    assert unmapped.frame_kind == FRAME_UNKNOWN  # never engage on an unmapped frame


def test_homes_give_the_origin_when_there_is_no_gps_global_origin() -> None:
    f = FormationFrame(replace(GPS, formation_origin=ORIGIN), 2, GATE_M)
    home_local = (2.0, -3.0, 0.4)
    home_geo = origin_at(2.0, -3.0, 0.4)  # the EKF origin is ORIGIN, home 2 m north, 3 m west, 0.4 m down
    f.on_home(*home_geo, home_local)
    assert f.ekf_origin_from == "HOME_POSITION" and f.mapped
    # back from home on home's tangent plane: meridian convergence over 3.6 m is d^2 tan(lat) / R = 2 um
    assert f.offset_ned_m == pytest.approx([0.0, 0.0, 0.0], abs=1e-5)
    f.on_ekf_origin(*origin_at(0.003, 0.0, 0.0))  # the EKF's own word, within the tolerance: kept
    assert f.ekf_origin_from == "HOME_POSITION"
    f.on_ekf_origin(*origin_at(0.5, 0.0, 0.0))
    assert f.ekf_origin_from == "GPS_GLOBAL_ORIGIN" and f.offset_ned_m[0] == pytest.approx(0.5, abs=1e-6)
    f.on_home(*origin_at(9.0, 9.0, 0.0), home_local)  # a derived origin never overrides GPS_GLOBAL_ORIGIN
    assert f.offset_ned_m[0] == pytest.approx(0.5, abs=1e-6)
    f.on_ekf_origin(0.0, 0.0, 0.0)  # an autopilot without an origin sends zeros: ignored
    f.on_ekf_origin(math.nan, 8.0, 400.0)
    assert f.offset_ned_m[0] == pytest.approx(0.5, abs=1e-6)


def test_gps_errors_larger_than_the_gate_refuse_with_the_numbers() -> None:
    f1, f2 = two_gps_vehicles(1.0)
    for f in (f1, f2):
        f.on_estimator_status(0.0, 0.5, 0.8, ABS)  # a standard receiver outdoors
        f.on_gps_raw(0.0, 3, 0.7, 1.1)  # the receiver is worse: the worse one counts
    p1 = packet_of(f1, 1, np.array([0.0, 0.0, -1.0]), 0.0)
    f2.verdict(0.0, np.array([0.0, 1.0, -1.0]), p1)  # learns vehicle 1's origin
    problem, fault = f2.verdict(0.0, np.array([0.0, 1.0, -1.0]), p1)
    assert fault == ""
    q_h, q_v = origin_quantization_m(ORIGIN[0])  # each origin came rounded to degE7 / mm
    e = math.hypot(1.4 + 2 * q_h, 2.2 + 2 * q_v)
    assert f2.last["relative_error_m"] == pytest.approx(e) and f2.last["decision"] == "refuse"
    assert f"{e:.3f} m" in problem and f"{0.05 * GATE_M:.3f} m" in problem
    warn = FormationFrame(replace(GPS, gate="warn"), 2, GATE_M)
    warn.on_ekf_origin(*origin_at(0.0, 1.0, 0.0))
    warn.on_estimator_status(0.0, 0.5, 0.8, ABS)
    warn.verdict(0.0, np.array([0.0, 1.0, -1.0]), p1)
    assert warn.verdict(0.0, np.array([0.0, 1.0, -1.0]), p1) == ("", "")
    assert warn.last["decision"] == "overridden" and "relative position error" in str(warn.last["problem"])


def test_the_gate_passes_at_its_threshold_and_refuses_just_above() -> None:
    f1 = FormationFrame(MOCAP, 1, GATE_M)
    thr = 0.05 * GATE_M
    each = thr / (2 * math.sqrt(2))  # the same accuracy on both vehicles and both axes: e = 2 sqrt(2) a
    for acc, want in ((each * 0.999, "pass"), (each * 1.001, "refuse")):
        f = FormationFrame(replace(MOCAP, mocap_accuracy_m=acc), 1, GATE_M)
        peer = packet_of(FormationFrame(replace(MOCAP, mocap_accuracy_m=acc), 2, GATE_M), 2, np.zeros(3), 0.0)
        f.verdict(0.0, np.zeros(3), peer)
        assert f.last["decision"] == want, acc
    assert f1.offset_ned_m.tolist() == [0.0, 0.0, 0.0] and f1.mapped


@pytest.mark.parametrize(
    ("est", "gps", "why"),
    [
        ((0.01, 0.01, ESTIMATOR_POS_HORIZ_ABS), None, "no absolute position"),
        ((0.01, 0.01, ABS | ESTIMATOR_GPS_GLITCH), None, "GPS glitch"),
        (None, (2, 0.01, 0.01), "no 3D fix"),
        (None, (3, 0.0, 0.0), "without h_acc"),
        ((math.nan, 0.01, ABS), None, "accuracy nan"),
    ],
)
def test_an_unusable_accuracy_report_leaves_the_accuracy_unknown(
    est: tuple[float, float, int] | None, gps: tuple[int, float, float] | None, why: str
) -> None:
    f = FormationFrame(GPS, 1, GATE_M)
    f.on_ekf_origin(*ORIGIN)
    if est is not None:
        f.on_estimator_status(1.0, *est)
    if gps is not None:
        f.on_gps_raw(1.0, *gps)
    assert f.accuracy(1.0) is None
    problem, _ = f.verdict(1.0, np.zeros(3), None)
    assert "accuracy unknown" in problem and why in problem
    p = PeerPacket(vehicle_id=1)
    f.fill_packet(p, 1.0)
    assert p.frame_kind == FRAME_GPS and p.frame_accuracy_m.tolist() == [ACCURACY_UNKNOWN_M] * 2


def test_a_stale_accuracy_is_no_accuracy() -> None:
    f = FormationFrame(GPS, 1, GATE_M)
    accurate(f, 0.0)
    assert f.accuracy(GPS.accuracy_timeout_s) == (0.002, 0.003)
    assert f.accuracy(GPS.accuracy_timeout_s + 0.01) is None
    assert "no ESTIMATOR_STATUS or GPS_RAW_INT" in f.accuracy_problem(GPS.accuracy_timeout_s + 0.01)


def test_frames_that_disagree_are_faults() -> None:
    f1 = FormationFrame(MOCAP, 1, GATE_M)
    g2 = FormationFrame(GPS, 2, GATE_M)
    g2.on_ekf_origin(*ORIGIN)
    accurate(g2, 0.0)
    assert not g2.mapped  # vehicle 2 without vehicle 1's origin sends FRAME_UNKNOWN: forge its packet
    _, fault = f1.verdict(0.0, np.zeros(3), _gps_peer())
    assert "the peer's frame is gps, this one's mocap" in fault
    configured = replace(GPS, formation_origin=ORIGIN)
    other = replace(GPS, formation_origin=origin_at(0.0, 2.0, 0.0))  # vehicle 2's config names another origin
    c1, c2 = FormationFrame(configured, 1, GATE_M), FormationFrame(other, 2, GATE_M)
    for f in (c1, c2):
        f.on_ekf_origin(*ORIGIN)
        accurate(f, 0.0)
    _, fault = c1.verdict(0.0, np.zeros(3), packet_of(c2, 2, np.zeros(3), 0.0))
    assert "formation origin is 2.000 m from this one's" in fault


def _gps_peer() -> PeerPacket:
    p = PeerPacket(vehicle_id=2)
    p.frame_kind, p.frame_origin[:] = FRAME_GPS, ORIGIN
    return p


def test_an_origin_that_moves_after_engaging_trips() -> None:
    f1, f2 = two_gps_vehicles(1.0)
    accurate(f1, 0.0)
    accurate(f2, 0.0)
    p1 = packet_of(f1, 1, np.zeros(3), 0.0)
    f2.verdict(0.0, f2.offset_ned_m.copy(), p1)  # learns vehicle 1's origin
    assert f2.verdict(0.0, f2.offset_ned_m.copy(), p1) == ("", "")
    f2.lock()
    assert f2.at_lock is not None and f2.at_lock["decision"] == "pass"
    f2.on_ekf_origin(*origin_at(0.0, 1.005, 0.0))  # within origin_tolerance_m: the same origin
    assert f2.verdict(0.0, f2.offset_ned_m.copy(), p1)[1] == ""
    f2.on_ekf_origin(*origin_at(0.4, 1.0, 0.0))  # an EKF reset moved it 0.4 m
    problem, fault = f2.verdict(0.1, f2.offset_ned_m.copy(), p1)
    assert "EKF origin moved by 0.400 m while engaged" in fault and problem == fault
    assert f2.offset_ned_m == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)  # the frame it engaged on is kept
    f1.lock()
    p1.frame_origin[:] = origin_at(0.0, 0.5, 0.0)  # vehicle 1's origin moved: vehicle 2 trips too
    f3 = FormationFrame(GPS, 2, GATE_M)
    f3.on_ekf_origin(*ORIGIN)
    accurate(f3, 0.0)
    f3.adopt_peer_origin(packet_of(f1, 1, np.zeros(3), 0.0))
    f3.lock()
    _, fault = f3.verdict(0.0, np.zeros(3), p1)
    assert "vehicle 1's origin moved by 0.500 m while engaged" in fault


def test_the_gate_length_is_the_smaller_of_the_smallest_formation_and_the_cable_margin() -> None:
    assert gate_length_m(0.5, 1.0, 0.707) == pytest.approx(0.414)
    assert gate_length_m(0.3, 0.6, 0.707) == pytest.approx(0.3)
    with pytest.raises(ValueError):
        gate_length_m(1.0, 1.5, 0.707)  # the scenario itself pulls the cables straight
    sc = load_scenario("scenario1")
    assert formation_size_range(Trajectory(sc.reference), sc.duration_s) == pytest.approx((0.5, 1.0), abs=1e-9)


def test_the_supervisor_waits_on_a_frame_problem_and_trips_on_a_fault() -> None:
    sup = OffboardSupervisor(1.5, 1.0, 3)
    inp = Inputs(telemetry_ok=True, telemetry_problem="", peer_fresh=True, peer_status=1, autopilot_armed=True)
    inp.frame_problem = "relative position error bound 1.6 m above 0.021 m"
    texts: list[str] = []
    for k in range(400):
        inp.now_s = 0.01 * k
        act = sup.step(inp)
        texts += [t for _, t in act.messages]
        assert "offboard" not in act.commands
    assert sup.phase == Phase.STREAMING
    assert any("not engaging: frame: relative position error bound 1.6 m" in t for t in texts)
    inp.frame_problem = ""
    inp.now_s += 0.01
    assert "offboard" in sup.step(inp).commands
    inp.autopilot_offboard = True
    inp.now_s += 0.01
    sup.step(inp)
    assert sup.phase == Phase.ENGAGED
    inp.frame_problem = "accuracy degraded"  # engaged: a problem alone does not trip ...
    inp.now_s += 0.01
    sup.step(inp)
    assert sup.phase == Phase.ENGAGED
    inp.frame_fault = "the EKF origin moved by 0.400 m while engaged"  # ... a fault does
    inp.now_s += 0.01
    act = sup.step(inp)
    assert sup.phase == Phase.HANDED_BACK and "hold" in act.commands
    assert sup.reason == "frame: the EKF origin moved by 0.400 m while engaged"


def test_the_rounding_of_a_mavlink_origin_is_within_its_bound() -> None:
    """GPS_GLOBAL_ORIGIN carries degE7: an origin rounded to it is off by at most origin_quantization_m."""
    q_h, q_v = origin_quantization_m(ORIGIN[0])
    assert q_h == pytest.approx(math.hypot(5.566e-3, 5.566e-3 * math.cos(math.radians(ORIGIN[0]))), rel=1e-3)
    assert q_v == 0.0005
    worst = 0.0
    for k in range(200):
        true = origin_at(0.37 * k, -0.53 * k, 0.0)
        sent = (round(true[0] * 1e7) * 1e-7, round(true[1] * 1e7) * 1e-7, true[2])
        n, e, _ = ned_from_geodetic(*sent, *true)
        worst = max(worst, math.hypot(n, e))
    assert 0.5 * q_h < worst <= q_h * (1 + 1e-6)
