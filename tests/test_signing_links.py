"""A signed ground-station link (``GcsLink`` with ``signing``) on real UDP sockets, stepped with the real
flight stack (tests/test_gcs.py's ``Rig``), against an attacker on the same network who sees every frame
and can send: each attack of the issue-13 table, with signing on. Nothing the attacker sends is accepted
(the gains, the arming state and the hook stay as they were), the real ground station is still heard,
and everything the link sends is signed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from test_gcs import REAL32, SYSID, Client, Rig

from ground.signing_key import key_from_passphrase
from mavlink_bridge import signing as sig

pytestmark = pytest.mark.network

KEY = key_from_passphrase("formation test key")
OTHER = key_from_passphrase("not the formation's")


def signed_client(rig: Rig, key: bytes, link_id: int = 1) -> Client:
    c = rig.client()  # its HEARTBEAT goes out unsigned first, like a station that does not know the key yet
    sig.LinkSigning(key, link_id).sign_outgoing(c.mav)
    return c


def _eps(rig: Rig) -> float:
    return float(rig.fs.gains.epsilon)


@pytest.fixture
def signed() -> Rig:
    rig = Rig(signing=sig.LinkSigning(KEY, 0))
    yield rig
    rig.close()


def test_the_key_holder_is_answered_and_every_frame_it_gets_is_signed(signed: Rig) -> None:
    c = signed_client(signed, KEY)
    c.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    c.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 2.0, REAL32))
    signed.until(lambda: bool(c.of("PARAM_VALUE")) and bool(c.of("ATTITUDE")))
    assert _eps(signed) == 2.0
    check = sig.Verifier(KEY)
    assert c.got and all(check.check(m.get_msgbuf(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent()) == ""
                         for m in c.got)  # fmt: skip
    s = signed.link.stats()
    assert s["signing_accepted"] >= 2 and s["signing_unsigned"] == 1  # the client's first, unsigned heartbeat


def test_each_attack_is_refused_counted_and_changes_nothing(signed: Rig) -> None:
    real = signed_client(signed, KEY, link_id=1)
    real.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    signed.run(0.1)
    captured = mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 2.0, REAL32).pack(real.mav)  # seen on air
    attacker = Client(signed.link.address)
    arm = mavlink.MAVLink_command_long_message(SYSID, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0,
                                               0, 0)  # fmt: skip
    grip = mavlink.MAVLink_command_long_message(SYSID, 1, mavlink.MAV_CMD_DO_GRIPPER, 0, 1, 0, 0, 0, 0, 0, 0)
    eps = mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 7.0, REAL32)
    attacks = {
        "signing_unsigned": [m.pack(attacker.mav) for m in (arm, grip, eps)],
        "signing_bad_signature": [m.pack(sig_packer(OTHER)) for m in (arm, grip, eps)]
        + [forged_timestamp(captured)],  # the real stream's id, a timestamp years ahead, a guessed signature
        "signing_replayed": [captured, captured],
    }
    real.raw(captured)  # the real station's own PARAM_SET arrives first: accepted (eps 2)
    signed.run(0.1)
    assert _eps(signed) == 2.0
    signed.link.params.set("UDE_EPS", 1.0)  # back to 1 through the table, as an operator would
    signed.fs.apply_gains(signed.link.params.gains)
    before = dict(signed.link.stats())
    for frames in attacks.values():
        for f in frames:
            attacker.raw(f)
    attacker.raw(b"\xfd\x09" + bytes(30))  # malformed
    attacker.raw(bytes(captured[:10]) + b"\x00" * 3)  # truncated
    signed.run(0.3)
    s = signed.link.stats()
    for key, frames in attacks.items():
        assert s[key] - before[key] == len(frames), key
    assert _eps(signed) == 1.0 and signed.link.armed == before["armed"] and not signed.link.released
    attacker.poll()
    assert not attacker.got  # nothing answered, no telemetry to the attacker: it never became a ground station
    assert s["known_gcs"] == before["known_gcs"]
    real.clear()  # and the real station is still heard after the forged timestamp
    real.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 3.0, REAL32))
    signed.until(lambda: bool(real.of("PARAM_VALUE")))
    assert _eps(signed) == 3.0 and np.all(np.isfinite(signed.motors))


def test_a_frame_from_another_link_is_refused_with_per_link_keys_and_not_for_us_with_one_key() -> None:
    """Replay across links: a frame captured on vehicle 2's link, sent to vehicle 1's. Per-link keys: refused
    (wrong key). One formation key: it verifies, but it is addressed to vehicle 2, so vehicle 1 ignores it."""
    for v2_key, counter in ((OTHER, "signing_bad_signature"), (KEY, "not_for_us")):
        rig = Rig(signing=sig.LinkSigning(KEY, 0), on_release=lambda: True)  # vehicle 1's link, with a hook
        try:
            station = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            sig.LinkSigning(v2_key, 1).sign_outgoing(station)
            for_v2 = mavlink.MAVLink_command_long_message(2, 1, mavlink.MAV_CMD_DO_GRIPPER, 0, 1, 0, 0, 0, 0, 0, 0)
            frame = for_v2.pack(station)
            attacker = Client(rig.link.address)
            before = rig.link.stats()[counter]
            attacker.raw(frame)
            rig.run(0.1)
            rig.run(0.3)  # telemetry streams at 10-20 Hz: an attacker taken for a ground station would get some
            attacker.poll()
            assert rig.link.stats()[counter] - before == 1 and not rig.link.released and not attacker.got
        finally:
            rig.close()


def sig_packer(key: bytes) -> mavlink.MAVLink:
    p = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sig.LinkSigning(key, 1).sign_outgoing(p)
    return p


def forged_timestamp(frame: bytes) -> bytes:
    """``frame`` with its timestamp set years ahead and its signature left as it was (now wrong)."""
    f = bytearray(frame)
    f[-12:-6] = (2**47).to_bytes(6, "little")
    return bytes(f)


def test_unsigned_link_still_takes_unsigned_ground_stations() -> None:
    """Signing off (the default): nothing changes for QGroundControl and the tools that do not sign."""
    rig = Rig()
    try:
        c = rig.client()
        c.send(mavlink.MAVLink_param_set_message(SYSID, 1, b"UDE_EPS", 2.0, REAL32))
        rig.until(lambda: bool(c.of("PARAM_VALUE")))
        assert _eps(rig) == 2.0 and rig.link.stats()["signing_accepted"] == 0
        assert not math.isnan(rig.t)
    finally:
        rig.close()


@pytest.mark.parametrize("signing_on", [True, False])
def test_no_key_reaches_a_tlog(tmp_path, signing_on: bool) -> None:
    """SETUP_SIGNING carries a key: it is refused on a network link and never recorded, signing on or off;
    the link's own key appears nowhere in its tlog."""
    from mavlink_bridge.tlog import TlogWriter

    path = tmp_path / "gcs.tlog"
    rig = Rig(signing=sig.LinkSigning(KEY, 0) if signing_on else None, tlog=TlogWriter(path))
    try:
        c = signed_client(rig, KEY) if signing_on else rig.client()
        c.send(mavlink.MAVLink_setup_signing_message(SYSID, 1, list(OTHER), 0))
        c.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        rig.run(0.5)
        assert rig.link.stats()["signing_setup_signing"] == (1 if signing_on else 0)
    finally:
        rig.close()
    data = path.read_bytes()
    assert len(data) > 1000  # telemetry was recorded
    assert OTHER not in data and KEY not in data
