"""The PeerPacket wire format: exact float64 round trip and every corruption rejected with its reason."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from ground.peer_packet import FRAME_GPS, FRAME_MOCAP, PeerPacket
from zenoh_link.codec import MAGIC, PACKET_SIZE, REASONS, VERSION, PacketError, decode, encode

FIELDS = ("xi", "xi_dot", "u_t", "formation_size")
SIZES = (4, 4, 4, 3)

finite = st.floats(allow_nan=False, allow_infinity=False)  # includes -0.0, subnormals, +-max


@st.composite
def packets(draw: st.DrawFn) -> PeerPacket:
    return PeerPacket(
        vehicle_id=draw(st.sampled_from((1, 2))),
        seq=draw(st.integers(-(2**63), 2**63 - 1)),
        t_s=draw(finite),
        status=draw(st.integers(0, 255)),
        **{
            name: np.array(draw(st.lists(finite, min_size=n, max_size=n)))
            for name, n in zip(FIELDS, SIZES, strict=True)
        },
    )


def sample_packet(vid: int = 1, seq: int = 7) -> PeerPacket:
    return PeerPacket(
        vid, seq, 0.14, np.array([0.1, 1.0, -2.0, -3.5]), np.array([0.0, 0.5, 0.25, -0.125]),
        np.array([1e-3, -2e-3, 3e-3, 9.81]), np.array([1.2, 0.01, -0.002]),
    )  # fmt: skip


def reason_of(data: bytes) -> str:
    with pytest.raises(PacketError) as e:
        decode(data)
    assert e.value.reason in REASONS
    return e.value.reason


def assert_same(a: PeerPacket, b: PeerPacket) -> None:
    assert (a.vehicle_id, a.seq, a.status) == (b.vehicle_id, b.seq, b.status)
    assert a.t_s == b.t_s and a.frame_kind == b.frame_kind
    for name in (*FIELDS, "frame_origin", "frame_accuracy_m"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


@given(packets())
def test_round_trip_is_exact(p: PeerPacket) -> None:
    data = encode(p)
    assert len(data) == PACKET_SIZE
    q = decode(data)
    assert_same(p, q)
    assert encode(q) == data  # bit for bit, signed zeros included


def test_layout_matches_the_docstring() -> None:
    p = sample_packet(vid=2, seq=-1)
    p.status = 0b1101
    data = encode(p)
    p.frame_kind = FRAME_GPS
    p.frame_origin[:] = (47.397742, 8.545594, 489.4)
    p.frame_accuracy_m[:] = (0.012, 0.03)
    data = encode(p)
    assert PACKET_SIZE == 182
    assert data[:2] == MAGIC and data[2] == VERSION == 3 and data[3] == 2
    assert data[140] == 0b1101 and data[141] == FRAME_GPS
    assert struct.unpack_from("<3d", data, 142) == tuple(p.frame_origin)
    assert struct.unpack_from("<2d", data, 166) == tuple(p.frame_accuracy_m)
    assert struct.unpack_from("<q", data, 4)[0] == -1
    assert struct.unpack_from("<d", data, 12)[0] == p.t_s
    offsets = (20, 52, 84, 116)
    for name, n, off in zip(FIELDS, SIZES, offsets, strict=True):
        assert struct.unpack_from(f"<{n}d", data, off) == tuple(getattr(p, name)), name


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = encode(sample_packet())
    assert_same(decode(bytearray(data)), sample_packet())
    assert_same(decode(memoryview(data)), sample_packet())


def test_every_truncation_is_rejected() -> None:
    data = encode(sample_packet())
    for n in range(PACKET_SIZE):
        assert reason_of(data[:n]) == "truncated", n


@pytest.mark.parametrize("extra", [b"\x00", b"x" * 10, b"\x00" * PACKET_SIZE])
def test_extra_bytes_are_rejected(extra: bytes) -> None:
    assert reason_of(encode(sample_packet()) + extra) == "length"


@pytest.mark.parametrize("magic", [b"XC", b"yc", b"CY", b"\x00\x00"])
def test_bad_magic_is_rejected(magic: bytes) -> None:
    assert reason_of(magic + encode(sample_packet())[2:]) == "bad_magic"


@pytest.mark.parametrize("version", [0, 1, 2, 4, 255])
def test_wrong_version_is_rejected(version: int) -> None:
    data = bytearray(encode(sample_packet()))
    data[2] = version
    assert reason_of(bytes(data)) == "version"
    # a packet of another version is reported as such, whatever its length
    assert reason_of(bytes(data) + b"future field") == "version"
    assert reason_of(bytes(data[:20])) == "version"


@pytest.mark.parametrize("vid", [0, 3, 255])
def test_unknown_vehicle_id_is_rejected(vid: int) -> None:
    data = bytearray(encode(sample_packet()))
    data[3] = vid
    assert reason_of(bytes(data)) == "vehicle_id"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_in_any_field_is_rejected(bad: float) -> None:
    # encode does not validate (the receiver does), so a corrupt packet can be built with it
    p = sample_packet()
    p.t_s = bad
    assert reason_of(encode(p)) == "non_finite"
    for name, n in zip(FIELDS, SIZES, strict=True):
        for i in range(n):
            p = sample_packet()
            getattr(p, name)[i] = bad
            assert reason_of(encode(p)) == "non_finite", (name, i)


def test_decode_into_out_reuses_the_object() -> None:
    out = PeerPacket()
    arrays = [getattr(out, name) for name in FIELDS]
    for vid, seq in ((1, -1), (2, 0), (1, 12345)):
        p = sample_packet(vid, seq)
        p.xi += seq
        got = decode(encode(p), out)
        assert got is out
        assert all(getattr(out, name) is arr for name, arr in zip(FIELDS, arrays, strict=True))  # no new arrays
        assert_same(out, p)


def test_failed_decode_leaves_out_untouched() -> None:
    out = decode(encode(sample_packet(seq=3)))
    p = sample_packet(seq=4)
    p.u_t[2] = math.nan
    with pytest.raises(PacketError):
        decode(encode(p), out)
    assert_same(out, sample_packet(seq=3))


def test_packet_error_is_a_value_error_with_reason() -> None:
    with pytest.raises(ValueError) as e:
        decode(b"")
    assert isinstance(e.value, PacketError) and e.value.reason == "truncated"


def test_the_frame_fields_round_trip() -> None:
    p = sample_packet()
    p.frame_kind, p.frame_accuracy_m[:] = FRAME_MOCAP, (0.005, 0.005)
    assert_same(decode(encode(p)), p)
    p.frame_kind, p.frame_origin[:] = FRAME_GPS, (-33.9, 151.2, 12.5)
    assert_same(decode(encode(p)), p)


@pytest.mark.parametrize(
    ("kind", "origin", "accuracy", "reason"),
    [
        (3, (0.0, 0.0, 0.0), (0.0, 0.0), "frame"),  # unknown frame kind
        (FRAME_MOCAP, (0.0, 0.0, 0.0), (-0.01, 0.0), "frame"),  # a negative accuracy
        (FRAME_GPS, (91.0, 8.5, 400.0), (0.5, 0.8), "frame"),  # an origin off the globe
        (FRAME_GPS, (47.0, 181.0, 400.0), (0.5, 0.8), "frame"),
        (FRAME_GPS, (47.0, 8.5, math.nan), (0.5, 0.8), "non_finite"),
        (FRAME_GPS, (47.0, 8.5, 400.0), (math.inf, 0.8), "non_finite"),
    ],
)
def test_a_bad_frame_is_rejected_and_leaves_the_last_packet(
    kind: int, origin: tuple[float, ...], accuracy: tuple[float, ...], reason: str
) -> None:
    p = sample_packet()
    p.frame_kind = kind
    p.frame_origin[:] = origin
    p.frame_accuracy_m[:] = accuracy
    assert not p.is_valid()
    out = sample_packet(seq=3)
    assert reason_of(encode(p)) == reason
    with pytest.raises(PacketError):
        decode(encode(p), out)
    assert_same(out, sample_packet(seq=3))
