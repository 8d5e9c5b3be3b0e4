"""MAVLink signing against real ArduCopter SITL (skipped, with the reason, where no build is found).

The key is provisioned as the specification says: SETUP_SIGNING over SERIAL0, the link ArduPilot treats as
secure (USB on a flight controller; a local TCP port in SITL). Then, on SERIAL1 (a telemetry radio's
port): ArduPilot signs everything it sends; an unsigned command is ignored, a signed one answered; our
Verifier accepts ArduPilot's frames; and the offboard controller's AutopilotLink with the key
(``[signing] autopilot_key_file``) hears its autopilot through our check and is answered."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from flightstack.telemetry_monitor import TelemetryMonitor
from ground.offboard_config import load_offboard
from ground.signing_key import load_key, write_key_file
from mavlink_bridge import signing as sig
from mavlink_bridge.autopilot import Dialect
from ycable.launcher import ardupilot_process as apx
from ycable.launcher import ardupilot_reference as ref
from ycable.offboard.autopilot_link import AutopilotLink

pytestmark = [
    pytest.mark.processes,
    pytest.mark.skipif(
        apx.ardupilot_dir() is None,
        reason=f"real ArduCopter SITL not available: set "
        f"{apx.ARDUPILOT_DIR_ENV} to an ArduPilot checkout with build/sitl/bin/arducopter",
    ),  # fmt: skip
]
INSTANCE = 14  # SERIAL0 TCP 5900, SERIAL1 5902: away from the other ArduPilot tests' instances
SYSID = 1
HOME = (-35.363261, 149.165230, 584.0)
ANSWER_TIMEOUT_S = 5.0  # ArduPilot answers within milliseconds; generous for a loaded machine


@pytest.fixture
def copter(tmp_path: Path) -> Iterator[ref.ReferenceCopter]:
    root = apx.ardupilot_dir()
    assert root is not None
    if not ref.instance_ports_free(INSTANCE, 1):
        pytest.skip(f"ArduPilot instance {INSTANCE} is in use by someone else")
    copters = ref.start_reference_copters(root, tmp_path, [HOME], INSTANCE, [SYSID], frame="gps")
    try:
        yield copters[0]
    finally:
        ref.stop_reference_copters(copters)


def _serial1(packer_key: bytes | None) -> Any:
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{apx.SERIAL0_BASE + 10 * INSTANCE + 2}", source_system=255,
                                      source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER)  # fmt: skip
    conn.mav.robust_parsing = True
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=mavlink.MAV_COMP_ID_MISSIONPLANNER)
    if packer_key is not None:
        sig.LinkSigning(packer_key, 2).sign_outgoing(tx)
    conn.tx = tx
    return conn


def _request_version(conn: Any) -> bool:
    """MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) packed by ``conn.tx``; whether a COMMAND_ACK comes back."""
    msg = mavlink.MAVLink_command_long_message(SYSID, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                               mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)  # fmt: skip
    conn.write(msg.pack(conn.tx))
    conn.tx.seq = (conn.tx.seq + 1) % 256
    deadline = time.monotonic() + ANSWER_TIMEOUT_S
    while time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if m is not None and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return m.result == mavlink.MAV_RESULT_ACCEPTED
    return False


def test_a_provisioned_arducopter_answers_only_signed_commands_and_signs_what_it_sends(
    copter: ref.ReferenceCopter, tmp_path: Path
) -> None:
    key_file = tmp_path / "formation.key"
    write_key_file(key_file)
    key = load_key(key_file)
    plain = _serial1(None)
    try:
        assert _request_version(plain), "before the key, SERIAL1 answers unsigned commands"
    finally:
        plain.close()
    secure = apx.connect(INSTANCE)  # SERIAL0: ArduPilot's secure channel
    try:
        secure.mav.setup_signing_send(SYSID, 1, list(key), sig.now_ticks())
        time.sleep(1.0)
    finally:
        secure.close()

    unsigned = _serial1(None)  # SITL's serial ports take one TCP client at a time
    try:
        assert not _request_version(unsigned), "an unsigned command on SERIAL1 must be ignored once a key is set"
        frames = [m for m in (unsigned.recv_match(blocking=True, timeout=0.2) for _ in range(10)) if m is not None]
        assert frames and all(m.get_msgbuf()[2] & sig.INCOMPAT_SIGNED for m in frames)  # it signs what it sends
    finally:
        unsigned.close()
    signed = _serial1(key)
    try:
        assert _request_version(signed)
        streams = mavlink.MAVLink_request_data_stream_message(SYSID, 1, mavlink.MAV_DATA_STREAM_ALL, 10, 1)
        signed.write(streams.pack(signed.tx))  # SERIAL1 streams little by default: ask for some, signed
        check = sig.Verifier(key)
        seen = 0
        deadline = time.monotonic() + ANSWER_TIMEOUT_S
        while seen < 20 and time.monotonic() < deadline:
            m = signed.recv_match(blocking=True, timeout=0.2)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            assert check.check(m.get_msgbuf(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent()) == "", m
            seen += 1
        assert seen == 20
    finally:
        signed.close()

    ocfg = dataclasses.replace(load_offboard(), autopilot_key_file=str(key_file))
    tel = TelemetryMonitor(dict(ocfg.stream_rates_hz), ocfg.stale_timeout_s, ocfg.rate_window_s,
                           ocfg.min_rate_fraction, ocfg.max_position_jump_m, ocfg.max_bad_samples)  # fmt: skip
    link = AutopilotLink(1, f"tcp:127.0.0.1:{apx.SERIAL0_BASE + 10 * INSTANCE + 2}", Dialect("ardupilot"), SYSID,
                         ocfg, tel, tmp_path / "link.tlog", lambda level, text: None, lambda sev, text: None,
                         lambda ok, result: None)  # fmt: skip
    try:
        t0 = time.monotonic()
        state = "pending"
        while time.monotonic() - t0 < 20.0 and state == "pending":
            now = time.monotonic() - t0
            link.drain(now)
            link.heartbeat(now)
            state = link.read_params(now)
            time.sleep(0.01)
        assert link.target == (SYSID, 1) and state != "pending", "the autopilot answers the signed link's requests"
        assert link.params and link.counts["signing_accepted"] > 20
        refused = {k: v for k, v in link.counts.items() if k.startswith("signing_") and k != "signing_accepted"}
        assert not any(refused.values()), refused
    finally:
        link.conn.close()
    assert key not in (tmp_path / "link.tlog").read_bytes()
