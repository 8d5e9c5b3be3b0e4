"""The deterministic delivery rule of the packet the two flight stacks share (Figure 4), in process.

Delivery rule, the same for every transport: at position tick k a vehicle uses its peer's packet
of tick k-1. Both stacks publish a tick -1 packet of their initial state at reset, so tick 0 has
one. A transport only has to keep the last two packets of its peer.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ground.peer_packet import PeerPacket


class PeerLink(Protocol):
    """What a flight stack needs from the link to its peer."""

    def publish(self, packet: PeerPacket) -> None: ...

    def receive(self, seq: int) -> PeerPacket | None:
        """The peer's packet of tick ``seq``, or None if it has not arrived (or was invalid)."""
        ...


class InProcessPeerBus:
    """Both vehicles' mailboxes in one process; ``link(i)`` is vehicle i's end.

    ``loss`` and ``delay_ticks`` make the link faulty (``[disturbances.link]``) under the same delivery rule:
    each packet is lost with probability ``loss`` (a seeded draw per sender and packet) and arrives
    ``delay_ticks`` position ticks late, so at tick k a vehicle asking for its peer's packet of tick k-1 gets
    the one of tick k-1-d, or nothing if that one was lost, which the flight stack handles as it handles a
    packet Zenoh did not deliver (the leader drops the cooperation term, the follower holds position; each
    counts in ``peer_missing``)."""

    def __init__(self, loss: float = 0.0, delay_ticks: int = 0, seed: int = 0) -> None:
        self.loss = loss
        self.delay = delay_ticks
        # delay + 2 slots per sender, indexed by seq: a reader of k-1-d never races a writer of k
        self._ring = {vid: [PeerPacket() for _ in range(delay_ticks + 2)] for vid in (1, 2)}
        self._rngs = (
            {vid: np.random.default_rng(np.random.SeedSequence([seed, 0x6C696E6B, vid])) for vid in (1, 2)}
            if loss > 0
            else None
        )
        self.lost = {1: 0, 2: 0}

    def link(self, vehicle_id: int) -> InProcessPeerLink:
        return InProcessPeerLink(self, vehicle_id)

    def _publish(self, packet: PeerPacket) -> None:
        # validation is the receiver's job (FlightStack), whatever the transport
        vid = packet.vehicle_id
        if vid not in self._ring:
            return
        ring = self._ring[vid]
        slot = ring[packet.seq % len(ring)]
        slot.copy_from(packet)
        if self._rngs is not None and self._rngs[vid].random() < self.loss:  # a draw for every packet
            slot.seq = -(2**62)  # never matches a tick
            self.lost[vid] += 1

    def _receive(self, sender: int, seq: int) -> PeerPacket | None:
        want = seq - self.delay
        ring = self._ring[sender]
        slot = ring[want % len(ring)]
        return slot if slot.seq == want and slot.vehicle_id == sender else None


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
