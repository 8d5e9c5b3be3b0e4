"""The peer rule of controllers on their own clocks: the newest packet, if young enough, whatever its tick.

SITL's flight stacks run in lockstep and use the peer's packet of tick k-1 (:mod:`flightstack.peer`);
two offboard controllers on two companion computers cannot, so each uses the newest packet the
Zenoh link holds, as long as it is younger than ``peer.timeout_s`` in controller seconds (wall seconds
times the run's speed in a sped-up SITL). docs/model.md records the decision.
"""

from __future__ import annotations

from ground.peer_packet import PeerPacket
from zenoh_link.peer_link import ZenohPeerLink


class LatestPeer:
    """PeerLink for controllers on their own clocks (module docstring)."""

    def __init__(self, link: ZenohPeerLink, timeout_s: float) -> None:
        self.link = link
        self.timeout_s = timeout_s
        self.scale = 1.0

    def publish(self, packet: PeerPacket) -> None:
        self.link.publish(packet)

    def receive(self, seq: int) -> PeerPacket | None:
        pkt, age = self.link.latest()
        return pkt if pkt is not None and age * self.scale <= self.timeout_s else None

    def latest_scaled(self, scale: float) -> tuple[PeerPacket | None, float]:
        """The newest packet and its age in controller seconds (wall seconds times the run's speed)."""
        self.scale = scale
        pkt, age = self.link.latest()
        return pkt, age * scale
