"""The packet the two vehicles share every position tick (Figure 4) and its status bits.

Every transport carries it (the in-process bus, the Zenoh link with its wire codec) and every
harness fills or reads it, so it is defined below all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ground.kernel_cache import invalidate_on_change
from ground.numerics import all_finite

# PeerPacket.status bits: what an offboard controller (``ycable offboard``) tells its peer
STATUS_READY = 1  # its vehicle is ready: telemetry fresh and at rate, the autopilot's safety parameters checked
STATUS_ARMED = 2  # its vehicle reports armed
STATUS_ENGAGED = 4  # its vehicle is in OFFBOARD (GUIDED_NOGPS) following this controller
STATUS_HANDED_BACK = 8  # it gave its vehicle back to the autopilot's hold: the formation must stop

# PeerPacket.frame_kind: the frame its positions (xi[1:4]) are in (flightstack.frame, docs/offboard.md)
FRAME_UNKNOWN = 0  # not known yet (or a stack with no frame: SITL, in-process): never engage on it
FRAME_MOCAP = 1  # the shared external frame of [frame] source = "mocap"
FRAME_GPS = 2  # NED about the formation origin frame_origin (lat, lon, alt) of [frame] source = "gps"
FRAME_KINDS = (FRAME_UNKNOWN, FRAME_MOCAP, FRAME_GPS)
ACCURACY_UNKNOWN_M = 1e6  # frame_accuracy_m of a sender that has no accuracy report: fails any gate


@dataclass
class PeerPacket:
    """State, tracking input and formation size a vehicle shares; vehicle 1 is the source of L_d."""

    vehicle_id: int = 0
    seq: int = -1  # position-loop tick that produced it
    t_s: float = 0.0
    xi: np.ndarray = field(default_factory=lambda: np.zeros(4))  # [psi, x, y, z]
    xi_dot: np.ndarray = field(default_factory=lambda: np.zeros(4))
    u_t: np.ndarray = field(default_factory=lambda: np.zeros(4))  # tracking term u_it (42)/(44)
    formation_size: np.ndarray = field(default_factory=lambda: np.zeros(3))  # L_d, L_d', L_d''
    status: int = 0  # STATUS_* bits of an offboard controller (0 from the SITL and in-process stacks)
    frame_kind: int = FRAME_UNKNOWN  # FRAME_*: the frame of xi's positions
    frame_origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # FRAME_GPS: lat deg, lon deg, alt m
    frame_accuracy_m: np.ndarray = field(default_factory=lambda: np.zeros(2))  # sender's position accuracy h, v

    def copy_from(self, other: PeerPacket) -> None:
        """Copy into this preallocated packet (no allocation)."""
        self.vehicle_id = other.vehicle_id
        self.seq = other.seq
        self.t_s = other.t_s
        self.xi[:] = other.xi
        self.xi_dot[:] = other.xi_dot
        self.u_t[:] = other.u_t
        self.formation_size[:] = other.formation_size
        self.status = other.status
        self.frame_kind = other.frame_kind
        self.frame_origin[:] = other.frame_origin
        self.frame_accuracy_m[:] = other.frame_accuracy_m

    def is_valid(self) -> bool:
        """Finite numbers, a known sender and a well-formed frame: a packet that fails is never used."""
        return packet_valid(self.vehicle_id, self.t_s, self.xi, self.xi_dot, self.u_t, self.formation_size,
                            self.frame_kind, self.frame_origin, self.frame_accuracy_m)  # fmt: skip


# frame_code's answers: why a packet's frame fields are malformed
FRAME_OK, FRAME_BAD_KIND, FRAME_BAD_ACCURACY, FRAME_BAD_ORIGIN = 0, 1, 2, 3


@njit(cache=True)
def frame_code(kind: int, lat_deg: float, lon_deg: float, accuracy_h_m: float, accuracy_v_m: float) -> int:
    """FRAME_OK, or why a packet's frame fields (finite values) are malformed: an unknown kind, a negative
    accuracy, a GPS origin off the globe. The one rule; :func:`frame_problem` words it."""
    if kind != FRAME_UNKNOWN and kind != FRAME_MOCAP and kind != FRAME_GPS:
        return FRAME_BAD_KIND
    if accuracy_h_m < 0.0 or accuracy_v_m < 0.0:
        return FRAME_BAD_ACCURACY
    if kind == FRAME_GPS and not (-90.0 < lat_deg < 90.0 and -180.0 <= lon_deg <= 180.0):
        return FRAME_BAD_ORIGIN
    return FRAME_OK


@njit(cache=True)
def packet_valid(
    vehicle_id: int,
    t_s: float,
    xi: np.ndarray,
    xi_dot: np.ndarray,
    u_t: np.ndarray,
    formation_size: np.ndarray,
    frame_kind: int,
    frame_origin: np.ndarray,
    frame_accuracy_m: np.ndarray,
) -> bool:
    """PeerPacket.is_valid on the packet's fields, compiled, so that the in-process harness's compiled loop
    (flightstack.peer.slot_valid) checks its packets by the same rule."""
    if (vehicle_id != 1 and vehicle_id != 2) or not math.isfinite(t_s):
        return False
    if not all_finite(xi, xi_dot, u_t, formation_size):
        return False
    if not all_finite(frame_origin, frame_accuracy_m, frame_origin, frame_accuracy_m):
        return False
    code = frame_code(frame_kind, frame_origin[0], frame_origin[1], frame_accuracy_m[0], frame_accuracy_m[1])
    return code == FRAME_OK


def frame_problem(kind: int, origin: np.ndarray | tuple[float, ...], accuracy_m: np.ndarray | tuple[float, ...]) -> str:
    """Why a packet's frame fields are malformed ("" if they are well formed); their values are finite."""
    code = frame_code(kind, float(origin[0]), float(origin[1]), float(accuracy_m[0]), float(accuracy_m[1]))
    if code == FRAME_BAD_KIND:
        return f"frame kind {kind}"
    if code == FRAME_BAD_ACCURACY:
        return f"negative accuracy {accuracy_m[0]}, {accuracy_m[1]}"
    if code == FRAME_BAD_ORIGIN:
        return f"origin latitude {origin[0]} or longitude {origin[1]} out of range"
    return ""


invalidate_on_change(__name__)  # packet_valid compiles in ground.numerics: see ground.kernel_cache
