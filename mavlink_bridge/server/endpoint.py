"""One MAVLink 2 UDP endpoint: receive whole messages, know where to send, send with per-link sequences.

A server component (:mod:`mavlink_bridge.server.component`) owns one. Where telemetry goes is a
policy object:

* :class:`GroundStations`: a configured address (UDP 14550 by default, as PX4 sends there) plus
  every ground station that has sent a valid message, at most ``max_known``, each forgotten after
  ``timeout_s`` of silence on the link's clock. A flight stack's ground-station and API links.
* :class:`LastSender`: a configured remote until a message arrives, then whoever sent last. PX4's
  onboard UDP link (the offboard port 14540 + N) behaves so; the simulated vehicles copy it.

Each destination has its own MAVLink sequence counter (sequences are per link). Every message in or
out can be recorded in a .tlog, stamped ``tlog_epoch_us`` + the link's clock. Nothing here blocks,
and nothing that arrives can raise: garbage, truncated datagrams, unknown ids and socket errors are
counted in the shared ``stats`` dict and logged.

With ``signing`` (:mod:`mavlink_bridge.signing`) every message sent is signed, and a message that
arrives unsigned, badly signed, replayed or too old is refused before anything sees it: no handler,
no tlog record, and its sender is not taken as a ground station (no telemetry goes to it); each
refusal is counted (``signing_<reason>``) and the first of each reason from each address logged.
"""

from __future__ import annotations

import logging
import socket
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge import signing as sig
from mavlink_bridge.datagrams import DatagramParser, receive_datagrams
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger("mavlink_bridge")

Address = tuple[str, int]
US_PER_S = 1e6
# counters of every endpoint, in the stats dict its component shares with its users
LINK_STATS = (
    "rx_datagrams", "rx_messages", "bad_data", "garbage_datagrams", "truncated_datagrams", "unknown_messages",
    "parse_errors", "rx_errors", "tx_messages", "tx_errors", "handler_errors", *sig.STATS,
)  # fmt: skip
MAX_REFUSAL_LOGS = 64  # distinct (address, reason) pairs logged per link: a flood does not flood the log


@dataclass
class KnownGcs:
    """A ground station that has talked to us: who it is and when (link time) we last heard it."""

    addr: Address
    sysid: int
    compid: int
    last_seen_s: float


class GroundStations:
    """Telemetry destinations of a ground-station link (module docstring)."""

    def __init__(self, default: Address | None, max_known: int = 8, timeout_s: float = 30.0) -> None:
        self.default = default
        self.max_known = max_known
        self.timeout_s = timeout_s
        self._known: OrderedDict[Address, KnownGcs] = OrderedDict()

    def heard(self, addr: Address, m: mavlink.MAVLink_message, now_s: float) -> list[Address]:
        """Note a valid message from ``addr``; returns the addresses evicted to make room for it."""
        gcs = self._known.get(addr)
        evicted = []
        if gcs is None:
            while len(self._known) >= self.max_known:
                old, _ = self._known.popitem(last=False)
                evicted.append(old)
            log.info("ground station %d/%d at %s:%d", m.get_srcSystem(), m.get_srcComponent(), *addr)
            gcs = self._known[addr] = KnownGcs(addr, m.get_srcSystem(), m.get_srcComponent(), now_s)
        gcs.last_seen_s = now_s
        self._known.move_to_end(addr)
        return evicted

    def expire(self, now_s: float) -> list[Address]:
        """Forget the ground stations silent for longer than ``timeout_s``; returns them."""
        gone = []
        while self._known:
            addr, gcs = next(iter(self._known.items()))
            if now_s - gcs.last_seen_s <= self.timeout_s:
                break
            del self._known[addr]
            gone.append(addr)
        return gone

    def targets(self) -> list[Address]:
        out = [] if self.default is None else [self.default]
        return out + [a for a in self._known if a != self.default]

    def known(self) -> list[Address]:
        return list(self._known)

    def last_seen_s(self) -> float | None:
        return max((g.last_seen_s for g in self._known.values()), default=None)


class LastSender:
    """Telemetry destination of PX4's onboard UDP link: ``remote`` until heard from, then the last sender."""

    def __init__(self, remote: Address) -> None:
        self.remote = remote
        self.current: Address | None = None

    def heard(self, addr: Address, m: mavlink.MAVLink_message, now_s: float) -> list[Address]:
        self.current = addr
        return []

    def expire(self, now_s: float) -> list[Address]:
        return []

    def targets(self) -> list[Address]:
        return [self.current if self.current is not None else self.remote]

    def known(self) -> list[Address]:
        return [] if self.current is None else [self.current]

    def last_seen_s(self) -> float | None:
        return None


Peers = GroundStations | LastSender


