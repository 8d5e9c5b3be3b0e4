"""Tests of the lockstep codec (:mod:`mavlink_bridge.hil_codec`) against pymavlink, pure logic.

Encoders: for random and edge inputs, each frame is byte for byte what the pymavlink builder of
:mod:`mavlink_bridge.hil` packs with the same sequence number and ids (or both raise the same error), and a
fresh pymavlink parser decodes it. Parser: on random streams of hot frames, cold frames, MAVLink 1, signed
and corrupted frames and garbage, cut into random chunks, :class:`FrameParser` returns chunk for chunk what
pymavlink's robust ``parse_buffer`` returns, with the same field values, bytes and counters. The plant's use
of the codec: its payload truth is the same bytes as before, and its actuator answers are taken or rejected
as before.
"""

from __future__ import annotations

import math
import random
import socket
import struct
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from ground.geodesy import geodetic_from_ned
from ground.kinematics import quat_from_euler
from mavlink_bridge import hil
from mavlink_bridge.hil_codec import (
    HOT_MESSAGE_IDS,
    MODE_ARMED,
    MODE_DISARMED,
    FrameParser,
    HilFrames,
    HotMessage,
    hil_state_quaternion_fields,
)
from mavlink_bridge.tlog import TlogWriter
from sim_plant.server import PlantServer, VehicleLink

HOT_CLASSES = [
    mavlink.MAVLink_hil_sensor_message,
    mavlink.MAVLink_odometry_message,
    mavlink.MAVLink_hil_state_quaternion_message,
    mavlink.MAVLink_hil_actuator_controls_message,
    mavlink.MAVLink_named_value_float_message,
]
SIGNING_KEY = bytes(range(32))
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # numpy, on both sides


# -- helpers: the pymavlink reference ------------------------------------------------------------------------------
def sender(seq: int = 0, sysid: int = 1, compid: int = 1) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    return mav


def pymavlink_frame(msg: mavlink.MAVLink_message, mav: mavlink.MAVLink) -> bytes:
    """What MavlinkStream._pack sends: pack with mav's sequence number, then advance it."""
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return buf


def outcome(fn: Callable[[], bytes]) -> bytes | type[BaseException]:
    """The bytes, or the type of the error raised (both sides must raise alike on values they cannot send)."""
    try:
        return fn()
    except (ValueError, OverflowError, struct.error) as exc:
        return type(exc)


def encoded(name: str, args: tuple, seq: int, sysid: int, compid: int) -> Callable[[], bytes]:
    def run() -> bytes:
        frames = HilFrames(sender(seq, sysid, compid))
        frames.reset()
        getattr(frames, name)(*args)
        assert len(frames) == 1
        return bytes(frames.view())

    return run


def built(builder: Callable[..., mavlink.MAVLink_message], args: tuple, seq: int, sysid: int, compid: int):
    return lambda: pymavlink_frame(builder(*args), sender(seq, sysid, compid))


def assert_same_frame(name: str, args: tuple, seq: int = 7, sysid: int = 1, compid: int = 1) -> None:
    builder = getattr(hil, name)
    ours = outcome(encoded(name, args, seq, sysid, compid))
    theirs = outcome(built(builder, args, seq, sysid, compid))
    assert ours == theirs, f"{name}{args}: {ours!r} != {theirs!r}"


def same_value(a: object, b: object) -> bool:
    """Equal, with floats compared bit for bit (NaN, -0.0) and lists and tuples element-wise; types must match."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        return struct.pack("<d", a) == struct.pack("<d", b)  # type: ignore[arg-type]
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b, strict=True))  # type: ignore[arg-type]
    return a == b


def assert_same_message(ours: object, ref: mavlink.MAVLink_message) -> None:
    """Same type, header, bytes and every field of pymavlink's message."""
    assert ours.get_type() == ref.get_type()  # type: ignore[attr-defined]
    assert bytes(ours.get_msgbuf()) == bytes(ref.get_msgbuf())  # type: ignore[attr-defined]
    for getter in ("get_msgId", "get_seq", "get_srcSystem", "get_srcComponent", "get_signed"):
        assert getattr(ours, getter)() == getattr(ref, getter)(), getter
    for name in ref.get_fieldnames():
        assert same_value(getattr(ours, name), getattr(ref, name)), (ref.get_type(), name)
    if isinstance(ours, HotMessage):
        assert ours.get_fieldnames() == ref.get_fieldnames()
    else:
        assert type(ours) is type(ref)
        assert ours.get_link_id() == ref.get_link_id()


# -- encoders: byte for byte ---------------------------------------------------------------------------------------
finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)
anyfloat = st.floats(allow_nan=True, allow_infinity=True)  # includes values beyond float32: both must raise
vec3 = st.lists(anyfloat, min_size=3, max_size=3).map(np.array)
vec3_finite = st.lists(finite, min_size=3, max_size=3).map(np.array)
time_us = st.integers(min_value=0, max_value=2**64 - 1) | st.just(0) | st.integers(min_value=0, max_value=10**9)
ids = st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))  # seq, sysid, compid


@settings(max_examples=1500, deadline=None)
@given(time_us, vec3, vec3, ids)
def test_hil_sensor_bytes_equal_pymavlink(t: int, accel: np.ndarray, gyro: np.ndarray, hdr: tuple) -> None:
    assert_same_frame("hil_sensor", (t, accel, gyro), *hdr)


