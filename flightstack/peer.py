"""The deterministic delivery rule of the packet the two flight stacks share (Figure 4), in process.

Delivery rule, the same for every transport: at position tick k a vehicle uses its peer's packet
of tick k-1. Both stacks publish a tick -1 packet of their initial state at reset, so tick 0 has
one. A transport only has to keep the last two packets of its peer.
"""

from __future__ import annotations

from typing import Protocol

from ground.peer_packet import PeerPacket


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