class UdpEndpoint:
    """A non-blocking UDP socket speaking MAVLink 2 as (``sysid``, ``compid``) (module docstring)."""

    def __init__(
        self,
        sysid: int,
        compid: int,
        bind: Address,
        peers: Peers,
        stats: dict[str, int],
        *,
        tlog: TlogWriter | None = None,
        tlog_epoch_us: int = 0,
        name: str = "MAVLink link",
        signing: sig.LinkSigning | None = None,
    ) -> None:
        self.sysid = sysid
        self.compid = compid
        self.peers = peers
        self.stats = stats
        self.tlog = tlog
        self.tlog_epoch_us = tlog_epoch_us
        self.name = name
        self.now_s = 0.0  # the link's clock (simulated time in SITL): tlog stamps, ground-station expiry
        self._packers: dict[Address, mavlink.MAVLink] = {}
        self._last_logged: object = None
        self._rx = DatagramParser(sysid, compid, stats, "truncated_datagrams")
        self.signing = signing
        self._verifier = signing.verifier() if signing is not None else None
        self._refusals_logged: set[tuple[Address, str]] = set()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(bind)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)

    @property
    def address(self) -> Address:
        """The (host, port) the endpoint listens on."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def receive(self, max_datagrams: int) -> Iterator[tuple[mavlink.MAVLink_message, Address]]:
        """The good messages waiting now (at most ``max_datagrams`` datagrams: bounded work per tick)."""
        for data, addr in receive_datagrams(self._sock, max_datagrams, self.stats, "rx_errors"):
            msgs = self._rx.parse(data, addr)
            if not msgs:
                self.stats["garbage_datagrams"] += 1
                log.debug("%s: %d garbage bytes from %s:%d", self.name, len(data), *addr)
            for m in msgs:
                if self._verifier is not None and not self._verified(m, addr):
                    continue
                if self.tlog is not None and m.get_msgId() != mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:  # it holds a key
                    self.tlog.write(self._stamp_us(), m.get_msgbuf())
                if self._addressed_to_us(m):  # a message for another system does not make its sender ours
                    for gone in self.peers.heard(addr, m, self.now_s):
                        self.forget(gone)
                yield m, addr

    def _addressed_to_us(self, m: mavlink.MAVLink_message) -> bool:
        """No target, broadcast (0), or this system: whether the sender counts as talking to this link.

        A frame for another vehicle (say, captured on that vehicle's link and replayed here: with one
        formation key it verifies) must not redirect this link's telemetry to its sender."""
        target = getattr(m, "target_system", 0)
        return target in (0, self.sysid)

    def _verified(self, m: mavlink.MAVLink_message, addr: Address) -> bool:
        assert self._verifier is not None
        reason = self._verifier.check(m.get_msgbuf(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent())
        if not reason:
            self.stats["signing_accepted"] += 1
            return True
        self.stats[f"signing_{reason}"] += 1
        if (addr, reason) not in self._refusals_logged and len(self._refusals_logged) < MAX_REFUSAL_LOGS:
            self._refusals_logged.add((addr, reason))
            log.warning("%s: refused %s from %s:%d (system %d): %s; further ones from there are only counted",
                        self.name, m.get_type(), *addr, m.get_srcSystem(), reason.replace("_", " "))  # fmt: skip
        return False

    def expire(self) -> None:
        for addr in self.peers.expire(self.now_s):
            self.forget(addr)

    def forget(self, addr: Address) -> None:
        if addr not in self.peers.targets():
            self._packers.pop(addr, None)
        log.info("%s: forgot ground station at %s:%d", self.name, *addr)

    def send(self, msg: mavlink.MAVLink_message, addr: Address) -> None:
        """Pack with ``addr``'s own sequence and send; a failure is counted, never raised."""
        packer = self._packers.get(addr)
        if packer is None:
            packer = self._packers[addr] = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
            if self.signing is not None:
                self.signing.sign_outgoing(packer)
        if self.signing is not None:
            sig.advance(packer)
        try:
            buf = msg.pack(packer)
        except Exception:
            self.stats["handler_errors"] += 1
            log.exception("%s: cannot pack %s", self.name, msg.get_type())
            return
        packer.seq = (packer.seq + 1) % 256
        try:
            self._sock.sendto(buf, addr)
            self.stats["tx_messages"] += 1
        except OSError as exc:
            self.stats["tx_errors"] += 1
            log.debug("%s: send to %s failed: %s", self.name, addr, exc)
            return
        if self.tlog is not None and msg is not self._last_logged:  # a broadcast is recorded once
            self._last_logged = msg
            self.tlog.write(self._stamp_us(), buf)

    def broadcast(self, msg: mavlink.MAVLink_message) -> None:
        for addr in self.peers.targets():
            self.send(msg, addr)

    def close(self) -> None:
        self._sock.close()
        if self.tlog is not None:
            self.tlog.close()

    def _stamp_us(self) -> int:
        return self.tlog_epoch_us + int(round(self.now_s * US_PER_S))
