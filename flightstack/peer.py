"""The deterministic delivery rule of the packet the two flight stacks share (Figure 4), in process.

Delivery rule, the same for every transport: at position tick k a vehicle uses its peer's packet
of tick k-1. Both stacks publish a tick -1 packet of their initial state at reset, so tick 0 has
one. A transport only has to keep the last two packets of its peer.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numba import njit

from ground.kernel_cache import invalidate_on_change
from ground.peer_packet import PeerPacket, packet_valid


class PeerLink(Protocol):
    """What a flight stack needs from the link to its peer."""

    def publish(self, packet: PeerPacket) -> None: ...

    def receive(self, seq: int) -> PeerPacket | None:
        """The peer's packet of tick ``seq``, or None if it has not arrived (or was invalid)."""
        ...


# the in-process bus's slot arrays: floats and integers of one packet (InProcessPeerBus.slots_f / slots_i)
F_T, F_XI, F_XI_DOT, F_U_T, F_SIZE, F_ORIGIN, F_ACCURACY, F_COUNT = 0, 1, 5, 9, 13, 16, 19, 21
I_SEQ, I_VEHICLE, I_STATUS, I_FRAME_KIND, I_COUNT = 0, 1, 2, 3, 4
NEVER_SEQ = -(2**62)  # a lost packet's slot sequence: never matches a tick
LOSS_BLOCK = 4096  # loss draws are taken this many at a time per sender (the same sequence as one at a time)


class InProcessPeerBus:
    """Both vehicles' mailboxes in one process; ``link(i)`` is vehicle i's end.

    ``loss`` and ``delay_ticks`` make the link faulty (``[disturbances.link]``) under the same delivery rule:
    each packet is lost with probability ``loss`` (a seeded draw per sender and packet) and arrives
    ``delay_ticks`` position ticks late, so at tick k a vehicle asking for its peer's packet of tick k-1 gets
    the one of tick k-1-d, or nothing if that one was lost, which the flight stack handles as it handles a
    packet Zenoh did not deliver (the leader drops the cooperation term, the follower holds position; each
    counts in ``peer_missing``).

    The slots are arrays (``slots_f``, ``slots_i``: sender, slot, field), so the in-process harness's
    compiled loop (:mod:`ycable.harness.sim_loop`) exchanges packets through this same bus, under this same
    rule and with the same loss draws (``draws``, consumed in order at ``draw_next``)."""

    def __init__(self, loss: float = 0.0, delay_ticks: int = 0, seed: int = 0) -> None:
        self.loss = loss
        self.delay = delay_ticks
        # delay + 2 slots per sender, indexed by seq: a reader of k-1-d never races a writer of k
        n = delay_ticks + 2
        self.slots_f = np.zeros((2, n, F_COUNT))
        self.slots_i = np.zeros((2, n, I_COUNT), dtype=np.int64)
        self.slots_i[:, :, I_SEQ] = -1
        # each slot's PeerPacket: its arrays are views into slots_f, its numbers are set on receive
        self._ring = {vid: [self._slot_packet(vid, j) for j in range(n)] for vid in (1, 2)}
        self._rngs = (
            {vid: np.random.default_rng(np.random.SeedSequence([seed, 0x6C696E6B, vid])) for vid in (1, 2)}
            if loss > 0
            else None
        )
        self.draws = np.zeros((2, LOSS_BLOCK))
        self.draw_next = np.full(2, LOSS_BLOCK, dtype=np.int64)  # per sender: the next unused draw
        self.lost_counts = np.zeros(2, dtype=np.int64)

    def _slot_packet(self, vid: int, j: int) -> PeerPacket:
        f = self.slots_f[vid - 1, j]
        return PeerPacket(xi=f[F_XI:F_XI_DOT], xi_dot=f[F_XI_DOT:F_U_T], u_t=f[F_U_T:F_SIZE],
                          formation_size=f[F_SIZE:F_ORIGIN], frame_origin=f[F_ORIGIN:F_ACCURACY],
                          frame_accuracy_m=f[F_ACCURACY:F_COUNT])  # fmt: skip

    @property
    def lost(self) -> dict[int, int]:
        """Packets lost so far, per sender."""
        return {1: int(self.lost_counts[0]), 2: int(self.lost_counts[1])}

    def link(self, vehicle_id: int) -> InProcessPeerLink:
        return InProcessPeerLink(self, vehicle_id)

    def refill_draws(self) -> None:
        """Draw the next block of loss draws of each sender that has used its block (a lossy bus only)."""
        if self._rngs is None:
            return
        for vid in (1, 2):
            if self.draw_next[vid - 1] == LOSS_BLOCK:
                self._rngs[vid].random(out=self.draws[vid - 1])
                self.draw_next[vid - 1] = 0

    def _publish(self, packet: PeerPacket) -> None:
        # validation is the receiver's job (FlightStack), whatever the transport
        vid = packet.vehicle_id
        if vid not in self._ring:
            return
        ring = self._ring[vid]
        j = packet.seq % len(ring)
        ring[j].copy_from(packet)  # the arrays, into slots_f
        self.slots_f[vid - 1, j, F_T] = packet.t_s
        self.slots_i[vid - 1, j] = (packet.seq, vid, packet.status, packet.frame_kind)
        if self._rngs is not None:  # a draw for every packet
            self.refill_draws()
            u = self.draws[vid - 1, self.draw_next[vid - 1]]
            self.draw_next[vid - 1] += 1
            if u < self.loss:
                self.slots_i[vid - 1, j, I_SEQ] = NEVER_SEQ
                self.lost_counts[vid - 1] += 1

    def _receive(self, sender: int, seq: int) -> PeerPacket | None:
        j = bus_slot(self.slots_i, sender, seq, self.delay)
        if j < 0:
            return None
        seq_j, vid, status, kind = (int(v) for v in self.slots_i[sender - 1, j])
        slot = self._ring[sender][j]
        slot.vehicle_id, slot.seq, slot.status, slot.frame_kind = vid, seq_j, status, kind
        slot.t_s = float(self.slots_f[sender - 1, j, F_T])
        return slot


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


