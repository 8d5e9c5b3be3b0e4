"""MAVLink over a non-blocking UDP socket: datagrams in, whole good messages out, every reject counted.

Shared by the links that own a UDP socket (the ground-station link, the simulated PX4/ArduPilot
vehicles). Each keeps its own ``stats`` dict; the keys used here are ``rx_datagrams``,
``parse_errors``, ``bad_data``, ``unknown_messages``, ``rx_messages`` and the two the caller names
(a socket error; a datagram with a partial message left over).
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterator

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("mavlink_bridge")

MAX_DATAGRAM = 65535
Address = tuple[str, int]


def receive_datagrams(sock: socket.socket, max_datagrams: int, stats: dict[str, int], error_key: str) -> Iterator[
    tuple[bytes, Address]
]:  # fmt: skip
    """What is waiting on ``sock`` now, at most ``max_datagrams`` (a bounded share of one loop tick)."""
    for _ in range(max_datagrams):
        try:
            data, addr = sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # e.g. ICMP port unreachable reported for an earlier send
            stats[error_key] += 1
            log.debug("receive error on %s: %s", sock.getsockname(), exc)
            continue
        stats["rx_datagrams"] += 1
        yield data, (str(addr[0]), int(addr[1]))


class DatagramParser:
    """The whole, known messages of one datagram; garbage resets the parser and never raises."""

    def __init__(self, src_system: int, src_component: int, stats: dict[str, int], leftover_key: str) -> None:
        self.src = (src_system, src_component)
        self.stats = stats
        self.leftover_key = leftover_key
        self._parser = self._new()

    def _new(self) -> mavlink.MAVLink:
        parser = mavlink.MAVLink(None, srcSystem=self.src[0], srcComponent=self.src[1])
        parser.robust_parsing = True
        return parser

    def parse(self, data: bytes, addr: Address) -> list[mavlink.MAVLink_message]:
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception as exc:  # whatever arrives, the parser must not take the loop down
            self.stats["parse_errors"] += 1
            log.warning("unparseable datagram from %s:%d: %s", *addr, exc)
            self._parser = self._new()
            return []
        if self._parser.buf_len() > 0:  # a datagram carries whole messages: a leftover is garbage
            self.stats[self.leftover_key] += 1
            self._parser = self._new()
        good = []
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                self.stats["bad_data"] += 1
            elif kind.startswith("UNKNOWN"):
                self.stats["unknown_messages"] += 1
            else:
                self.stats["rx_messages"] += 1
                good.append(m)
        return good
