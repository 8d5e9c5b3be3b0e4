"""The offboard controller's udpin link to PX4 (which cannot sign) hears and answers only the address its
autopilot spoke from (issue 13): real AutopilotLink, real UDP sockets, a stand-in autopilot that packs
several messages per datagram as PX4 does, and an attacker on another port that forges the autopilot's
LOCAL_POSITION_NED and HEARTBEAT (its system id, its component id)."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightstack.telemetry_monitor import TelemetryMonitor
from ground.offboard_config import load_offboard
from mavlink_bridge.autopilot import Dialect
from ycable.launcher.children import free_ports
from ycable.offboard.autopilot_link import AutopilotLink

pytestmark = pytest.mark.network
HOST = "127.0.0.1"
SYSID = 1
PX4_MAIN_MODE_OFFBOARD = 6 << 16


def _px4_like(port: int) -> tuple[socket.socket, mavlink.MAVLink]:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((HOST, 0))
    sock.setblocking(False)
    sock.connect((HOST, port))
    return sock, mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=1)


def _batch(mav: mavlink.MAVLink, x_m: float, t_ms: int) -> bytes:
    """HEARTBEAT + LOCAL_POSITION_NED in one datagram (PX4 fills its UDP packets with several messages)."""
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4, 3)
    lp = mavlink.MAVLink_local_position_ned_message(t_ms, x_m, 0.0, -2.0, 0.0, 0.0, 0.0)
    return bytes(hb.pack(mav)) + bytes(lp.pack(mav))


def test_the_udpin_link_hears_and_answers_only_its_autopilots_address(tmp_path: Path) -> None:
    ocfg = load_offboard()
    tel = TelemetryMonitor(dict(ocfg.stream_rates_hz), ocfg.stale_timeout_s, ocfg.rate_window_s,
                           ocfg.min_rate_fraction, ocfg.max_position_jump_m, ocfg.max_bad_samples)  # fmt: skip
    port = free_ports(1)[0]
    link = AutopilotLink(1, f"udpin:{HOST}:{port}", Dialect("px4"), SYSID, ocfg, tel, tmp_path / "link.tlog",
                         lambda level, text: None, lambda sev, text: None, lambda ok, result: None)  # fmt: skip
    real, rmav = _px4_like(port)
    fake, fmav = _px4_like(port)  # the same system and component ids, another address
    try:
        # before the autopilot is known: a frame cut short from elsewhere must not swallow its first datagram
        fake.send(_batch(fmav, 50.0, 500)[:20])
        time.sleep(0.01)
        real.send(_batch(rmav, 0.0, 1000))
        deadline = time.monotonic() + 5.0
        while link.target is None and time.monotonic() < deadline:
            link.drain(0.0)
            time.sleep(0.01)
        assert link.target == (SYSID, 1) and link.autopilot_addr == real.getsockname()
        positions: list[float] = []
        tel.on_position = lambda now, t, p, v: positions.append(p[0])  # type: ignore[method-assign]
        for k in range(20):
            fake.send(_batch(fmav, 50.0, 2000 + 10 * k))  # 50 m away: a forged position
            lie = bytearray(_batch(fmav, 50.0, 2000 + 10 * k))
            lie[1] = 255  # a frame that claims 255 bytes of payload: it must not eat the next datagram
            fake.send(bytes(lie))
            real.send(_batch(rmav, 0.01 * k, 2000 + 10 * k))
            time.sleep(0.005)
            link.drain(0.1 + 0.01 * k)
        assert positions and all(p < 1.0 for p in positions), positions  # only the real autopilot's
        assert len(positions) == 20 and link.counts["foreign_address"] == 40  # datagrams, dropped unparsed
        link.heartbeat(10.0)  # what the controller sends goes to the autopilot alone
        time.sleep(0.1)
        with pytest.raises(BlockingIOError):
            fake.recv(65535)
        assert mavlink.MAVLink(None).parse_buffer(real.recv(65535))
    finally:
        link.conn.close()
        real.close()
        fake.close()