# --- the bus's rule over its slot arrays, compiled for the in-process harness's compiled loop ---


@njit(cache=True)
def bus_slot(slots_i: np.ndarray, sender: int, seq: int, delay: int) -> int:
    """The slot holding sender's packet of tick ``seq - delay`` (what a receiver asking for ``seq`` gets), or
    -1 if that packet has not arrived or was lost (InProcessPeerBus._receive's rule)."""
    want = seq - delay
    j = want % slots_i.shape[1]
    if slots_i[sender - 1, j, I_SEQ] != want or slots_i[sender - 1, j, I_VEHICLE] != sender:
        return -1
    return j


@njit(cache=True)
def slot_valid(f: np.ndarray, i: np.ndarray) -> bool:
    """PeerPacket.is_valid of the packet in one slot (f: its F_* floats, i: its I_* integers), by the same
    compiled rule (ground.peer_packet.packet_valid)."""
    return packet_valid(i[I_VEHICLE], f[F_T], f[F_XI:F_XI_DOT], f[F_XI_DOT:F_U_T], f[F_U_T:F_SIZE],
                        f[F_SIZE:F_ORIGIN], i[I_FRAME_KIND], f[F_ORIGIN:F_ACCURACY], f[F_ACCURACY:F_COUNT])  # fmt: skip


@njit(cache=True)
def bus_publish(slots_f: np.ndarray, slots_i: np.ndarray, vehicle_id: int, seq: int, t_s: float, xi: np.ndarray,
                xi_dot: np.ndarray, u_t: np.ndarray, size: np.ndarray, loss: float, draws: np.ndarray,
                draw_next: np.ndarray, lost: np.ndarray) -> None:  # fmt: skip
    """InProcessPeerBus._publish of a flight stack's packet (status and frame fields 0, as the in-process
    stacks send them), compiled: into its slot, then lost with probability ``loss`` by the sender's next
    draw (there must be one: InProcessPeerBus.refill_draws)."""
    v = vehicle_id - 1
    j = seq % slots_f.shape[1]
    f = slots_f[v, j]
    f[F_T] = t_s
    for k in range(4):
        f[F_XI + k] = xi[k]
        f[F_XI_DOT + k] = xi_dot[k]
        f[F_U_T + k] = u_t[k]
    for k in range(3):
        f[F_SIZE + k] = size[k]
    f[F_ORIGIN:F_COUNT] = 0.0
    slots_i[v, j, I_SEQ] = seq
    slots_i[v, j, I_VEHICLE] = vehicle_id
    slots_i[v, j, I_STATUS] = 0
    slots_i[v, j, I_FRAME_KIND] = 0
    if loss > 0:  # a draw for every packet
        u = draws[v, draw_next[v]]
        draw_next[v] += 1
        if u < loss:
            slots_i[v, j, I_SEQ] = NEVER_SEQ
            lost[v] += 1


invalidate_on_change(__name__)  # the njit functions above compile in other modules: see ground.kernel_cache