@settings(max_examples=1500, deadline=None)
@given(time_us, vec3, vec3, vec3, vec3, ids)
def test_odometry_bytes_equal_pymavlink(t: int, pos, euler, vel, omega, hdr: tuple) -> None:  # noqa: ANN001
    assert_same_frame("odometry", (t, pos, euler, vel, omega), *hdr)


home = st.none() | st.tuples(st.floats(-80, 80), st.floats(-179, 179), st.floats(-100, 5000))
big = st.floats(min_value=-1e5, max_value=1e5) | anyfloat  # velocities/accelerations that clamp to int16


@settings(max_examples=1500, deadline=None)
@given(time_us, st.lists(finite, min_size=3, max_size=3).map(np.array), vec3, vec3,
       st.lists(big, min_size=3, max_size=3).map(np.array), st.lists(big, min_size=3, max_size=3).map(np.array),
       home, ids)  # fmt: skip
def test_hil_state_quaternion_bytes_equal_pymavlink(t: int, pos, euler, omega, vel, acc, home_, hdr) -> None:  # noqa: ANN001
    assert_same_frame("hil_state_quaternion", (t, pos, euler, omega, vel, acc, home_), *hdr)


@settings(max_examples=1500, deadline=None)
@given(time_us, st.lists(anyfloat, min_size=4, max_size=4).map(np.array), st.booleans(), ids)
def test_actuator_controls_bytes_equal_pymavlink(t: int, motors: np.ndarray, armed: bool, hdr: tuple) -> None:
    assert_same_frame("actuator_controls", (t, motors, armed), *hdr)


ascii_name = st.text(st.characters(min_codepoint=0, max_codepoint=127), min_size=1, max_size=10)
names = (
    ascii_name
    | st.text(st.characters(min_codepoint=32, max_codepoint=126), min_size=10, max_size=10)  # exactly char[10]
    | st.text(max_size=14)  # empty, longer than 10 bytes (cut), UTF-8 beyond ASCII
)
F32_EDGES = [0.0, -0.0, math.nan, -math.nan, math.inf, -math.inf, 3.4028234663852886e38, 3.4028235677973366e38,
             3.5e38, 1e300, -1e300, 1.401298464324817e-45, 1e-46]  # fmt: skip
nv_value = (anyfloat | st.sampled_from(F32_EDGES)).flatmap(
    lambda v: st.sampled_from([v, np.float64(v)]) if math.isfinite(v) and abs(v) < 1e38 else st.just(v)
)  # Python floats, numpy float64 too (the plant's values); beyond float32: both raise OverflowError
time_ms = st.integers(min_value=0, max_value=2**32 - 1) | st.sampled_from([0, 2**32 - 1, 2**32, -1])  # out of range


@settings(max_examples=1500, deadline=None)
@given(time_ms, names, nv_value, ids)
def test_named_value_bytes_equal_pymavlink(t: int, name: str, value: float, hdr: tuple) -> None:
    """Same bytes (trailing zeros of a short name or zero value cut), or the same error for a time beyond uint32
    or a value beyond float32."""
    assert_same_frame("named_value", (t, name, value), *hdr)


@settings(max_examples=1000, deadline=None)
@given(time_ms.filter(lambda t: 0 <= t < 2**32), st.binary(max_size=12), anyfloat, ids)
def test_named_value_decodes_like_pymavlink(t: int, raw: bytes, value: float, hdr: tuple) -> None:
    """Any char[10] bytes (embedded and trailing NULs, bytes beyond ASCII, all 10 used) decode here, on the fast
    path, to pymavlink's str and float; so do HilFrames' own frames."""
    try:
        msg = mavlink.MAVLink_named_value_float_message(t, raw, value)
        frame = pymavlink_frame(msg, sender(*hdr))
    except OverflowError:
        return
    frames = HilFrames(sender(*hdr))
    frames.reset()
    text = raw.decode("latin-1")
    frames.named_value(t, text, value)
    for wire in (frame, bytes(frames.view())):
        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True
        (ours,) = FrameParser(rx).feed(wire)
        (theirs,) = mavlink.MAVLink(None).parse_buffer(wire)  # type: ignore[misc]
        assert type(ours).__name__ == "HotNamedValueFloat"
        assert_same_message(ours, theirs)
        assert type(ours.name) is str and type(ours.value) is float
        ours_dict, their_dict = ours.to_dict(), theirs.to_dict()
        assert list(ours_dict) == list(their_dict) and same_value(list(ours_dict.values()), list(their_dict.values()))
        assert str(ours) == str(theirs)
    assert ours.name == text.encode()[:10].split(b"\x00")[0].decode("ascii", "replace")


def hil_state_quaternion_as_it_was(t: int, pos_ned, euler, omega_b, vel_ned, acc_b, home=None) -> tuple:  # noqa: ANN001
    """The fields of mavlink_bridge.hil.hil_state_quaternion before its arithmetic moved to hil_codec (kept here,
    verbatim, so the shared helper and its float64 fast path are checked against the original numpy arithmetic)."""
    if home is None:
        lat = 47.397742 + math.degrees(pos_ned[0] / 6378137.0)
        lon = 8.545594 + math.degrees(pos_ned[1] / (6378137.0 * math.cos(math.radians(47.397742))))
        alt_m = 488.0 - float(pos_ned[2])
    else:
        lat, lon, alt_m = geodetic_from_ned(float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]), *home)
    alt_mm = int(round(alt_m * 1000.0))
    cm = [int(max(-32767, min(32767, round(v * 100.0)))) for v in vel_ned]
    mg = [int(max(-32767, min(32767, round(a / 9.80665 * 1000.0)))) for a in acc_b]
    speed_cm = int(min(65535, round(math.hypot(*vel_ned) * 100.0)))
    return (t, quat_from_euler(*map(float, euler)), *map(float, omega_b), int(round(lat * 1e7)),
            int(round(lon * 1e7)), alt_mm, *cm, speed_cm, speed_cm, *mg)  # fmt: skip


