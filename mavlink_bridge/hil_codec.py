"""A specialised MAVLink 2 codec for the messages of every lockstep step (PX4's simulator interface).

Every 4 ms step the plant sends HIL_SENSOR, ODOMETRY and, at the ground-truth rate, HIL_STATE_QUATERNION with
five NAMED_VALUE_FLOATs of payload truth to each flight stack, and each flight stack answers
HIL_ACTUATOR_CONTROLS. Built and packed as pymavlink message objects and parsed by pymavlink's
``parse_buffer`` these cost 8-20 us apiece; here:

* :class:`HilFrames` encodes them with precompiled :class:`struct.Struct` objects straight into one
  preallocated buffer: the bytes are exactly those of pymavlink's ``msg.pack(mav)`` (unsigned MAVLink 2,
  trailing zeros of the payload cut, X.25 CRC with the message's CRC_EXTRA), with the sequence number of
  ``mav`` used and advanced as :class:`mavlink_bridge.hil.MavlinkStream` does. Any other message is packed
  by pymavlink into the same buffer (the cold path), so one step is one ``sendall``.
* :class:`FrameParser` splits a TCP byte stream into frames exactly as pymavlink's robust parser does and
  decodes an unsigned, CRC-checked frame of these five messages itself into a light :class:`HotMessage` (the
  attribute names and values of pymavlink's decoded message, a char array as pymavlink's ``str``).
  Everything else - garbage, other messages, MAVLink 1, signed frames, bad CRCs, unknown ids - is handed,
  one framing unit at a time, to the stream's own pymavlink parser, which therefore returns what it returns
  today.

Wire facts (message ids, CRC_EXTRA, field order, array lengths, struct formats) are read from pymavlink's
message classes; the value semantics of the encoders (units, clamps, constants) are those of the builder
functions in :mod:`mavlink_bridge.hil`, which share the constants and the HIL_STATE_QUATERNION fields here.
"""

from __future__ import annotations

import math
import re
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import fastcrc
import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ground.geodesy import geodetic_from_ned
from ground.kinematics import quat_from_euler

# -- value semantics shared with the pymavlink builders of mavlink_bridge.hil -----------------------------------
HIL_FLAG_LOCKSTEP = 1
MODE_ARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
MODE_DISARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
FIELDS_ACCEL_GYRO = 0b111111  # HIL_SENSOR fields_updated: xyz accel, xyz gyro
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_M = 47.397742, 8.545594, 488.0  # PX4's default SITL home
EARTH_RADIUS_M = 6378137.0
UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # MAVLink: NaN in the first element = unknown
ODOMETRY_QUALITY_PERCENT = 100
STANDARD_GRAVITY_M_S2 = 9.80665  # 1 G of HIL_STATE_QUATERNION's mG
INT16_LIMIT = 32767
UINT16_LIMIT = 65535

# -- MAVLink 2 framing ------------------------------------------------------------------------------------------
MARKER_V1 = mavlink.PROTOCOL_MARKER_V1
MARKER_V2 = mavlink.PROTOCOL_MARKER_V2
HEADER_LEN_V1 = mavlink.HEADER_LEN_V1
HEADER_LEN_V2 = mavlink.HEADER_LEN_V2
CRC_LEN = 2
SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
SIGNED_FLAG = mavlink.MAVLINK_IFLAG_SIGNED
CRC_SEED = 0xFFFF  # X.25 (CRC-16/MCRF4XX) initial value
_HEADER_V2 = struct.Struct("<BBBBBBBHB")  # marker, len, incompat, compat, seq, sysid, compid, msgid (24 bits)
_CRC = struct.Struct("<H")
_MARKER = re.compile(rb"[\xfd\xfe]")  # where pymavlink's robust parser stops skipping garbage
_crc16 = fastcrc.crc16.mcrf4xx


