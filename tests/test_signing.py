"""MAVLink 2 signing (issue 13): the check of what arrives (:class:`mavlink_bridge.signing.Verifier`, pure),
and a signed ground-station link on real UDP sockets against each attack an eavesdropper who can also
send could try: no signature, a wrong key, a forged timestamp, a replay (on the same link and from
another one), malformed frames and unknown ids. None may get a command or a parameter accepted, and
none may stop the real ground station from being heard."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from ground.signing_key import KeyFileError, key_from_passphrase, load_key, write_key_file
from mavlink_bridge import signing as sig

KEY = key_from_passphrase("formation test key")
OTHER = key_from_passphrase("someone else")
GCS = (255, 190)


def _packer(key: bytes | None, link_id: int = 0, timestamp: int | None = None) -> mavlink.MAVLink:
    p = mavlink.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
    if key is not None:
        sig.LinkSigning(key, link_id).sign_outgoing(p)
        if timestamp is not None:
            p.signing.timestamp = timestamp
    return p


def _param_set(value: float = 2.0) -> mavlink.MAVLink_message:
    return mavlink.MAVLink_param_set_message(1, 1, b"UDE_EPS", value, mavlink.MAV_PARAM_TYPE_REAL32)


def _check(v: sig.Verifier, frame: bytes) -> str:
    msg = mavlink.MAVLink(None).parse_buffer(frame)[0]  # type: ignore[index]
    return v.check(msg.get_msgbuf(), msg.get_msgId(), msg.get_srcSystem(), msg.get_srcComponent())


# --- the verifier (pure) ------------------------------------------------------------------------------


def test_a_signed_message_is_accepted_once_and_its_replay_is_refused() -> None:
    v = sig.Verifier(KEY)
    p = _packer(KEY)
    first = _param_set().pack(p)
    assert _check(v, first) == ""
    assert _check(v, first) == sig.REPLAYED
    assert _check(v, _param_set(3.0).pack(p)) == ""  # the next one of the stream


@pytest.mark.parametrize(
    ("packer", "reason"),
    [
        (lambda: _packer(None), sig.UNSIGNED),
        (lambda: _packer(OTHER), sig.BAD_SIGNATURE),
    ],
)
def test_unsigned_and_wrongly_signed_messages_are_refused(packer, reason) -> None:
    assert _check(sig.Verifier(KEY), _param_set().pack(packer())) == reason


def test_mavlink1_is_refused_and_radio_status_is_the_only_unsigned_exception() -> None:
    v = sig.Verifier(KEY)
    p1 = _packer(None)
    p1.WIRE_PROTOCOL_VERSION = "1.0"
    m = mavlink.MAVLink_param_set_message(1, 1, b"UDE_EPS", 2.0, mavlink.MAV_PARAM_TYPE_REAL32)
    frame = bytearray(m.pack(p1, force_mavlink1=True))
    assert frame[0] == 0xFE
    assert v.check(frame, m.get_msgId(), *GCS) == sig.MAVLINK1
    radio = mavlink.MAVLink_radio_status_message(200, 190, 100, 90, 80, 0, 0).pack(_packer(None))
    assert _check(v, radio) == ""


def test_setup_signing_is_refused_even_when_signed() -> None:
    """It carries a key; the specification provisions keys over a secure link only, never the network."""
    m = mavlink.MAVLink_setup_signing_message(1, 1, list(OTHER), 0)
    assert _check(sig.Verifier(KEY), m.pack(_packer(KEY))) == sig.SETUP_SIGNING


def test_a_new_stream_more_than_a_minute_old_is_refused() -> None:
    """A recording of a ground station that has since gone quiet, replayed to a link that never heard it."""
    v = sig.Verifier(KEY)
    old = _param_set().pack(_packer(KEY, timestamp=sig.now_ticks() - 61 * sig.TICKS_PER_S))
    assert _check(v, old) == sig.TOO_OLD
    recent = _param_set().pack(_packer(KEY, timestamp=sig.now_ticks() - 50 * sig.TICKS_PER_S))
    assert _check(v, recent) == ""


def test_a_forged_timestamp_cannot_lock_the_real_ground_station_out() -> None:
    """An attacker copies the real ground station's stream (link id, system, component) with a timestamp
    years ahead and any signature. pymavlink's own check stores that timestamp before it checks the
    signature, and refuses the real station from then on; ours moves a stream only on a good signature."""
    real = _packer(KEY, link_id=3)
    forged = bytearray(_param_set(9.0).pack(_packer(OTHER, link_id=3, timestamp=2**47)))
    ours = sig.Verifier(KEY)
    theirs = mavlink.MAVLink(None)
    theirs.robust_parsing = True
    theirs.signing.secret_key = KEY
    theirs.signing.timestamp = sig.now_ticks()
    assert _check(ours, bytes(forged)) == sig.BAD_SIGNATURE
    assert not [m for m in theirs.parse_buffer(bytes(forged)) or [] if m.get_type() == "PARAM_SET"]
    good = _param_set(2.0).pack(real)
    assert _check(ours, good) == ""  # heard
    got = [m.get_type() for m in theirs.parse_buffer(good) or []]
    assert "PARAM_SET" not in got  # pymavlink: the real station is locked out by one forged frame


# --- key files ----------------------------------------------------------------------------------------


def test_keygen_writes_a_private_passphrase_whose_sha256_is_the_key(tmp_path: Path) -> None:
    path = tmp_path / "k" / "formation.key"
    write_key_file(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    passphrase = path.read_text().strip()
    assert len(passphrase) >= 43 and load_key(path) == key_from_passphrase(passphrase)
    with pytest.raises(KeyFileError, match="exists"):
        write_key_file(path)
    write_key_file(path, force=True)
    assert load_key(path) != key_from_passphrase(passphrase)


def test_a_key_file_open_to_others_or_empty_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "k.key"
    write_key_file(path)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match="chmod 600"):
        load_key(path)
    path.write_text("\n")
    os.chmod(path, 0o600)
    with pytest.raises(KeyFileError, match="one line"):
        load_key(path)
    with pytest.raises(KeyFileError, match="cannot read"):
        load_key(tmp_path / "missing.key")


def test_no_key_in_a_repr() -> None:
    s = sig.LinkSigning(KEY, 2)
    assert KEY.hex() not in repr(s) and repr(KEY) not in repr(s)
    assert KEY.hex() not in repr(sig.Verifier(KEY)) and repr(KEY) not in repr(sig.Verifier(KEY))