def fields_outcome(fn: Callable[[], tuple]) -> tuple | type[BaseException]:
    try:
        return fn()
    except (ValueError, OverflowError) as exc:
        return type(exc)


@settings(max_examples=1500, deadline=None)
@given(st.lists(finite | st.floats(-1e12, 1e12), min_size=3, max_size=3), vec3, vec3,
       st.lists(big, min_size=3, max_size=3), st.lists(big, min_size=3, max_size=3), home,
       st.sampled_from(["float64", "float32", "list"]))  # fmt: skip
def test_hil_state_quaternion_fields_equal_the_original_builder(pos, euler, omega, vel, acc, home_, kind) -> None:  # noqa: ANN001
    """Same ints and floats as the builder's original arithmetic, for float64 arrays (the fast path), float32
    arrays (numpy's float32 arithmetic kept) and lists; the same error where it raised."""
    as_input = {"float64": np.array, "float32": lambda v: np.array(v, dtype=np.float32), "list": list}[kind]
    args = (as_input(pos), np.asarray(euler), np.asarray(omega), as_input(vel), as_input(acc), home_)
    ours = fields_outcome(lambda: hil_state_quaternion_fields(5, *args))
    theirs = fields_outcome(lambda: hil_state_quaternion_as_it_was(5, *args))
    if isinstance(ours, tuple) and isinstance(theirs, tuple):
        assert same_value(ours, theirs), (ours, theirs)
    else:
        assert ours == theirs


EDGE_FLOATS = [0.0, -0.0, 1e-45, -1e-45, 3.4e38, -3.4e38, 1e39, math.nan, math.inf, -math.inf, 0.1, 1.0]


@pytest.mark.parametrize("v", EDGE_FLOATS)
@pytest.mark.parametrize("seq", [0, 254, 255])
def test_edge_values_bytes_equal_pymavlink(v: float, seq: int) -> None:
    """Zeros (trailing bytes cut), negative zero, denormals, float32's limits and beyond, NaN, infinities, and
    the sequence number's wrap, in every message (NAMED_VALUE_FLOAT with short, full and too long names)."""
    z3, v3 = np.zeros(3), np.full(3, v)
    for t in (0, 1, 2**64 - 1):
        assert_same_frame("hil_sensor", (t, v3, z3), seq)
        assert_same_frame("hil_sensor", (t, z3, v3), seq)
        assert_same_frame("odometry", (t, v3, z3, v3, z3), seq)
        assert_same_frame("odometry", (t, z3, v3, z3, v3), seq)
        for home_ in (None, (47.0, 8.0, 400.0)):
            assert_same_frame("hil_state_quaternion", (t, z3, v3, v3, z3, z3, home_), seq)
            assert_same_frame("hil_state_quaternion", (t, z3, z3, z3, v3 * 1e3, v3 * 1e4, home_), seq)
            assert_same_frame("hil_state_quaternion", (t, v3, z3, z3, v3, v3, home_), seq)
        for armed in (True, False):
            assert_same_frame("actuator_controls", (t, np.full(4, v), armed), seq)
            assert_same_frame("actuator_controls", (t, np.zeros(4), armed), seq)
    for t in (0, 1, 2**32 - 1, 2**32):
        for name in ("L", "ALPHA", "TENSION", hil.RELEASED_NAME, "ABCDEFGHIJ", "ABCDEFGHIJK", ""):
            assert_same_frame("named_value", (t, name, v), seq)
            assert_same_frame("named_value", (t, name, np.float64(v)), seq)


def test_hot_frames_are_truncated_like_pymavlink() -> None:
    """All-zero values: HIL_SENSOR ends in its zero sensor id and the high bytes of fields_updated, which are cut;
    HIL_STATE_QUATERNION with zero acceleration ends in zeros too."""
    frames = HilFrames(sender())
    frames.reset()
    frames.hil_sensor(0, np.zeros(3), np.zeros(3))
    frames.hil_state_quaternion(0, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    (a, b), (_, c) = frames.spans()
    sensor_len = mavlink.MAVLink_hil_sensor_message.unpacker.size
    state_len = mavlink.MAVLink_hil_state_quaternion_message.unpacker.size
    assert b - a - 12 < sensor_len and c - b - 12 < state_len
    ref = sender()
    expected = pymavlink_frame(hil.hil_sensor(0, np.zeros(3), np.zeros(3)), ref) + pymavlink_frame(
        hil.hil_state_quaternion(0, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)), ref
    )
    assert bytes(frames.view()) == expected