class HotMessage:
    """A decoded HIL message: pymavlink's field names and values, in slots, with the getters callers use.

    One subclass per message type is made from pymavlink's class (:func:`_light_class`); ``_msgbuf`` is the
    whole frame, and the header getters read it.
    """

    __slots__ = ("_msgbuf",)
    _type: ClassVar[str] = ""
    _msgid: ClassVar[int] = -1
    _fieldnames: ClassVar[tuple[str, ...]] = ()

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._msgid

    def get_msgbuf(self) -> bytes:
        return self._msgbuf

    def get_seq(self) -> int:
        return self._msgbuf[4]

    def get_srcSystem(self) -> int:
        return self._msgbuf[5]

    def get_srcComponent(self) -> int:
        return self._msgbuf[6]

    def get_signed(self) -> bool:
        return False  # signed frames go to pymavlink

    def get_fieldnames(self) -> list[str]:
        return list(self._fieldnames)

    def to_dict(self) -> dict[str, object]:
        """Like pymavlink's: the message type and every field."""
        return {"mavpackettype": self._type, **{name: getattr(self, name) for name in self._fieldnames}}

    def __str__(self) -> str:
        return f"{self._type} {{{', '.join(f'{n} : {getattr(self, n)}' for n in self._fieldnames)}}}"


Message = mavlink.MAVLink_message | HotMessage  # what FrameParser returns (the same getters and field names)


@dataclass(frozen=True, slots=True)
class _Wire:
    """One hot message's wire facts, all read from its pymavlink class, and its decoder."""

    msgid: int
    msgid_low16: int
    msgid_high8: int
    crc_extra: bytes  # the one CRC_EXTRA byte the CRC runs over after the header and payload
    payload: struct.Struct  # the whole payload in wire order, arrays flattened
    size: int  # untruncated payload length [bytes]
    light: type[HotMessage]
    scalars: tuple[tuple[Any, int], ...]  # (slot setter, index in the unpacked payload)
    arrays: tuple[tuple[Any, int, int], ...]  # (slot setter, first index, end index)
    strings: tuple[tuple[Any, int], ...]  # char arrays: (slot setter, index of their bytes in the unpacked payload)


def _light_class(cls: type[mavlink.MAVLink_message]) -> type[HotMessage]:
    """The slots class of one message type: pymavlink's field names, type name and id."""
    name = "Hot" + cls.__name__.removeprefix("MAVLink_").removesuffix("_message").title().replace("_", "")
    namespace = {
        "__slots__": tuple(cls.fieldnames),
        "__doc__": f"{cls.msgname} decoded by FrameParser (the fields of pymavlink's {cls.__name__}).",
        "_type": cls.msgname,
        "_msgid": cls.id,
        "_fieldnames": tuple(cls.fieldnames),
    }
    return type(name, (HotMessage,), namespace)


def _wire(cls: type[mavlink.MAVLink_message], ordered_fieldnames: Sequence[str]) -> _Wire:
    """The wire facts of ``cls``; ``ordered_fieldnames`` is the order the encoders below pass values in, checked
    here against pymavlink's so a changed dialect fails at import rather than on the wire."""
    if list(cls.ordered_fieldnames) != list(ordered_fieldnames):
        raise RuntimeError(f"pymavlink's {cls.msgname} wire order changed: {cls.ordered_fieldnames}; update hil_codec")
    payload = struct.Struct(cls.unpacker.format)
    zeros = payload.unpack(bytes(payload.size))
    light = _light_class(cls)
    scalars, arrays, strings, index = [], [], [], 0
    for name, n in zip(cls.ordered_fieldnames, cls.lengths, strict=True):  # pymavlink's decode: L == 1 is a scalar
        setter = light.__dict__[name].__set__
        if n == 1 and isinstance(zeros[index], bytes):  # a char array: one "Ns" item, a str once decoded
            strings.append((setter, index))
        elif n == 1:
            scalars.append((setter, index))
        else:
            arrays.append((setter, index, index + n))
        index += n
    if index != len(zeros):
        raise RuntimeError(f"{cls.msgname}: field lengths do not add up to its struct format")
    return _Wire(cls.id, cls.id & 0xFFFF, cls.id >> 16, bytes([cls.crc_extra]), payload, payload.size, light,
                 tuple(scalars), tuple(arrays), tuple(strings))  # fmt: skip


