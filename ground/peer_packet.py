"""The packet the two vehicles share every position tick (Figure 4) and its status bits.

Every transport carries it (the in-process bus, the Zenoh link with its wire codec) and every
harness fills or reads it, so it is defined below all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ground.numerics import all_finite

# PeerPacket.status bits: what an offboard controller (``ycable offboard``) tells its peer
STATUS_READY = 1  # its vehicle is ready: telemetry fresh and at rate, the autopilot's safety parameters checked
STATUS_ARMED = 2  # its vehicle reports armed
STATUS_ENGAGED = 4  # its vehicle is in OFFBOARD (GUIDED_NOGPS) following this controller
STATUS_HANDED_BACK = 8  # it gave its vehicle back to the autopilot's hold: the formation must stop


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

    def is_valid(self) -> bool:
        """Finite numbers and a known sender: a packet that fails is never used."""
        if self.vehicle_id not in (1, 2) or not math.isfinite(self.t_s):
            return False
        return all_finite(self.xi, self.xi_dot, self.u_t, self.formation_size)