def test_a_step_of_frames_equals_send_many_with_seq_wrap_and_buffer_growth() -> None:
    """A plant step (STATUSTEXT, HIL_SENSOR, HIL_STATE_QUATERNION, NAMED_VALUE_FLOATs, a cold message, ODOMETRY),
    several steps in a row through the sequence number's wrap, in a buffer too small at first: the same bytes,
    frame for frame, as pymavlink packs them one after the other."""
    rng = np.random.default_rng(1)
    ours_mav, ref_mav = sender(250, 42, 0), sender(250, 42, 0)
    frames = HilFrames(ours_mav, capacity_bytes=16)
    for step in range(20):
        v = [rng.normal(size=3) for _ in range(6)]
        truth = [(step, n, rng.normal()) for n in ("L", "ALPHA", "TENSION", hil.RELEASED_NAME)]
        cold = [hil.statustext(4, f"step {step}"), hil.heartbeat(step % 2 == 0)]
        frames.reset()
        frames.append_message(cold[0])
        frames.hil_sensor(step, v[0], v[1])
        frames.hil_state_quaternion(step, v[2], v[3], v[1], v[4], v[0])
        for args in truth:
            frames.named_value(*args)
        frames.append_message(cold[1])
        frames.odometry(step, v[2], v[3], v[5], v[1])
        ref = [pymavlink_frame(m, ref_mav) for m in (cold[0], hil.hil_sensor(step, v[0], v[1]))]
        ref += [pymavlink_frame(hil.hil_state_quaternion(step, v[2], v[3], v[1], v[4], v[0]), ref_mav)]
        ref += [pymavlink_frame(hil.named_value(*args), ref_mav) for args in truth]
        ref += [pymavlink_frame(cold[1], ref_mav)]
        ref += [pymavlink_frame(hil.odometry(step, v[2], v[3], v[5], v[1]), ref_mav)]
        view = frames.view()
        assert [bytes(view[a:b]) for a, b in frames.spans()] == ref
        assert bytes(view) == b"".join(ref) and len(frames) == len(ref)
        assert ours_mav.seq == ref_mav.seq


def test_signing_links_are_refused() -> None:
    mav = sender()
    mav.signing.secret_key = SIGNING_KEY
    mav.signing.sign_outgoing = True
    with pytest.raises(RuntimeError, match="unsigned"):
        HilFrames(mav).reset()


def test_pymavlink_decodes_the_frames() -> None:
    """Any MAVLink tool reads the frames: a fresh pymavlink parser decodes each, CRC checked, to the values sent
    (as float32)."""
    rng = np.random.default_rng(2)
    f32 = lambda x: float(np.float32(x))  # noqa: E731
    for _ in range(300):
        a, g, p, e, vb, om, vn = (rng.normal(scale=5.0, size=3) for _ in range(7))
        motors = rng.uniform(0.0, 1.0, 4)
        t = int(rng.integers(0, 2**62))
        frames = HilFrames(sender(int(rng.integers(0, 256)), 3, 4))
        frames.reset()
        frames.hil_sensor(t, a, g)
        frames.odometry(t, p, e, vb, om)
        frames.hil_state_quaternion(t, p, e, om, vn, a)
        frames.actuator_controls(t, motors, armed=bool(rng.integers(0, 2)))
        frames.named_value(t % 2**32, "TENSION", a[0])
        msgs = mavlink.MAVLink(None).parse_buffer(bytes(frames.view()))
        assert msgs is not None and [m.get_type() for m in msgs] == [
            "HIL_SENSOR", "ODOMETRY", "HIL_STATE_QUATERNION", "HIL_ACTUATOR_CONTROLS", "NAMED_VALUE_FLOAT"]  # fmt: skip
        sensor, odom, state, controls, named = msgs
        assert [m.get_seq() for m in msgs] == [(msgs[0].get_seq() + i) % 256 for i in range(5)]
        assert all((m.get_srcSystem(), m.get_srcComponent()) == (3, 4) for m in msgs)
        assert sensor.time_usec == odom.time_usec == state.time_usec == controls.time_usec == t
        assert (sensor.xacc, sensor.ygyro, sensor.fields_updated, sensor.id) == (f32(a[0]), f32(g[1]), 0b111111, 0)
        assert (odom.x, odom.vz, odom.yawspeed) == (f32(p[0]), f32(vb[2]), f32(om[2]))
        assert math.isnan(odom.pose_covariance[0]) and odom.pose_covariance[1:] == [0.0] * 20
        assert (odom.frame_id, odom.child_frame_id, odom.estimator_type, odom.quality) == (1, 12, 6, 100)
        assert state.vx == int(round(vn[0] * 100.0))
        if controls.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED:
            assert controls.controls[:4] == [f32(m) for m in motors]
        else:
            assert controls.controls == [0.0] * 16
        assert controls.flags == 1
        assert (named.time_boot_ms, named.name, named.value) == (t % 2**32, "TENSION", f32(a[0]))


# -- the parser: pymavlink's results on any stream -----------------------------------------------------------------
INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
              "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint64_t": (0, 2**64 - 1)}  # fmt: skip
SPECIAL_F32 = [0.0, -0.0, math.nan, math.inf, -math.inf, 1.0, -1.5, 3.4028234663852886e38, 1.401298464324817e-45]


def random_value(rnd: random.Random, ftype: str) -> float | int:
    if ftype == "float":
        r = rnd.random()
        if r < 0.3:
            return rnd.choice(SPECIAL_F32)
        return struct.unpack("<f", struct.pack("<f", rnd.uniform(-1e4, 1e4)))[0]
    lo, hi = INT_RANGES[ftype]
    return 0 if rnd.random() < 0.3 else rnd.randint(lo, hi)