_SENSOR = _wire(
    mavlink.MAVLink_hil_sensor_message,
    ["time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag", "zmag", "abs_pressure",
     "diff_pressure", "pressure_alt", "temperature", "fields_updated", "id"],
)  # fmt: skip
_ODOMETRY = _wire(
    mavlink.MAVLink_odometry_message,
    ["time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed", "pose_covariance",
     "velocity_covariance", "frame_id", "child_frame_id", "reset_counter", "estimator_type", "quality"],
)  # fmt: skip
_STATE = _wire(
    mavlink.MAVLink_hil_state_quaternion_message,
    ["time_usec", "attitude_quaternion", "rollspeed", "pitchspeed", "yawspeed", "lat", "lon", "alt", "vx", "vy",
     "vz", "ind_airspeed", "true_airspeed", "xacc", "yacc", "zacc"],
)  # fmt: skip
_CONTROLS = _wire(mavlink.MAVLink_hil_actuator_controls_message, ["time_usec", "flags", "controls", "mode"])
_NAMED_VALUE = _wire(mavlink.MAVLink_named_value_float_message, ["time_boot_ms", "value", "name"])
_HOT = (_SENSOR, _ODOMETRY, _STATE, _CONTROLS, _NAMED_VALUE)
HOT_MESSAGE_IDS = frozenset(w.msgid for w in _HOT)
_HOT_BY_ID = {w.msgid: w for w in _HOT}


def _split_payload(
    cls: type[mavlink.MAVLink_message], head_fields: int, tail_values: tuple[float | int, ...]
) -> tuple[struct.Struct, bytes]:
    """A payload whose first ``head_fields`` fields (wire order) change and whose others are always
    ``tail_values``: a struct for the first, the packed bytes of the others (one copy per message)."""
    chars = cls.native_format.decode()[1:]  # one struct character per wire field
    fields = zip(chars[:head_fields], cls.lengths[:head_fields], strict=True)
    head = struct.Struct("<" + "".join(c if n == 1 else f"{n}{c}" for c, n in fields))
    head_values = sum(cls.lengths[:head_fields])
    tail = struct.Struct(cls.unpacker.format).pack(*[0] * head_values, *tail_values)[head.size :]
    return head, tail


# the constant trailing fields, in wire order, of what the builders of mavlink_bridge.hil send
_SENSOR_HEAD, _SENSOR_TAIL = _split_payload(
    mavlink.MAVLink_hil_sensor_message, 7, (0.0,) * 7 + (FIELDS_ACCEL_GYRO, 0)
)  # after time, accel and gyro: no magnetometer, no barometer, sensor id 0
_ODOMETRY_HEAD, _ODOMETRY_TAIL = _split_payload(
    mavlink.MAVLink_odometry_message,
    11,  # time, position, quaternion, velocity, rates; then covariances, frames, reset counter, estimator, quality
    (*UNKNOWN_COVARIANCE, *UNKNOWN_COVARIANCE, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 0,
     mavlink.MAV_ESTIMATOR_TYPE_MOCAP, ODOMETRY_QUALITY_PERCENT),
)  # fmt: skip
_UNUSED_CONTROLS = (0.0,) * 12  # controls[4..15]
_ZEROS = bytes(256)  # padding of truncated payloads (a payload is at most 255 bytes)
_FLOAT64 = np.dtype(np.float64)  # numpy's one native float64 descriptor: other float64 arrays take the slow path


def _c_string(raw: bytes) -> str:
    """A char array's field value as pymavlink 2.4.50 decodes it: its trailing NULs stripped (``decode``), then
    up to the first NUL, ASCII with U+FFFD for every other byte (the message's constructor)."""
    return raw.split(b"\x00", 1)[0].decode("ascii", "replace")


