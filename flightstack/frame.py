"""The one frame both vehicles' positions are in, and how good it is: the frame gate (pure, no I/O).

Each autopilot reports LOCAL_POSITION_NED about its own EKF origin. Subtracting two such positions
mixes two frames (homes 1 m apart once gave L = 1.02 m for a true 0.28 m), so ``ycable offboard``
never does: per vehicle one :class:`FormationFrame` holds the offset of its EKF origin in the
formation frame, and :meth:`~flightstack.telemetry_monitor.TelemetryMonitor.fill` adds it to every
position before FlightStack and the peer packet see it (the one place the mapping is applied).

``[frame] source`` (:class:`ground.offboard_config.FrameConfig`):

* ``"mocap"``: both local frames are one shared external frame (motion capture / vision fed to both
  EKFs, or RTK with one base and one origin); the offset is zero and the accuracy is the declared
  ``mocap_accuracy_m`` per vehicle and axis.
* ``"gps"``: the EKF origin comes from GPS_GLOBAL_ORIGIN (or, failing that, HOME_POSITION's lat/lon/alt
  less its local position); the formation origin is vehicle 1's EKF origin, which vehicle 2 learns
  from vehicle 1's peer packet (``frame_origin``), or a configured lat/lon/alt both use. The offset is
  :func:`ground.geodesy.ned_from_geodetic` of the EKF origin about the formation origin. The accuracy
  is the worse of ESTIMATOR_STATUS (pos_horiz/vert_accuracy, with its absolute-position flags set and no
  GPS glitch) and GPS_RAW_INT (3D fix or better, h_acc, v_acc), each only while fresh, plus the rounding
  of the origin in MAVLink's degE7 (:func:`origin_quantization_m`: up to 6.7 mm at 47 deg).

The gate (docs/offboard.md, "The frame"): the bound on the error of the relative position is
``e_h = h_1 + h_2`` and ``e_v = v_1 + v_2`` (linear sums: valid whatever the two estimates' correlation),
``e = hypot(e_h, e_v)``; engagement needs ``e <= max_relative_error_fraction * gate_length_m``, with the
gate length :func:`gate_length_m`. A failed gate is a ``problem`` (it blocks engagement; with
``gate = "warn"`` it is only warned about). Frames that no longer agree (the peer declares another
kind of frame or another origin, or this EKF's origin moved after engagement) are a ``fault``: it trips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ground.geodesy import WGS84_A_M, geodetic_from_ned, ned_from_geodetic
from ground.offboard_config import FrameConfig
from ground.peer_packet import ACCURACY_UNKNOWN_M, FRAME_GPS, FRAME_MOCAP, FRAME_UNKNOWN, PeerPacket

# ESTIMATOR_STATUS flags (MAVLink ESTIMATOR_STATUS_FLAGS)
ESTIMATOR_POS_HORIZ_ABS = 16
ESTIMATOR_POS_VERT_ABS = 32
ESTIMATOR_GPS_GLITCH = 1024
ESTIMATOR_ACCEL_ERROR = 2048
GPS_FIX_TYPE_3D_FIX = 3
ORIGIN_STEP_DEG = 1e-7  # GPS_GLOBAL_ORIGIN / HOME_POSITION carry latitude and longitude as int32 degE7 ...
ORIGIN_STEP_M = 1e-3  # ... and the altitude in mm
KIND_NAMES = {FRAME_UNKNOWN: "unknown", FRAME_MOCAP: "mocap", FRAME_GPS: "gps"}


def gate_length_m(ld_min_m: float, ld_max_m: float, upper_cable_m: float) -> float:
    """The length the relative position error is measured against: min(smallest L_d, 2 l_q - largest L_d).

    The smallest formation size: an error of e in L is e / L_d of the formation. The margin to a straight
    upper cable pair (the vehicles 2 l_q apart): an L too large by that much pulls the cables straight,
    the tension grows without bound (docs/offboard.md). Raises ValueError when the scenario itself leaves
    no margin.
    """
    margin = 2.0 * upper_cable_m - ld_max_m
    if not (ld_min_m > 0 and margin > 0):
        raise ValueError(
            f"no frame gate possible: L_d in [{ld_min_m:g}, {ld_max_m:g}] m, 2 l_q = {2 * upper_cable_m:g} m"
        )
    return min(ld_min_m, margin)


def origin_quantization_m(lat_deg: float) -> tuple[float, float]:
    """The most a MAVLink-reported origin is off by rounding: (horizontal, vertical) [m].

    Half a step of 1e-7 deg is 5.6 mm north and 5.6 cos(lat) mm east: not negligible against a gate
    of 2 cm, so it is part of each vehicle's accuracy in a "gps" frame (docs/model.md).
    """
    half = 0.5 * math.radians(ORIGIN_STEP_DEG) * WGS84_A_M
    return math.hypot(half, half * math.cos(math.radians(lat_deg))), 0.5 * ORIGIN_STEP_M


@dataclass
class _Accuracy:
    h_m: float = math.nan
    v_m: float = math.nan
    rx_s: float = -math.inf
    why: str = ""  # non-empty: the last report was not usable, and why


class FormationFrame:
    """Vehicle ``vehicle_id``'s EKF frame mapped into the formation frame, and its accuracy (module docstring)."""

    def __init__(self, cfg: FrameConfig, vehicle_id: int, gate_m: float) -> None:
        if vehicle_id not in (1, 2):
            raise ValueError(f"vehicle_id must be 1 or 2, got {vehicle_id}")
        if not gate_m > 0:
            raise ValueError(f"gate length must be > 0, got {gate_m}")
        self.cfg = cfg
        self.vehicle_id = vehicle_id
        self.kind = FRAME_MOCAP if cfg.source == "mocap" else FRAME_GPS
        self.gate_m = gate_m
        self.threshold_m = cfg.max_relative_error_fraction * gate_m
        self.offset_ned_m = np.zeros(3)  # the EKF origin in the formation frame: added to every local position
        self.mapped = self.kind == FRAME_MOCAP
        self.ekf_origin: tuple[float, float, float] | None = None  # lat deg, lon deg, alt m
        self.ekf_origin_from = ""  # "GPS_GLOBAL_ORIGIN" or "HOME_POSITION"
        self.formation_origin: tuple[float, float, float] | None = cfg.formation_origin
        self.formation_origin_from = "config" if cfg.formation_origin is not None else ""
        self.locked = False  # engaged: from here on the frame must not change
        self.fault = ""  # latched once locked: frames that no longer agree
        self._est = _Accuracy()
        self._gps = _Accuracy()
        self.last: dict[str, object] = {}  # the numbers of the latest verdict (stats)
        self.at_lock: dict[str, object] | None = None  # ... and of the one the vehicle engaged on
        self.events: list[tuple[str, str]] = []  # (level, text) for the controller to log: origin changes

    # --- in: what the autopilot reports ---------------------------------------------------------------
    def on_ekf_origin(self, lat_deg: float, lon_deg: float, alt_m: float, source: str = "GPS_GLOBAL_ORIGIN") -> None:
        """The EKF origin (GPS_GLOBAL_ORIGIN, or one derived from HOME_POSITION). Invalid values are ignored."""
        if self.kind != FRAME_GPS or not _valid_geodetic(lat_deg, lon_deg, alt_m):
            return
        if source != "GPS_GLOBAL_ORIGIN" and self.ekf_origin_from == "GPS_GLOBAL_ORIGIN":
            return  # the EKF's own word wins over a derived origin
        new = (float(lat_deg), float(lon_deg), float(alt_m))
        if self.ekf_origin is not None:
            moved = _distance_m(new, self.ekf_origin)
            if moved <= self.cfg.origin_tolerance_m:
                return
            if self.locked:
                self.fault = f"the EKF origin moved by {moved:.3f} m while engaged (an estimator reset)"
                return
            self.events.append(("warning", f"EKF origin moved by {moved:.3f} m ({source}): frame recomputed"))
        self.ekf_origin, self.ekf_origin_from = new, source
        if self.vehicle_id == 1 and self.cfg.formation_origin is None:
            self.formation_origin, self.formation_origin_from = new, "vehicle 1's EKF origin"
        self._remap()

    def on_home(self, lat_deg: float, lon_deg: float, alt_m: float, local_ned_m: tuple[float, float, float]) -> None:
        """HOME_POSITION: its geodetic position less its local one is the EKF origin (when no GPS_GLOBAL_ORIGIN)."""
        if self.kind != FRAME_GPS or not _valid_geodetic(lat_deg, lon_deg, alt_m):
            return
        if not all(math.isfinite(c) for c in local_ned_m):
            return
        n, e, d = local_ned_m
        self.on_ekf_origin(*geodetic_from_ned(-n, -e, -d, lat_deg, lon_deg, alt_m), source="HOME_POSITION")

    def on_estimator_status(self, rx_s: float, h_m: float, v_m: float, flags: int) -> None:
        """ESTIMATOR_STATUS: the EKF's position accuracy, usable with absolute position and no GPS glitch."""
        why = ""
        if not (math.isfinite(h_m) and math.isfinite(v_m) and h_m >= 0 and v_m >= 0):
            why = f"ESTIMATOR_STATUS accuracy {h_m}, {v_m}"
        elif (
            flags & (ESTIMATOR_POS_HORIZ_ABS | ESTIMATOR_POS_VERT_ABS)
            != ESTIMATOR_POS_HORIZ_ABS | ESTIMATOR_POS_VERT_ABS
        ):
            why = f"ESTIMATOR_STATUS flags 0x{flags:x}: no absolute position"
        elif flags & (ESTIMATOR_GPS_GLITCH | ESTIMATOR_ACCEL_ERROR):
            why = f"ESTIMATOR_STATUS flags 0x{flags:x}: GPS glitch or accelerometer error"
        self._est = _Accuracy(h_m, v_m, rx_s, why)

    def on_gps_raw(self, rx_s: float, fix_type: int, h_acc_m: float, v_acc_m: float) -> None:
        """GPS_RAW_INT: the receiver's own accuracy (h_acc, v_acc), with a 3D fix or better."""
        why = ""
        if fix_type < GPS_FIX_TYPE_3D_FIX:
            why = f"GPS fix type {fix_type} (no 3D fix)"
        elif not (math.isfinite(h_acc_m) and math.isfinite(v_acc_m) and h_acc_m > 0 and v_acc_m > 0):
            why = "GPS_RAW_INT without h_acc / v_acc"
        self._gps = _Accuracy(h_acc_m, v_acc_m, rx_s, why)

    # --- out: the mapping and the packet ----------------------------------------------------------------
    def adopt_peer_origin(self, pkt: PeerPacket) -> None:
        """Vehicle 2, formation origin = vehicle 1's: take it from vehicle 1's packet (until engaged)."""
        if self.kind != FRAME_GPS or self.vehicle_id != 2 or self.cfg.formation_origin is not None:
            return
        if pkt.frame_kind != FRAME_GPS or pkt.vehicle_id != 1:
            return
        origin = (float(pkt.frame_origin[0]), float(pkt.frame_origin[1]), float(pkt.frame_origin[2]))
        if self.formation_origin is not None:
            moved = _distance_m(origin, self.formation_origin)
            if moved <= self.cfg.origin_tolerance_m:
                return
            if self.locked:
                self.fault = f"vehicle 1's origin moved by {moved:.3f} m while engaged"
                return
            self.events.append(("warning", f"vehicle 1's origin moved by {moved:.3f} m: frame recomputed"))
        self.formation_origin, self.formation_origin_from = origin, "vehicle 1's EKF origin (peer packet)"
        self._remap()

    def fill_packet(self, pkt: PeerPacket, now_s: float) -> None:
        """This vehicle's frame in its peer packet: the kind (once mapped), the origin, its accuracy."""
        acc = self.accuracy(now_s)
        pkt.frame_kind = self.kind if self.mapped else FRAME_UNKNOWN
        if self.kind == FRAME_GPS and self.mapped and self.formation_origin is not None:
            pkt.frame_origin[:] = self.formation_origin
        else:
            pkt.frame_origin[:] = 0.0
        pkt.frame_accuracy_m[:] = acc if acc is not None else (ACCURACY_UNKNOWN_M, ACCURACY_UNKNOWN_M)

    def accuracy(self, now_s: float) -> tuple[float, float] | None:
        """This vehicle's (horizontal, vertical) position accuracy [m], or None (see ``accuracy_problem``)."""
        if self.kind == FRAME_MOCAP:
            return self.cfg.mocap_accuracy_m, self.cfg.mocap_accuracy_m
        fresh = [a for a in (self._est, self._gps) if now_s - a.rx_s <= self.cfg.accuracy_timeout_s]
        if not fresh or any(a.why for a in fresh):
            return None
        q_h, q_v = origin_quantization_m(self.ekf_origin[0]) if self.ekf_origin is not None else (0.0, 0.0)
        return max(a.h_m for a in fresh) + q_h, max(a.v_m for a in fresh) + q_v

    def accuracy_problem(self, now_s: float) -> str:
        fresh = [a for a in (self._est, self._gps) if now_s - a.rx_s <= self.cfg.accuracy_timeout_s]
        if not fresh:
            return f"no ESTIMATOR_STATUS or GPS_RAW_INT accuracy in the last {self.cfg.accuracy_timeout_s:g} s"
        return "; ".join(a.why for a in fresh if a.why)

    # --- the verdict ---------------------------------------------------------------------------------
    def lock(self) -> None:
        """The vehicle engaged on this frame: from now on a change of it is a fault."""
        self.locked = True
        self.at_lock = dict(self.last)

    def verdict(self, now_s: float, own_pos_ned_m: np.ndarray, peer: PeerPacket | None) -> tuple[str, str]:
        """(problem, fault) of this tick: problem blocks engagement, fault trips (module docstring).

        ``own_pos_ned_m`` is this vehicle's mapped position, ``peer`` the peer's latest fresh packet.
        """
        if peer is not None:
            before = self.offset_ned_m.copy()
            self.adopt_peer_origin(peer)
            if self.mapped and not np.array_equal(before, self.offset_ned_m):
                # own_pos_ned_m was mapped with the old offset: judge from the next tick's position
                self.last = {"decision": "refuse", "problem": "formation origin just learned", "t_s": now_s}
                return "formation origin just learned from the peer: mapping from the next sample", ""
        numbers: dict[str, object] = {
            "source": self.cfg.source, "gate": self.cfg.gate, "gate_length_m": self.gate_m,
            "threshold_m": self.threshold_m, "ekf_origin": self.ekf_origin, "ekf_origin_from": self.ekf_origin_from,
            "formation_origin": self.formation_origin, "formation_origin_from": self.formation_origin_from,
            "offset_ned_m": [float(c) for c in self.offset_ned_m], "t_s": now_s,
        }  # fmt: skip
        problem, fault, accuracy_only = self._judge(now_s, own_pos_ned_m, peer, numbers)
        numbers["problem"], numbers["fault"] = problem, fault
        numbers["decision"] = "fault" if fault else ("refuse" if problem else "pass")
        if problem and accuracy_only and self.cfg.gate == "warn":
            numbers["decision"] = "overridden"  # gate = "warn": the accuracy gate failed and is let through
            problem = ""
        self.last = numbers
        return problem, fault

    def _judge(
        self, now_s: float, own: np.ndarray, peer: PeerPacket | None, numbers: dict[str, object]
    ) -> tuple[str, str, bool]:
        """(problem, fault, whether the problem is only the accuracy: what gate = \"warn\" lets through)."""
        if self.fault:
            return self.fault, self.fault, False
        if not self.mapped:
            if self.ekf_origin is None:
                return "no EKF origin yet (GPS_GLOBAL_ORIGIN, or HOME_POSITION with lat/lon)", "", False
            return "no formation origin yet (vehicle 1's EKF origin, from its peer packet)", "", False
        own_acc = self.accuracy(now_s)
        numbers["own_accuracy_m"] = list(own_acc) if own_acc is not None else None
        if own_acc is None:
            return f"own position accuracy unknown: {self.accuracy_problem(now_s)}", "", True
        if peer is None:
            return "no peer packet with its frame", "", False
        if peer.frame_kind == FRAME_UNKNOWN:
            return "the peer's frame is not known yet", "", False
        if peer.frame_kind != self.kind:
            return "", f"the peer's frame is {KIND_NAMES[peer.frame_kind]}, this one's {KIND_NAMES[self.kind]}", False
        if self.kind == FRAME_GPS and self.formation_origin is not None:
            po = (float(peer.frame_origin[0]), float(peer.frame_origin[1]), float(peer.frame_origin[2]))
            apart = _distance_m(po, self.formation_origin)
            numbers["peer_origin_apart_m"] = apart
            if apart > self.cfg.origin_tolerance_m:
                return (
                    "",
                    f"the peer's formation origin is {apart:.3f} m from this one's (different [frame] configs?)",
                    False,
                )
        peer_acc = (float(peer.frame_accuracy_m[0]), float(peer.frame_accuracy_m[1]))
        e_h, e_v = own_acc[0] + peer_acc[0], own_acc[1] + peer_acc[1]
        e = math.hypot(e_h, e_v)
        d = own - peer.xi[1:4]
        numbers.update(position_ned_m=[float(c) for c in own], peer_position_ned_m=[float(c) for c in peer.xi[1:4]],
                       peer_accuracy_m=list(peer_acc), relative_error_h_m=e_h, relative_error_v_m=e_v,
                       relative_error_m=e, distance_m=float(np.linalg.norm(d)),
                       distance_horizontal_m=float(math.hypot(d[0], d[1])))  # fmt: skip
        if e > self.threshold_m:
            return (f"relative position error bound {e:.3f} m (horizontal {e_h:.3f}, vertical {e_v:.3f}) above "
                    f"{self.threshold_m:.3f} m = {self.cfg.max_relative_error_fraction:g} x gate length "
                    f"{self.gate_m:.3f} m"), "", True  # fmt: skip
        return "", "", False

    def _remap(self) -> None:
        if self.ekf_origin is None or self.formation_origin is None:
            return
        self.offset_ned_m[:] = ned_from_geodetic(*self.ekf_origin, *self.formation_origin)
        self.mapped = True

    def stats(self) -> dict[str, object]:
        return {"latest": self.last, "engaged_on": self.at_lock}


def _valid_geodetic(lat_deg: float, lon_deg: float, alt_m: float) -> bool:
    """A usable origin: finite, on the globe, not the (0, 0) of an autopilot without one."""
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m)):
        return False
    return -90.0 < lat_deg < 90.0 and -180.0 <= lon_deg <= 180.0 and (lat_deg != 0.0 or lon_deg != 0.0)


def _distance_m(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    return float(math.dist((0.0, 0.0, 0.0), ned_from_geodetic(*a, *b)))