def random_chars(rnd: random.Random, n: int) -> bytes:
    """A char[n] value: mostly an ASCII name of 1..n characters (n often), now and then NULs inside or bytes
    beyond ASCII (what another sender might put there)."""
    r = rnd.random()
    if r < 0.1:
        return bytes(rnd.randint(0, 255) for _ in range(rnd.randint(0, n)))
    size = n if r < 0.4 else rnd.randint(1, n)
    return bytes(rnd.choice(b"ABCLTZ_019az\x00" if r < 0.5 else b"ABCDEFGHIJKLMNOPQRSTUVWXYZ_") for _ in range(size))


def random_hot_message(rnd: random.Random) -> mavlink.MAVLink_message:
    """One of the five with random field values, zeros often (so payloads are truncated, even to one byte)."""
    cls = rnd.choice(HOT_CLASSES)
    all_zero = rnd.random() < 0.05
    args: list[object] = []
    lengths = [cls.array_lengths[order] for order in cls.orders]  # array_lengths go in wire order
    for ftype, n in zip(cls.fieldtypes, lengths, strict=True):
        if ftype == "char":  # a char array is one bytes value
            args.append(b"" if all_zero else random_chars(rnd, n))
            continue
        values = [0 if all_zero else random_value(rnd, ftype) for _ in range(max(n, 1))]
        args.append(values if n else values[0])
    return cls(*args)


def random_cold_message(rnd: random.Random) -> mavlink.MAVLink_message:
    return rnd.choice([
        lambda: hil.heartbeat(rnd.random() < 0.5),
        lambda: hil.statustext(rnd.randint(0, 7), "x" * rnd.randint(0, 60)),
        lambda: mavlink.MAVLink_named_value_int_message(rnd.randint(0, 2**32 - 1), random_chars(rnd, 10),
                                                        rnd.randint(-(2**31), 2**31 - 1)),  # like 251, but cold
        lambda: hil.gripper_release(rnd.randint(0, 255)),
        lambda: mavlink.MAVLink_command_ack_message(rnd.randint(0, 65535), rnd.randint(0, 9)),
    ])()  # fmt: skip


def with_crc(header_and_payload: bytes, crc_extra: int) -> bytes:
    crc = mavlink.x25crc(header_and_payload[1:])
    crc.accumulate(bytes([crc_extra]))
    return header_and_payload + struct.pack("<H", crc.crc)


def long_hot_frame(rnd: random.Random, mav: mavlink.MAVLink) -> bytes:
    """A hot message with bytes after its payload (a newer dialect's extensions): pymavlink ignores them."""
    msg = random_hot_message(rnd)
    frame = pymavlink_frame(msg, mav)
    extra = bytes(rnd.randint(0, 255) for _ in range(rnd.randint(1, 8)))
    payload = (frame[10:-2] + bytes(msg.unpacker.size))[: msg.unpacker.size] + extra
    if len(payload) > 255:
        return frame
    return with_crc(bytes([0xFD, len(payload)]) + frame[2:10] + payload, msg.crc_extra)


def unknown_id_frame(rnd: random.Random) -> bytes:
    payload = bytes(rnd.randint(0, 255) for _ in range(rnd.randint(1, 40)))
    msgid = rnd.choice([60000, 2**24 - 1, 42424])
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 1, 1, 1, msgid & 0xFFFF, msgid >> 16)
    return with_crc(header + payload, 0)


