"""The packet the two flight stacks share (Figure 4) and the deterministic delivery rule.

Delivery rule, the same for every transport: at position tick k a vehicle uses its peer's packet
of tick k-1. Both stacks publish a tick -1 packet of their initial state at reset, so tick 0 has
one. A transport only has to keep the last two packets of its peer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flightstack.laws import all_finite

# PeerPacket.status bits: what an offboard controller (``ycable offboard``) tells its peer
STATUS_TELEMETRY_OK = 1  # its vehicle's telemetry is fresh and at rate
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


class PeerLink(Protocol):
    """What a flight stack needs from the link to its peer."""

    def publish(self, packet: PeerPacket) -> None: ...

    def receive(self, seq: int) -> PeerPacket | None:
        """The peer's packet of tick ``seq``, or None if it has not arrived (or was invalid)."""
        ...


class InProcessPeerBus:
    """Both vehicles' mailboxes in one process; ``link(i)`` is vehicle i's end."""

    def __init__(self) -> None:
        # two slots per sender, indexed by seq parity: a reader of k-1 never races a writer of k
        self._slots = {vid: (PeerPacket(), PeerPacket()) for vid in (1, 2)}

    def link(self, vehicle_id: int) -> InProcessPeerLink:
        return InProcessPeerLink(self, vehicle_id)

    def _publish(self, packet: PeerPacket) -> None:
        # validation is the receiver's job (FlightStack), whatever the transport
        self._slots[packet.vehicle_id][packet.seq % 2].copy_from(packet)

    def _receive(self, sender: int, seq: int) -> PeerPacket | None:
        slot = self._slots[sender][seq % 2]
        return slot if slot.seq == seq and slot.vehicle_id == sender else None


class InProcessPeerLink:
    """One vehicle's end of an :class:`InProcessPeerBus`."""

    def __init__(self, bus: InProcessPeerBus, vehicle_id: int) -> None:
        self.bus = bus
        self.vehicle_id = vehicle_id
        self.peer_id = 3 - vehicle_id

    def publish(self, packet: PeerPacket) -> None:
        self.bus._publish(packet)

    def receive(self, seq: int) -> PeerPacket | None:
        return self.bus._receive(self.peer_id, seq)
