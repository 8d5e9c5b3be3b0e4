"""MAVLink 2 message signing (the MAVLink signing specification): the check of what arrives and the
signing of what leaves. The keys and their files are :mod:`ground.signing_key`'s; nothing here logs,
prints or repr()s a key.

**What arrives** (:class:`Verifier`, one per link). A message is accepted when it is MAVLink 2, signed,
its signature is right for the key, and its timestamp is newer than the last accepted one of its
stream (link id, system id, component id); a stream not seen before may start at most one minute
behind this link's timestamp (the specification's rule). Otherwise it is refused with a reason,
counted, and goes no further: no handler, no tlog, and its sender does not become a known ground
station. The only unsigned messages accepted are the ones the specification lets a system accept
(RADIO_STATUS, from radios that cannot sign); SETUP_SIGNING, which carries a key, is refused on every
network link (the specification provisions keys over a secure link such as USB only).

Unlike pymavlink's own check, a stream's timestamp moves only on a message whose signature verified:
pymavlink stores the timestamp of *any* frame before it checks the signature, so one forged frame
with a timestamp years ahead makes every later message of the real ground station "old", and it is
not heard again (tests/test_signing.py shows it).

**What leaves** (:func:`sign_outgoing`): pymavlink's packer signs with the key, this link's id and a
timestamp that follows the wall clock (10 us since 2015-01-01 UTC) and never goes back.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from ground.signing_key import KEY_LEN, load_key

SIG_LEN = 6  # the signature proper: the first 48 bits of the SHA-256
SIG_BLOCK_LEN = 13  # link id (1), timestamp (6), signature (6)
STX_V2 = 0xFD
INCOMPAT_SIGNED = 0x01
HEADER_LEN_V2 = 10
EPOCH_2015_S = 1420070400.0  # 2015-01-01 00:00:00 UTC, the signing timestamp's origin
TICKS_PER_S = 100_000  # the timestamp's unit: 10 us
NEW_STREAM_WINDOW = 60 * TICKS_PER_S  # a new stream may start at most a minute behind our timestamp
ALLOW_UNSIGNED = frozenset({mavlink.MAVLINK_MSG_ID_RADIO_STATUS})
# refusal reasons, each a counter in the link's stats ("signing_" + reason)
UNSIGNED, BAD_SIGNATURE, REPLAYED, TOO_OLD, MAVLINK1, SETUP_SIGNING = (
    "unsigned", "bad_signature", "replayed", "too_old", "mavlink1", "setup_signing",
)  # fmt: skip
REASONS = (UNSIGNED, BAD_SIGNATURE, REPLAYED, TOO_OLD, MAVLINK1, SETUP_SIGNING)
STATS = tuple(f"signing_{r}" for r in REASONS) + ("signing_accepted",)


def now_ticks() -> int:
    """The wall clock as a signing timestamp: 10 us units since 2015-01-01 UTC."""
    return int((time.time() - EPOCH_2015_S) * TICKS_PER_S)


def frame_signature(key: bytes, frame: bytes | bytearray) -> bytes:
    """The 6-byte signature of a signed MAVLink 2 frame (everything before the signature, key first)."""
    return hashlib.sha256(key + bytes(frame[:-SIG_LEN])).digest()[:SIG_LEN]


@dataclass
class Verifier:
    """The incoming check of one link (module docstring). ``check`` is pure bookkeeping: no I/O."""

    key: bytes = field(repr=False)
    allow_unsigned: frozenset[int] = ALLOW_UNSIGNED
    timestamp: int = field(default_factory=now_ticks)  # this link's signing time, never backwards
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise ValueError(f"a MAVLink signing key is {KEY_LEN} bytes, got {len(self.key)}")

    def check(self, frame: bytes | bytearray, msg_id: int, src_system: int, src_component: int) -> str:
        """'' if the message may be handled, else the reason it is refused (one of REASONS)."""
        if msg_id == mavlink.MAVLINK_MSG_ID_SETUP_SIGNING:
            return SETUP_SIGNING
        signed = len(frame) > HEADER_LEN_V2 + SIG_BLOCK_LEN and frame[0] == STX_V2 and frame[2] & INCOMPAT_SIGNED
        if not signed:
            if msg_id in self.allow_unsigned:
                return ""
            return MAVLINK1 if frame and frame[0] != STX_V2 else UNSIGNED
        if not hmac.compare_digest(frame_signature(self.key, frame), bytes(frame[-SIG_LEN:])):
            return BAD_SIGNATURE
        link_id = frame[-SIG_BLOCK_LEN]
        stamp = int.from_bytes(frame[-SIG_BLOCK_LEN + 1 : -SIG_LEN], "little")
        stream = (link_id, src_system, src_component)
        last = self.streams.get(stream)
        if last is not None and stamp <= last:
            return REPLAYED
        self.timestamp = max(self.timestamp, now_ticks())
        if last is None and stamp + NEW_STREAM_WINDOW < self.timestamp:
            return TOO_OLD
        self.streams[stream] = stamp
        self.timestamp = max(self.timestamp, stamp)
        return ""


@dataclass(frozen=True)
class LinkSigning:
    """Signing of one link: its key and its link id (the channel number in each signature it sends)."""

    key: bytes = field(repr=False)
    link_id: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise ValueError(f"a MAVLink signing key is {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"link_id must be 0..255, got {self.link_id}")

    def verifier(self) -> Verifier:
        return Verifier(self.key)

    def sign_outgoing(self, packer: mavlink.MAVLink) -> None:
        """Make ``packer`` sign what it packs (call ``advance`` before each pack)."""
        packer.signing.secret_key = self.key
        packer.signing.link_id = self.link_id
        packer.signing.sign_outgoing = True
        packer.signing.timestamp = now_ticks()


def advance(packer: mavlink.MAVLink) -> None:
    """Bring a signing packer's timestamp up to the wall clock (pymavlink only adds 1 per message)."""
    packer.signing.timestamp = max(packer.signing.timestamp, now_ticks())


def link_signing(key_file: str, link_id: int) -> LinkSigning | None:
    """The signing of a link whose config names ``key_file`` ('' : signing off, None)."""
    return LinkSigning(load_key(key_file), link_id) if key_file else None