def random_piece(rnd: random.Random, mav: mavlink.MAVLink, signer: mavlink.MAVLink) -> bytes:
    """One piece of a stream: mostly hot frames, and every kind of frame and garbage pymavlink must handle."""
    kind = rnd.random()
    if kind < 0.42:
        return pymavlink_frame(random_hot_message(rnd), mav)
    if kind < 0.45:  # the plant's payload truth, as its builder makes it
        name = rnd.choice(["L", "ALPHA", "BETA", "TENSION", hil.RELEASED_NAME, "ABCDEFGHIJ"])
        return pymavlink_frame(hil.named_value(rnd.randint(0, 2**32 - 1), name, random_value(rnd, "float")), mav)
    if kind < 0.55:
        return pymavlink_frame(random_cold_message(rnd), mav)
    if kind < 0.60:  # a signed frame, hot or cold
        return pymavlink_frame(random_hot_message(rnd) if rnd.random() < 0.7 else random_cold_message(rnd), signer)
    if kind < 0.64:  # MAVLink 1 (HIL_ACTUATOR_CONTROLS and NAMED_VALUE_FLOAT have ids < 256 and a v1 form)
        msg = rnd.choice([hil.heartbeat(True), mavlink.MAVLink_hil_actuator_controls_message(1, [0.5] * 16, 1, 1),
                          hil.named_value(7, "TENSION", 2.5)])  # fmt: skip
        return msg.pack(mav, force_mavlink1=True)
    if kind < 0.72:  # a frame with a flipped bit: bad CRC, wrong length (swallowing what follows), bad flags
        frame = bytearray(pymavlink_frame(random_hot_message(rnd) if rnd.random() < 0.8 else random_cold_message(rnd),
                                          mav))  # fmt: skip
        bit = rnd.randrange(len(frame) * 8) if rnd.random() < 0.7 else rnd.randrange(8, 24)  # len or flags
        frame[bit // 8] ^= 1 << (bit % 8)
        return bytes(frame)
    if kind < 0.76:  # a frame cut short (a dropped segment)
        frame = pymavlink_frame(random_hot_message(rnd), mav)
        return frame[: rnd.randrange(1, len(frame))]
    if kind < 0.79:
        return long_hot_frame(rnd, mav)
    if kind < 0.81:
        return unknown_id_frame(rnd)
    if kind < 0.84:  # markers alone, or a header start
        return rnd.choice([b"\xfd", b"\xfe", b"\xfd\x00", b"\xfe\xff", b"\xfd\x05\x00"])
    n = rnd.randint(1, 30)
    return bytes(rnd.choice([0xFD, 0xFE, 0x00, 0x55, rnd.randint(0, 255)]) for _ in range(n))  # garbage


def random_chunks(rnd: random.Random, stream: bytes) -> list[bytes]:
    """The stream as recv() might deliver it: chunks of 1 byte to whole kilobytes, now and then empty."""
    chunks, i = [], 0
    while i < len(stream):
        n = rnd.choice([1, 2, 3, rnd.randint(1, 20), rnd.randint(1, 300), rnd.randint(100, 3000)])
        chunks.append(stream[i : i + n])
        if rnd.random() < 0.02:
            chunks.append(b"")
        i += n
    return chunks


class CallbackError(Exception):
    pass


def allow_unsigned_or_raise(_mav: mavlink.MAVLink, msgid: int) -> bool:
    if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
        raise CallbackError(msgid)
    return True


def parsed(parse: Callable[[bytes], list | None], chunk: bytes) -> list | type[BaseException]:
    try:
        return parse(chunk) or []
    except CallbackError:
        return CallbackError


def receivers(config: str) -> tuple[mavlink.MAVLink, mavlink.MAVLink, list, list]:
    """Two identically configured parsers (reference and ours) and their callback records."""
    out: list = []
    calls: tuple[list, list] = ([], [])
    for k in range(2):
        mav = mavlink.MAVLink(None)
        mav.robust_parsing = True
        if config in ("signing", "signing_allow_unsigned", "raising"):
            mav.signing.secret_key = SIGNING_KEY
            if config == "signing_allow_unsigned":
                mav.signing.allow_unsigned_callback = lambda _mav, msgid: msgid != 93
            if config == "raising":  # an exception out of pymavlink: the messages of that call are lost, alike
                mav.signing.allow_unsigned_callback = allow_unsigned_or_raise
        if config == "callback":
            mav.set_callback(lambda m, rec: rec.append(bytes(m.get_msgbuf())), calls[k])
        out.append(mav)
    return out[0], out[1], calls[0], calls[1]


def assert_parser_matches_pymavlink(seed: int, config: str = "plain", pieces: int = 60) -> None:
    rnd = random.Random(seed)
    mav = sender(rnd.randint(0, 255), rnd.randint(0, 255), rnd.randint(0, 255))
    signer = sender(0, 7, 8)
    signer.signing.secret_key = SIGNING_KEY
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 10**6
    stream = b"".join(random_piece(rnd, mav, signer) for _ in range(rnd.randint(1, pieces)))
    ref, ours_mav, ref_calls, our_calls = receivers(config)
    parser = FrameParser(ours_mav)
    for chunk in random_chunks(rnd, stream):
        expected = parsed(ref.parse_buffer, chunk)
        got = parsed(parser.feed, chunk)
        if not isinstance(expected, list) or not isinstance(got, list):
            assert got == expected, seed
            continue
        assert len(got) == len(expected), (seed, [m.get_type() for m in got], [m.get_type() for m in expected])
        for ours, theirs in zip(got, expected, strict=True):
            assert_same_message(ours, theirs)
    for counter in ("total_bytes_received", "total_packets_received", "total_receive_errors"):
        assert getattr(ours_mav, counter) == getattr(ref, counter), (seed, counter)
    for counter in ("sig_count", "goodsig_count", "badsig_count", "unsigned_count", "reject_count"):
        assert getattr(ours_mav.signing, counter) == getattr(ref.signing, counter), (seed, counter)
    assert our_calls == ref_calls


def test_parser_matches_pymavlink_on_random_streams() -> None:
    """500 random streams, random chunking: the same messages (hot ones decoded here), the same BAD_DATA (garbage,
    bad CRCs, swallowed frames), chunk for chunk."""
    for seed in range(500):
        assert_parser_matches_pymavlink(seed)


@pytest.mark.parametrize("config", ["signing", "signing_allow_unsigned", "callback", "raising"])
def test_parser_matches_pymavlink_when_it_checks_signatures_or_calls_back(config: str) -> None:
    for seed in range(60):
        assert_parser_matches_pymavlink(10_000 + seed, config)


@settings(max_examples=300, deadline=None)
@given(st.randoms(use_true_random=False), st.integers(1, 30))
def test_parser_matches_pymavlink_hypothesis(rnd: random.Random, pieces: int) -> None:
    assert_parser_matches_pymavlink(rnd.randint(0, 2**32), pieces=pieces)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=64) | st.sampled_from([b"\xfd", b"\xfe", b"\xfd\x00\x00"]), max_size=30))
