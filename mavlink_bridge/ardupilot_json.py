"""ArduPilot SITL's JSON physics interface (``--model JSON``, libraries/SITL/SIM_JSON.cpp): the wire formats, pure.

ArduPilot sends, each physics step, one binary servo packet by UDP to the physics backend (port 9002 + 10 x
instance), and waits for one line of JSON back:

* servo packet, little-endian: ``uint16 magic`` (18458: 16 channels; 29569: 32 with SERVO_32_ENABLE),
  ``uint16 frame_rate`` (the step rate ArduPilot asks for, SIM_RATE_HZ), ``uint32 frame_count`` (+1 per
  step; re-sent unchanged after 1 s without an answer), ``uint16 pwm[16 | 32]`` (microseconds);
* the answer: ``\\n{...}\\n`` with ``timestamp`` (s, the physics time: ArduPilot's clock follows it),
  ``imu.gyro`` (rad/s) and ``imu.accel_body`` (specific force, m/s^2) in the body frame (FRD),
  ``position`` and ``velocity`` NED (m, m/s) about the vehicle's start (``--home``), and ``quaternion``
  (w, x, y, z; body to NED). ArduPilot's parser looks for ``"key":`` and then reads ``[%f, %f, %f]``: the
  arrays are written ``[a,b,c]`` with no space after the colon, which its sscanf accepts.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

MAGIC_16 = 18458
MAGIC_32 = 29569
HEADER = struct.Struct("<HHI")
PACKET_16 = HEADER.size + 2 * 16
PACKET_32 = HEADER.size + 2 * 32


@dataclass(frozen=True)
class ServoPacket:
    frame_rate_hz: int
    frame_count: int
    pwm_us: tuple[int, ...]


def parse_servo_packet(data: bytes) -> ServoPacket | None:
    """The servo packet in ``data``, or None if it is not one (wrong size or magic)."""
    if len(data) == PACKET_16:
        magic, n = MAGIC_16, 16
    elif len(data) == PACKET_32:
        magic, n = MAGIC_32, 32
    else:
        return None
    got, rate, count = HEADER.unpack_from(data)
    if got != magic:
        return None
    return ServoPacket(rate, count, struct.unpack_from(f"<{n}H", data, HEADER.size))


def servo_packet(frame_rate_hz: int, frame_count: int, pwm_us: Sequence[int]) -> bytes:
    """The packet ArduPilot sends (16 or 32 channels), for tests and tools."""
    n = len(pwm_us)
    if n not in (16, 32):
        raise ValueError(f"16 or 32 channels, got {n}")
    return HEADER.pack(MAGIC_16 if n == 16 else MAGIC_32, frame_rate_hz, frame_count) + struct.pack(f"<{n}H", *pwm_us)


def _vec(values: Sequence[float]) -> str:
    out = []
    for v in values:
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"non-finite value {values!r}")
        out.append(repr(f))
    return "[" + ",".join(out) + "]"


def sensor_line(
    timestamp_s: float,
    gyro_b: Sequence[float],
    accel_b: Sequence[float],
    pos_ned_m: Sequence[float],
    vel_ned_m_s: Sequence[float],
    q_wxyz: Sequence[float],
) -> bytes:
    """One answer: the JSON line ArduPilot parses, framed by newlines; ValueError on a non-finite value
    (ArduPilot would read it as a number and fly on it)."""
    if not math.isfinite(timestamp_s):
        raise ValueError(f"non-finite timestamp {timestamp_s}")
    body = (
        f'{{"timestamp":{timestamp_s!r},"imu":{{"gyro":{_vec(gyro_b)},"accel_body":{_vec(accel_b)}}},'
        f'"position":{_vec(pos_ned_m)},"velocity":{_vec(vel_ned_m_s)},"quaternion":{_vec(q_wxyz)}}}'
    )
    return ("\n" + body + "\n").encode()
