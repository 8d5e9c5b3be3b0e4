"""Versioned, compact binary encoding of :class:`~flightstack.peer.PeerPacket` (pure, no I/O).

Any byte transport (Zenoh in SITL and flight) carries exactly what the in-process bus carries: every
number goes as float64, so a packet decodes bit for bit to the one that was encoded.

Layout, little-endian, no padding, ``PACKET_SIZE`` = 182 bytes (version 2 added ``status``, version 3
the frame: ``frame_kind``, ``frame_origin``, ``frame_accuracy_m``)::

    offset  size  type     field
    0       2     bytes    magic b"YC"
    2       1     u8       version (``VERSION`` = 3)
    3       1     u8       vehicle_id (1 or 2)
    4       8     i64      seq (position-loop tick, -1 for the initial packet)
    12      8     f64      t_s (simulated time, s)
    20      32    4 x f64  xi = [psi, x, y, z]
    52      32    4 x f64  xi_dot
    84      32    4 x f64  u_t (tracking term)
    116     24    3 x f64  formation_size = [L_d, L_d', L_d'']
    140     1     u8       status (``ground.peer_packet.STATUS_*`` bits)
    141     1     u8       frame_kind (``ground.peer_packet.FRAME_*``)
    142     24    3 x f64  frame_origin = [lat deg, lon deg, alt m] (FRAME_GPS), else zeros
    166     16    2 x f64  frame_accuracy_m = [horizontal, vertical] of the sender's position

:func:`decode` checks, in this order, and raises :class:`PacketError` with ``reason``:
``"truncated"`` (shorter than the header or than ``PACKET_SIZE``), ``"bad_magic"``, ``"version"``,
``"length"`` (longer than ``PACKET_SIZE``), ``"vehicle_id"`` (not 1 or 2), ``"non_finite"`` (NaN or
inf in any float), ``"frame"`` (an unknown frame kind, a negative accuracy, a FRAME_GPS origin off the
globe: :func:`ground.peer_packet.frame_problem`). Magic and version are checked before the length so a
packet of a future version is reported as such, not as a length error. :func:`encode` does not
validate (like the in-process bus, validation is the receiver's job); it only fails if a field does not
fit the layout.
"""

from __future__ import annotations

import math
import struct

from ground.peer_packet import PeerPacket, frame_problem

MAGIC = b"YC"
VERSION = 3
_HEADER = struct.Struct("<2sB")  # magic, version: readable whatever the rest of the packet is
_PACKET = struct.Struct("<2sBBqd15dBB5d")
PACKET_SIZE = _PACKET.size  # 182
_N_FLOATS = 16  # t_s and the 15 array entries
_FIRST_FLOAT = 4  # index of t_s in the unpacked tuple
_FRAME = 21  # index of frame_kind; its 5 floats follow

REASONS = ("truncated", "bad_magic", "version", "vehicle_id", "non_finite", "length", "frame")


class PacketError(ValueError):
    """A received byte string is not a usable packet; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(packet: PeerPacket) -> bytes:
    """The ``PACKET_SIZE`` bytes of ``packet`` (arrays must have 4, 4, 4 and 3 entries)."""
    xi, xd, ut, fs = packet.xi, packet.xi_dot, packet.u_t, packet.formation_size
    fo, fa = packet.frame_origin, packet.frame_accuracy_m
    return _PACKET.pack(
        MAGIC, VERSION, packet.vehicle_id, packet.seq, packet.t_s,
        xi[0], xi[1], xi[2], xi[3], xd[0], xd[1], xd[2], xd[3],
        ut[0], ut[1], ut[2], ut[3], fs[0], fs[1], fs[2], packet.status,
        packet.frame_kind, fo[0], fo[1], fo[2], fa[0], fa[1],
    )  # fmt: skip


def decode(data: bytes | bytearray | memoryview, out: PeerPacket | None = None) -> PeerPacket:
    """The packet in ``data``, written into ``out`` when given (reused, not reallocated).

    ``out`` is left untouched when :class:`PacketError` is raised, so a bad packet never
    overwrites a good one.
    """
    n = len(data)
    if n < _HEADER.size:
        raise PacketError("truncated", f"{n} bytes")
    magic, version = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("bad_magic", repr(magic))
    if version != VERSION:
        raise PacketError("version", f"got {version}, expected {VERSION}")
    if n < PACKET_SIZE:
        raise PacketError("truncated", f"{n} of {PACKET_SIZE} bytes")
    if n > PACKET_SIZE:
        raise PacketError("length", f"{n} bytes, expected {PACKET_SIZE}")
    v = _PACKET.unpack(data)
    vid = v[2]
    if vid != 1 and vid != 2:
        raise PacketError("vehicle_id", str(vid))
    for i in range(_FIRST_FLOAT, _FIRST_FLOAT + _N_FLOATS):
        if not math.isfinite(v[i]):
            raise PacketError("non_finite", f"field {i - _FIRST_FLOAT} is {v[i]}")
    for i in range(_FRAME + 1, _FRAME + 6):
        if not math.isfinite(v[i]):
            raise PacketError("non_finite", f"frame field {i - _FRAME - 1} is {v[i]}")
    why = frame_problem(v[_FRAME], v[_FRAME + 1 : _FRAME + 4], v[_FRAME + 4 : _FRAME + 6])
    if why:
        raise PacketError("frame", why)
    if out is None:
        out = PeerPacket()
    out.vehicle_id = vid
    out.seq = v[3]
    out.t_s = v[4]
    xi, xd, ut, fs = out.xi, out.xi_dot, out.u_t, out.formation_size
    xi[0], xi[1], xi[2], xi[3] = v[5], v[6], v[7], v[8]
    xd[0], xd[1], xd[2], xd[3] = v[9], v[10], v[11], v[12]
    ut[0], ut[1], ut[2], ut[3] = v[13], v[14], v[15], v[16]
    fs[0], fs[1], fs[2] = v[17], v[18], v[19]
    out.status = v[20]
    out.frame_kind = v[_FRAME]
    fo, fa = out.frame_origin, out.frame_accuracy_m
    fo[0], fo[1], fo[2] = v[22], v[23], v[24]
    fa[0], fa[1] = v[25], v[26]
    return out