def test_parser_matches_pymavlink_on_arbitrary_bytes(chunks: list[bytes]) -> None:
    ref = mavlink.MAVLink(None)
    ref.robust_parsing = True
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    parser = FrameParser(mav)
    for chunk in chunks:
        expected = ref.parse_buffer(chunk) or []
        got = parser.feed(chunk)
        assert len(got) == len(expected)
        for ours, theirs in zip(got, expected, strict=True):
            assert_same_message(ours, theirs)


def test_hot_frames_are_decoded_here_and_others_by_pymavlink() -> None:
    """The fast path is taken for exactly the unsigned MAVLink 2 hot frames with a good CRC."""
    mav = sender(0, 9, 10)
    hot = [pymavlink_frame(hil.actuator_controls(5, np.full(4, 0.25), True), mav),
           pymavlink_frame(hil.odometry(5, np.ones(3), np.zeros(3), np.ones(3), np.zeros(3)), mav),
           pymavlink_frame(hil.named_value(5, "TENSION", 1.5), mav)]  # fmt: skip
    cold = pymavlink_frame(hil.heartbeat(True), mav)
    bad = bytearray(hot[0])
    bad[-1] ^= 0xFF
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    got = FrameParser(rx).feed(hot[0] + cold + bytes(bad) + b"\x00\x01" + hot[1] + hot[2])
    assert [type(m).__name__ for m in got] == ["HotHilActuatorControls", "MAVLink_heartbeat_message",
                                               "MAVLink_bad_data", "MAVLink_bad_data", "HotOdometry",
                                               "HotNamedValueFloat"]  # fmt: skip
    controls, odom, named = got[0], got[4], got[5]
    assert controls.controls[:4] == [0.25] * 4 and controls.mode == hil.MODE_ARMED and controls.flags == 1
    assert isinstance(odom.q, list) and odom.q == [1.0, 0.0, 0.0, 0.0] and (odom.x, odom.y, odom.z) == (1.0,) * 3
    assert (odom.get_srcSystem(), odom.get_srcComponent(), odom.get_seq(), odom.get_msgId()) == (9, 10, 1, 331)
    assert (named.time_boot_ms, named.name, named.value, named.get_msgId()) == (5, "TENSION", 1.5, 251)
    assert HOT_MESSAGE_IDS == {107, 331, 115, 93, 251}


def test_the_parser_needs_a_robust_empty_pymavlink_parser() -> None:
    with pytest.raises(ValueError, match="robust"):
        FrameParser(mavlink.MAVLink(None))
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    mav.parse_buffer(b"\xfd\x10")
    with pytest.raises(ValueError, match="buffered"):
        FrameParser(mav)


# -- MavlinkStream on the codec (a stand-in socket: no network) ----------------------------------------------------
class FakeSocket:
    family = socket.AF_INET  # a TCP connection's (MavlinkStream sets TCP_NODELAY on TCP only)

    def __init__(self, incoming: list[bytes] | None = None) -> None:
        self.sent: list[bytes] = []
        self.incoming = incoming or []

    def setsockopt(self, *args: object) -> None:
        pass

    def sendall(self, data: bytes | memoryview) -> None:
        self.sent.append(bytes(data))

    def settimeout(self, timeout: float | None) -> None:
        pass

    def recv(self, n: int) -> bytes:
        return self.incoming.pop(0) if self.incoming else b""

    def close(self) -> None:
        pass


def test_stream_send_frames_equals_send_many(tmp_path: Path) -> None:
    """One sendall of the step, the same bytes, the same sent count and tlog records as send_many."""
    clock = lambda: 123  # noqa: E731
    new, old = FakeSocket(), FakeSocket()
    s_new = hil.MavlinkStream(new, 1, 2, TlogWriter(tmp_path / "new.tlog"), clock)  # type: ignore[arg-type]
    s_old = hil.MavlinkStream(old, 1, 2, TlogWriter(tmp_path / "old.tlog"), clock)  # type: ignore[arg-type]
    for t in range(300):
        a, g = np.full(3, t * 0.1), np.full(3, -t * 0.01)
        s_new.frames.reset()
        s_new.frames.hil_sensor(t, a, g)
        s_new.frames.actuator_controls(t, np.append(a, 0.5), armed=t % 2 == 0)
        s_new.frames.append_message(hil.heartbeat(True))
        s_new.send_frames(s_new.frames)
        motors = hil.actuator_controls(t, np.append(a, 0.5), armed=t % 2 == 0)
        s_old.send_many([hil.hil_sensor(t, a, g), motors, hil.heartbeat(True)])
    s_new.close()
    s_old.close()
    assert new.sent == old.sent and len(new.sent) == 300
    assert s_new.sent == s_old.sent == 900 and s_new.t_send_s > 0.0
    assert (tmp_path / "new.tlog").read_bytes() == (tmp_path / "old.tlog").read_bytes()
    with pytest.raises(ValueError, match="another"):
        s_old.send_frames(s_new.frames)


def test_stream_poll_counts_and_logs_as_before(tmp_path: Path) -> None:
    """poll over the codec: good messages returned, BAD_DATA counted not returned, each good one in the tlog."""
    mav = sender(0, 5, 6)
    frames = [pymavlink_frame(hil.hil_sensor(t, np.ones(3), np.ones(3)), mav) for t in range(3)]
    frames.insert(1, b"garbage!")
    stream_bytes = b"".join(frames) + pymavlink_frame(hil.heartbeat(False), mav)
    sock = FakeSocket([stream_bytes[:50], stream_bytes[50:]])
    tlog = TlogWriter(tmp_path / "rx.tlog")
    stream = hil.MavlinkStream(sock, 1, 2, tlog, lambda: 7)  # type: ignore[arg-type]
    got = stream.poll(0.0) + stream.poll(0.0)
    assert [m.get_type() for m in got] == ["HIL_SENSOR"] * 3 + ["HEARTBEAT"]
    assert [m.time_usec for m in got[:3]] == [0, 1, 2]
    assert stream.bad_data == 1 and stream.received == 4 and tlog.records == 4
    assert stream.poll(0.0) == [] and stream.closed


