"""Tests of :mod:`mavlink_bridge.datagrams`: whole good messages out of a datagram, every reject counted."""

from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.datagrams import DatagramParser, receive_datagrams

pytestmark = pytest.mark.network  # real UDP sockets

KEYS = ("rx_datagrams", "rx_messages", "bad_data", "unknown_messages", "parse_errors", "leftover", "sock_errors")
ADDR = ("127.0.0.1", 14550)


def heartbeat(seq: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.seq = seq
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(mav)


def test_good_messages_pass_and_garbage_is_counted_never_raised() -> None:
    stats = dict.fromkeys(KEYS, 0)
    rx = DatagramParser(1, 1, stats, "leftover")
    assert [m.get_type() for m in rx.parse(heartbeat(0) + heartbeat(1), ADDR)] == ["HEARTBEAT", "HEARTBEAT"]
    assert rx.parse(b"\x00\x01garbage\xfd\xff", ADDR) == []  # noise, then a partial header left over
    assert stats["leftover"] == 1
    assert rx.parse(heartbeat(2)[:-3], ADDR) == []  # truncated: never half a message, the parser restarts
    assert stats["leftover"] == 2
    assert [m.get_type() for m in rx.parse(heartbeat(3), ADDR)] == ["HEARTBEAT"]  # ... and works again
    unknown = bytearray(heartbeat(4))
    unknown[7:10] = (0x34, 0x12, 0x00)  # message id 0x1234: not in the dialect (the CRC then fails too)
    assert rx.parse(bytes(unknown), ADDR) == []
    assert stats["bad_data"] + stats["unknown_messages"] >= 1
    assert stats["rx_messages"] == 3 and stats["parse_errors"] == 0


def test_receive_takes_at_most_its_share_and_stops_when_empty() -> None:
    stats = dict.fromkeys(KEYS, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        tx.bind(("127.0.0.1", 0))
        for k in range(5):
            tx.sendto(heartbeat(k), rx.getsockname())
        first = list(receive_datagrams(rx, 3, stats, "sock_errors"))
        rest = list(receive_datagrams(rx, 3, stats, "sock_errors"))
        assert len(first) == 3 and len(rest) == 2 and list(receive_datagrams(rx, 3, stats, "sock_errors")) == []
        assert stats["rx_datagrams"] == 5 and stats["sock_errors"] == 0
        assert first[0][1] == tx.getsockname()