def _floats(values: Any) -> list[float]:
    """``[float(v) for v in values]``; for a float64 array its ``tolist()``, the same numbers ten times faster."""
    if type(values) is np.ndarray and values.dtype is _FLOAT64:
        return values.tolist()
    return [float(v) for v in values]


def _same_numbers(values: Any) -> Any:
    """``values`` with the arithmetic and rounding of its elements unchanged: a float64 array as Python floats (the
    same IEEE doubles, and ``round`` of either gives the same int or raises alike), anything else as it is."""
    if type(values) is np.ndarray and values.dtype is _FLOAT64:
        return values.tolist()
    return values


def _clamp_round(value: float, limit: int) -> int:
    """``int(max(-limit, min(limit, round(value))))``, the builders' expression, without the calls of max and min
    (NaN and infinities raise in round)."""
    rounded = int(round(value))
    return limit if rounded > limit else -limit if rounded < -limit else rounded


def hil_state_quaternion_fields(
    time_us: int,
    pos_ned: Any,
    euler: Any,
    omega_b: Any,
    vel_ned: Any,
    acc_b: Any,
    home: tuple[float, float, float] | None = None,
) -> tuple[Any, ...]:
    """HIL_STATE_QUATERNION's 16 fields in pymavlink's constructor order (the quaternion a 4-tuple): ground truth,
    with the NED position mapped to latitude/longitude around PX4's default home (spherical approximation), or
    exactly (WGS-84) around ``home`` = (lat deg, lon deg, alt m AMSL); velocities cm/s and accelerations mG,
    clamped to int16, speed cm/s to uint16. Shared by the pymavlink builder and :meth:`HilFrames`."""
    pos_ned, vel_ned, acc_b = _same_numbers(pos_ned), _same_numbers(vel_ned), _same_numbers(acc_b)
    if home is None:
        lat = HOME_LAT_DEG + math.degrees(pos_ned[0] / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(pos_ned[1] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        alt_m = HOME_ALT_M - float(pos_ned[2])
    else:
        lat, lon, alt_m = geodetic_from_ned(float(pos_ned[0]), float(pos_ned[1]), float(pos_ned[2]), *home)
    alt_mm = int(round(alt_m * 1000.0))
    vx, vy, vz = [_clamp_round(v * 100.0, INT16_LIMIT) for v in vel_ned]
    ax, ay, az = [_clamp_round(a / STANDARD_GRAVITY_M_S2 * 1000.0, INT16_LIMIT) for a in acc_b]
    speed_cm = int(min(UINT16_LIMIT, round(math.hypot(*vel_ned) * 100.0)))
    quat = quat_from_euler(*_floats(euler))
    p, q, r = _floats(omega_b)
    lat_e7, lon_e7 = int(round(lat * 1e7)), int(round(lon * 1e7))
    return (time_us, quat, p, q, r, lat_e7, lon_e7, alt_mm, vx, vy, vz, speed_cm, speed_cm, ax, ay, az)


class HilFrames:
    """One lockstep step's outgoing frames in one preallocated buffer: the five hot messages encoded here,
    anything else packed by pymavlink, each with the next sequence number of ``mav``.

    Per step: :meth:`reset`, append the messages in sending order, then send :meth:`view` (valid until the
    next :meth:`reset`) and log each frame of :meth:`spans`. Unsigned frames only (the simulator link is not
    signed): a ``mav`` that signs its outgoing messages is refused at :meth:`reset`.
    """

    def __init__(self, mav: mavlink.MAVLink, capacity_bytes: int = 1024) -> None:
        self.mav = mav
        self._buf = bytearray(capacity_bytes)
        self._view = memoryview(self._buf)
        self._ends: list[int] = []  # each frame's end offset; the next one starts there
        self._end = 0
        self.t_reset_s = time.perf_counter()  # when the step's encoding began (MavlinkStream's t_send_s)

    def __len__(self) -> int:
        """Frames in the buffer."""
        return len(self._ends)

    def reset(self) -> None:
        """Empty the buffer for a new step."""
        if self.mav.signing.sign_outgoing:
            raise RuntimeError("HilFrames encodes unsigned frames only; this MAVLink link signs its messages")
        self._ends.clear()
        self._end = 0
        self.t_reset_s = time.perf_counter()

    def view(self) -> memoryview:
        """The frames, back to back, as one memoryview of the buffer (overwritten by the next step)."""
        return self._view[: self._end]

    def spans(self) -> list[tuple[int, int]]:
        """Each frame's (start, end) byte offsets in :meth:`view`, in sending order."""
        return list(zip([0, *self._ends[:-1]], self._ends, strict=True))

    # -- the hot messages: same arguments and values as the builders of mavlink_bridge.hil ---------------------
    def hil_sensor(self, time_us: int, accel_b: Any, gyro_b: Any) -> None:
        """IMU sample: specific force and body rates in FRD (magnetometer and barometer not simulated)."""
        start = self._reserve(_SENSOR)
        head = start + HEADER_LEN_V2
        _SENSOR_HEAD.pack_into(self._buf, head, time_us, *_floats(accel_b), *_floats(gyro_b))
        self._buf[head + _SENSOR_HEAD.size : head + _SENSOR.size] = _SENSOR_TAIL
        self._seal(_SENSOR, start)

    def odometry(self, time_us: int, pos_ned: Any, euler: Any, vel_b: Any, omega_b: Any) -> None:
        """Mocap-style odometry: pose in LOCAL_NED (ZYX Euler angles sent as a quaternion), velocity and rates in
        BODY_FRD, covariances unknown."""
        start = self._reserve(_ODOMETRY)
        head = start + HEADER_LEN_V2
        quat = quat_from_euler(*_floats(euler))
        _ODOMETRY_HEAD.pack_into(self._buf, head, time_us, *_floats(pos_ned), *quat, *_floats(vel_b),
                                 *_floats(omega_b))  # fmt: skip
        self._buf[head + _ODOMETRY_HEAD.size : head + _ODOMETRY.size] = _ODOMETRY_TAIL
        self._seal(_ODOMETRY, start)

    def hil_state_quaternion(
        self,
        time_us: int,
        pos_ned: Any,
        euler: Any,
        omega_b: Any,
        vel_ned: Any,
        acc_b: Any,
        home: tuple[float, float, float] | None = None,
    ) -> None:
        """Ground truth: see :func:`hil_state_quaternion_fields`."""
        t, quat, *rest = hil_state_quaternion_fields(time_us, pos_ned, euler, omega_b, vel_ned, acc_b, home)
        start = self._reserve(_STATE)
        _STATE.payload.pack_into(self._buf, start + HEADER_LEN_V2, t, *quat, *rest)
        self._seal(_STATE, start)

    def actuator_controls(self, time_us: int, motors: Any, armed: bool) -> None:
        """The flight stack's answer: controls[0..3] = motors in PX4 quad-X order, all zero when disarmed; the
        armed bit in ``mode``, the lockstep bit in ``flags``."""
        if armed:
            c0, c1, c2, c3 = float(motors[0]), float(motors[1]), float(motors[2]), float(motors[3])
            mode = MODE_ARMED
        else:
            c0 = c1 = c2 = c3 = 0.0
            mode = MODE_DISARMED
        start = self._reserve(_CONTROLS)
        _CONTROLS.payload.pack_into(self._buf, start + HEADER_LEN_V2, time_us, HIL_FLAG_LOCKSTEP, c0, c1, c2, c3,
                                    *_UNUSED_CONTROLS, mode)  # fmt: skip
        self._seal(_CONTROLS, start)

    def named_value(self, time_boot_ms: int, name: str, value: float) -> None:
        """NAMED_VALUE_FLOAT, the plant's payload truth: ``name`` encoded (UTF-8) into char[10], NUL-padded or cut
        to 10 bytes as pymavlink packs it, ``value`` as a float32 (beyond float32's range raises OverflowError,
        as pymavlink's pack does); ``time_boot_ms`` a uint32."""
        raw = name.encode()
        number = float(value)  # in the builder's order: a bad name fails before a bad value
        start = self._reserve(_NAMED_VALUE)
        _NAMED_VALUE.payload.pack_into(self._buf, start + HEADER_LEN_V2, time_boot_ms, number, raw)
        self._seal(_NAMED_VALUE, start)

    # -- the cold path ---------------------------------------------------------------------------------------------
    def append_message(self, msg: mavlink.MAVLink_message) -> None:
        """Any other message, packed by pymavlink (STATUSTEXT, HEARTBEAT, COMMAND_ACK, ...)."""
        packet = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        start = self._end
        end = start + len(packet)
        if end > len(self._buf):
            self._grow(end)
        self._buf[start:end] = packet
        self._end = end
        self._ends.append(end)

    # -- framing ---------------------------------------------------------------------------------------------------
    def _reserve(self, wire: _Wire) -> int:
        """Where the next frame starts, with room for its untruncated payload."""
        start = self._end
        if start + HEADER_LEN_V2 + wire.size + CRC_LEN > len(self._buf):
            self._grow(start + HEADER_LEN_V2 + wire.size + CRC_LEN)
        return start

    def _grow(self, needed_bytes: int) -> None:
        """A bigger buffer (a new one: views handed out of the old one stay valid, and it is never resized)."""
        new = bytearray(max(needed_bytes, 2 * len(self._buf)))
        new[: self._end] = self._view[: self._end]
        self._buf = new
        self._view = memoryview(new)

    def _seal(self, wire: _Wire, start: int) -> None:
        """Finish the frame whose payload is in place: cut its trailing zero bytes (MAVLink 2; pymavlink keeps at
        least one), write the header with the next sequence number, append the CRC."""
        buf = self._buf
        end = start + HEADER_LEN_V2 + wire.size
        if buf[end - 1] == 0:  # one rstrip, not a loop per byte (a short NAMED_VALUE_FLOAT name ends in 9 NULs)
            shortest = start + HEADER_LEN_V2 + 1
            end = shortest + len(buf[shortest:end].rstrip(b"\x00"))
        mav = self.mav
        seq = mav.seq
        _HEADER_V2.pack_into(buf, start, MARKER_V2, end - start - HEADER_LEN_V2, 0, 0, seq, mav.srcSystem,
                             mav.srcComponent, wire.msgid_low16, wire.msgid_high8)  # fmt: skip
        mav.seq = (seq + 1) % 256
        _CRC.pack_into(buf, end, _crc16(wire.crc_extra, _crc16(self._view[start + 1 : end], CRC_SEED)))
        self._end = end + CRC_LEN
        self._ends.append(self._end)


def _unit_end(buf: bytes, start: int, n: int) -> int | None:
    """Where pymavlink's robust parser ends the unit that starts at ``buf[start]``, of the ``n`` bytes there: a
    garbage run at the next marker (or at the end of what has arrived), a frame after the payload its length byte
    gives, the CRC and, if flagged, the signature; None if the frame has not all arrived."""
    marker = buf[start]
    if marker != MARKER_V2 and marker != MARKER_V1:
        found = _MARKER.search(buf, start)
        return n if found is None else found.start()
    if n - start < 3:
        return None
    if marker == MARKER_V2:
        signature = SIGNATURE_LEN if buf[start + 2] & SIGNED_FLAG else 0
        end = start + HEADER_LEN_V2 + buf[start + 1] + CRC_LEN + signature
    else:
        end = start + HEADER_LEN_V1 + buf[start + 1] + CRC_LEN
    return end if end <= n else None


class FrameParser:
    """A TCP stream's MAVLink messages, in stream order: the five hot messages decoded here, the rest by pymavlink.

    The bytes are cut into units exactly as pymavlink's robust parser cuts its buffer: a run of bytes up to
    the next 0xFD/0xFE (or the end of what has arrived) is garbage, one BAD_DATA; a unit starting with a
    marker is as long as its length byte says (header, payload, CRC and, if flagged, the signature) and is
    parsed once it has all arrived. A unit that is an unsigned MAVLink 2 frame (incompat flags 0) of a hot
    message id with a good CRC is decoded here; every other unit is handed whole to ``mav.parse_buffer``,
    whose buffer is empty before and after, so it returns exactly the one message (or BAD_DATA) it would
    have returned for that unit in the whole stream. The messages, their order and the BAD_DATA are
    therefore pymavlink's on every input. Hot frames go to pymavlink too while ``mav`` checks signatures or
    has a callback, so both behave as they do there.

    Kept as pymavlink keeps them: ``total_bytes_received``, ``total_packets_received``, and everything
    pymavlink counts itself (receive errors, signature counters). Not kept: ``mav.expected_length``
    (``bytes_needed()``), which describes the last unit handed to it.
    """

    def __init__(self, mav: mavlink.MAVLink) -> None:
        if not mav.robust_parsing:
            raise ValueError("FrameParser reproduces pymavlink's robust parsing: set mav.robust_parsing = True")
        if mav.buf_len() != 0:
            raise ValueError("FrameParser needs a MAVLink parser with nothing buffered")
        self.mav = mav
        self._rest = b""  # the start of a unit that has not fully arrived

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        """Messages completed by ``data`` (BAD_DATA included), in stream order."""
        self.mav.total_bytes_received += len(data)
        buf = self._rest + bytes(data) if self._rest else bytes(data)
        view = memoryview(buf)
        fast = self.mav.signing.secret_key is None and self.mav.callback is None
        out: list[Message] = []
        n = len(buf)
        i = 0
        try:
            while i < n:
                end = _unit_end(buf, i, n)
                if end is None:
                    break
                start, i = i, end  # consumed before it is parsed, as pymavlink does: an exception loses this unit only
                hot = fast and buf[start] == MARKER_V2 and buf[start + 2] == 0  # unsigned, no unknown flags
                msg = self._decode_hot(buf, view, start, end) if hot else None
                if msg is None:
                    out += self._delegate(buf[start:end])
                else:
                    out.append(msg)
        finally:
            self._rest = buf[i:]
        return out

    def _delegate(self, unit: bytes) -> list[Message]:
        """One framing unit parsed by pymavlink (which counts its bytes itself)."""
        self.mav.total_bytes_received -= len(unit)
        return self.mav.parse_buffer(unit) or []

    def _decode_hot(self, buf: bytes, view: memoryview, start: int, end: int) -> HotMessage | None:
        """The unsigned MAVLink 2 frame buf[start:end] as a HotMessage; None if it is not a hot message or its
        CRC is wrong (pymavlink then says so)."""
        wire = _HOT_BY_ID.get(buf[start + 7] | buf[start + 8] << 8 | buf[start + 9] << 16)
        if wire is None:
            return None
        crc_end = end - CRC_LEN
        if _crc16(wire.crc_extra, _crc16(view[start + 1 : crc_end], CRC_SEED)) != buf[crc_end] | buf[crc_end + 1] << 8:
            return None
        first = start + HEADER_LEN_V2
        if crc_end - first == wire.size:
            values = wire.payload.unpack_from(buf, first)
        else:  # truncated (trailing zeros cut) or longer than this dialect's message: pymavlink pads or cuts
            payload = buf[first : min(crc_end, first + wire.size)]
            values = wire.payload.unpack(payload + _ZEROS[: wire.size - len(payload)])
        msg = wire.light.__new__(wire.light)
        msg._msgbuf = buf[start:end]
        for setter, index in wire.scalars:
            setter(msg, values[index])
        for setter, first_index, end_index in wire.arrays:
            setter(msg, list(values[first_index:end_index]))
        for setter, index in wire.strings:
            setter(msg, _c_string(values[index]))
        self.mav.total_packets_received += 1
        return msg