# -- the plant on the codec (no sockets: a stand-in plant and link) ------------------------------------------------
class RecordingPlant:
    """What PlantServer reads of the plant for payload truth and actuator answers; records the motor commands."""

    def __init__(self, t_s: float) -> None:
        self.t_s = t_s
        self.commands: list[tuple[int, np.ndarray]] = []
        self.formation_size_m, self.alpha, self.beta, self.tension_n = 2.0, np.float64(0.125), -0.0, math.nan
        self.released = False

    def set_motor_commands(self, vehicle_index: int, commands: np.ndarray) -> None:
        self.commands.append((vehicle_index, commands.copy()))


def plant_server(t_s: float) -> PlantServer:
    server = object.__new__(PlantServer)  # only what _payload_truth and _handle use
    server.plant = RecordingPlant(t_s)  # type: ignore[assignment]
    return server


def test_the_plants_payload_truth_is_the_bytes_pymavlink_packed() -> None:
    """_payload_truth encodes the five NAMED_VALUE_FLOATs the plant appended as pymavlink messages before, in the
    same order, with the same sequence numbers (released or not, NaN tension, numpy floats)."""
    server = plant_server(0.0)
    plant = server.plant
    for released in (False, True):
        plant.released = released  # type: ignore[attr-defined]
        ours_mav, ref_mav = sender(253, 1, 0), sender(253, 1, 0)
        frames = HilFrames(ours_mav)
        frames.reset()
        server._payload_truth(frames, 123_456_789)
        ms = 123_456
        before = [hil.named_value(ms, "L", plant.formation_size_m), hil.named_value(ms, "ALPHA", plant.alpha),  # type: ignore[attr-defined]
                  hil.named_value(ms, "BETA", plant.beta), hil.named_value(ms, "TENSION", plant.tension_n),  # type: ignore[attr-defined]
                  hil.named_value(ms, hil.RELEASED_NAME, 1.0 if released else 0.0)]  # fmt: skip
        assert bytes(frames.view()) == b"".join(pymavlink_frame(m, ref_mav) for m in before)
        assert len(frames) == 5 and ours_mav.seq == ref_mav.seq


def controls_message(t_us: int, controls: list[float], mode: int) -> mavlink.MAVLink_hil_actuator_controls_message:
    """Any controls (the builder sends zeros when disarmed), padded to 16."""
    return mavlink.MAVLink_hil_actuator_controls_message(t_us, controls + [0.0] * (16 - len(controls)), mode, 1)


def test_the_plant_takes_fresh_finite_answers_and_rejects_the_others() -> None:
    """_handle: a fresh answer's controls[0..3] (zeros when disarmed) go to the plant, in one reused array; a stale
    one or one with a non-finite control among the four (armed or not) is rejected and counted, the plant
    untouched; controls[4..] do not matter."""
    server = plant_server(0.5)
    plant = server.plant
    stream = SimpleNamespace()
    link = VehicleLink(1, None, stream=stream)  # type: ignore[arg-type]
    t_us = 500_000
    answers = [
        (hil.actuator_controls(t_us, np.array([0.1, 0.2, 0.3, 0.4]), True), [0.1, 0.2, 0.3, 0.4]),
        (hil.actuator_controls(t_us, np.array([0.9, 0.8, 0.7, 0.6]), False), [0.0] * 4),
        (hil.actuator_controls(t_us - 4000, np.full(4, 0.5), True), None),  # stale
        (hil.actuator_controls(t_us + 1, np.full(4, 0.5), True), None),  # from the future
        *(
            (controls_message(t_us, [0.5, 0.5, bad, 0.5], mode), None)  # not finite, armed or not
            for bad in (math.nan, math.inf, -math.inf)
            for mode in (MODE_ARMED, MODE_DISARMED)
        ),
        (controls_message(t_us, [0.25] * 4 + [math.nan] * 12, MODE_DISARMED), [0.0] * 4),
        (controls_message(t_us, [0.75, -1.0, 2.0, 0.0] + [math.inf] * 12, MODE_ARMED), [0.75, -1.0, 2.0, 0.0]),
    ]
    mav = sender()
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    parser = FrameParser(rx)
    rejected = 0
    for msg, taken in answers:
        (decoded,) = parser.feed(pymavlink_frame(msg, mav))
        n = len(plant.commands)  # type: ignore[attr-defined]
        server._handle(link, stream, decoded)  # type: ignore[arg-type]
        if taken is None:
            rejected += 1
            assert len(plant.commands) == n  # type: ignore[attr-defined]
        else:
            index, commands = plant.commands[-1]  # type: ignore[attr-defined]
            assert index == 1 and commands.tolist() == [float(np.float32(c)) for c in taken]
            assert link.answered_us == t_us
        assert link.rejected == rejected
    assert rejected == 8 and link.commands.dtype == np.float64 and link.commands.shape == (4,)
