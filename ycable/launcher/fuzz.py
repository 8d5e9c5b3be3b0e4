"""Malformed inputs for every input of a run (issue 13's fuzzing), seeded: the same seed, the same bytes.

* :class:`MavlinkFuzzer`: datagrams for the UDP links (and chunks for the HIL TCP stream): random bytes;
  every message of the dialect with random fields (NaN, inf, extremes, random targets and ids, valid
  CRC, so they reach the handlers); such frames with bits flipped, truncated, with a length that lies,
  an unknown message id, MAVLink 1 framing, or a signature block of garbage.
* :class:`PeerFuzzer`: Zenoh payloads that the peer-packet codec must refuse: random bytes, valid
  packets cut short or lengthened, with a wrong magic, version or vehicle id, a non-finite field, or
  an old sequence number. (A *well-formed* packet from a stranger is not malformed: that is the
  forgery the Zenoh access control stops; docs/security.md.)

A pool of frames is built once; :meth:`next` then mutates them cheaply, so a sender is not slower than
the links it feeds.
"""

from __future__ import annotations

import math
import random
import struct

from pymavlink.dialects.v20 import common as mavlink

from ground.peer_packet import PeerPacket
from zenoh_link.codec import encode

SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1.0, -1.0, 1e38, -1e38, 1e-45, 3.4e38)
INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
              "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-(2**63), 2**63 - 1),
              "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}  # fmt: skip
POOL_SIZE = 4000
KINDS = ("random bytes", "random message", "bit flips", "truncated", "length lie", "unknown id", "mavlink1",
         "garbage signature")  # fmt: skip


def _value(rng: random.Random, ftype: str) -> float | int:
    if ftype in ("float", "double"):
        return rng.choice(SPECIAL_FLOATS) if rng.random() < 0.3 else rng.uniform(-1e6, 1e6)
    lo, hi = INT_RANGES[ftype]
    return rng.choice((lo, hi, 0, 1)) if rng.random() < 0.3 else rng.randint(lo, hi)


def random_message(rng: random.Random, msg_id: int | None = None) -> mavlink.MAVLink_message:
    """A message of the common dialect with random field values (id random unless given)."""
    cls = mavlink.mavlink_map[rng.choice(list(mavlink.mavlink_map)) if msg_id is None else msg_id]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values: list[object] = []
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths[name]
        if ftype == "char":
            values.append(bytes(rng.randrange(32, 127) for _ in range(rng.randint(0, max(n, 1)))))
        elif n:
            values.append([_value(rng, ftype) for _ in range(n)])
        else:
            values.append(_value(rng, ftype))
    return cls(*values)


def _pack(msg: mavlink.MAVLink_message, rng: random.Random, mavlink1: bool = False) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=rng.randint(0, 255), srcComponent=rng.randint(0, 255))
    mav.seq = rng.randint(0, 255)
    try:
        return bytes(msg.pack(mav, force_mavlink1=mavlink1))
    except (struct.error, OverflowError, ValueError):  # a random value the wire format cannot hold
        return b""


class MavlinkFuzzer:
    """Malformed MAVLink datagrams (module docstring), seeded."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.pool: list[bytes] = []
        while len(self.pool) < POOL_SIZE:
            frame = _pack(random_message(self.rng), self.rng)
            if frame:
                self.pool.append(frame)
        self.counts = dict.fromkeys(KINDS, 0)

    def next(self) -> bytes:
        rng = self.rng
        kind = KINDS[rng.randrange(len(KINDS))]
        self.counts[kind] += 1
        frame = bytearray(self.pool[rng.randrange(len(self.pool))])
        if kind == "random bytes":
            return rng.randbytes(rng.randint(1, 300))
        if kind == "random message":
            return bytes(frame)
        if kind == "bit flips":
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(frame))
                frame[i] ^= 1 << rng.randrange(8)
            return bytes(frame)
        if kind == "truncated":
            return bytes(frame[: rng.randrange(1, len(frame))])
        if kind == "length lie":
            frame[1] = rng.randrange(256)
            return bytes(frame)
        if kind == "unknown id":
            frame[7:10] = rng.randrange(0x10000, 0x1000000).to_bytes(3, "little")
            return bytes(frame)
        if kind == "mavlink1":
            one = _pack(random_message(rng, rng.choice(MAVLINK1_IDS)), rng, mavlink1=True)
            return one or bytes(frame)
        frame[2] |= 0x01  # signed, with 13 bytes of garbage where the signature goes
        return bytes(frame) + rng.randbytes(13)


MAVLINK1_IDS = [i for i in mavlink.mavlink_map if i < 256]


class PeerFuzzer:
    """Zenoh payloads the codec must refuse on vehicle ``vid``'s key (module docstring), seeded."""

    def __init__(self, seed: int, vid: int) -> None:
        self.rng = random.Random(seed)
        self.vid = vid
        self.valid = bytearray(encode(PeerPacket(vehicle_id=vid, seq=0)))

    def next(self) -> bytes:
        rng, v = self.rng, bytearray(self.valid)
        k = rng.randrange(7)
        if k == 0:
            return rng.randbytes(rng.randint(0, 2 * len(v)))
        if k == 1:
            return bytes(v[: rng.randrange(len(v))])
        if k == 2:
            return bytes(v) + rng.randbytes(rng.randint(1, 20))
        if k == 3:
            v[0] ^= 0xFF  # magic
            return bytes(v)
        if k == 4:
            v[2] = (v[2] + rng.randint(1, 255)) % 256  # version
            return bytes(v)
        if k == 5:
            v[3] = rng.choice([x for x in range(256) if x != self.vid])  # vehicle id of the other key
            return bytes(v)
        p = PeerPacket(vehicle_id=self.vid, seq=-1000 - rng.randrange(1000))  # old: never newer than the real one
        p.xi[rng.randrange(4)] = rng.choice((math.nan, math.inf, -math.inf))
        return encode(p)
