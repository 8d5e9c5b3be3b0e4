"""PX4's simulator interface (HIL messages) between the plant and the flight stacks, over TCP.

The plant is the TCP server on 4560 + instance; the flight stack connects and sends a HEARTBEAT;
then, each lockstep step, the plant sends HIL_SENSOR (IMU), ODOMETRY (local NED pose, body-frame
velocity and rates, like a motion-capture feed) and, at a lower rate, HIL_STATE_QUATERNION (ground
truth), all stamped with the simulated ``time_usec``; the flight stack answers HIL_ACTUATOR_CONTROLS
with the same ``time_usec`` (normalized motor commands in PX4's quad-X order, the armed bit in
``mode``, the lockstep bit in ``flags``).
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import time
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ground import kinematics as kin
from ground.kinematics import quat_from_euler
from mavlink_bridge.hil_codec import (
    FIELDS_ACCEL_GYRO,
    HIL_FLAG_LOCKSTEP,
    MODE_ARMED,
    UNKNOWN_COVARIANCE,
    FrameParser,
    HilFrames,
    Message,
    hil_state_quaternion_fields,
)
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger(__name__)

FIELDS_MAG = 0b111 << 6  # xyz magnetometer
FIELDS_BARO = (1 << 9) | (1 << 11) | (1 << 12)  # abs_pressure, pressure_alt, temperature (PX4's SensorSource::BARO)
GPS_COG_UNKNOWN = 65535
GPS_MIN_SPEED_FOR_COG_M_S = 0.1  # below this the course over ground is reported unknown
GRIPPER_RELEASE = float(mavlink.GRIPPER_ACTION_RELEASE)  # MAV_CMD_DO_GRIPPER param2
RELEASED_NAME = "RELEASED"  # NAMED_VALUE_FLOAT from the plant: 1 once the release hook has opened


def euler_from_quat(q: tuple[float, float, float, float] | list[float], out: np.ndarray) -> None:
    """Unit quaternion (w, x, y, z) -> ZYX Euler angles phi, theta, psi into ``out``."""
    out[0], out[1], out[2] = kin.euler_from_quat(*(float(v) for v in q))


class MavlinkStream:
    """One MAVLink v2 connection over a connected TCP socket: packing, parsing, counters, tlog.

    Received bytes go through a :class:`~mavlink_bridge.hil_codec.FrameParser`: the five lockstep messages
    are decoded by it, everything else by pymavlink's robust parser, with pymavlink's results. Garbage in
    the byte stream is skipped and counted in ``bad_data``; a message of an unexpected type is the
    caller's to count. ``frames`` is the stream's encoder for a lockstep step (:meth:`send_frames`).
    """

    def __init__(
        self,
        sock: socket.socket,
        src_system: int,
        src_component: int,
        tlog: TlogWriter | None = None,
        clock_us: Callable[[], int] | None = None,
    ) -> None:
        self.sock = sock
        if sock.family in (socket.AF_INET, socket.AF_INET6):  # TCP; a Unix stream socket has no Nagle
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.mav = mavlink.MAVLink(None, srcSystem=src_system, srcComponent=src_component)
        self.mav.robust_parsing = True
        self.parser = FrameParser(self.mav)
        self.frames = HilFrames(self.mav)  # one step's outgoing frames, numbered by self.mav like _pack
        self.tlog = tlog
        self.clock_us = clock_us or (lambda: int(time.time() * 1e6))
        self.bad_data = 0
        self.received = 0
        self.sent = 0
        self.closed = False
        self._timeout_s: float | None = -1.0  # poll's wait, as last set (-1: not yet)
        # where the time goes (bench/sitl_speed.py): packing+sending, blocked waiting, parsing
        self.t_send_s = 0.0
        self.t_wait_s = 0.0
        self.t_parse_s = 0.0

    def send(self, msg: mavlink.MAVLink_message) -> None:
        t0 = time.perf_counter()
        buf = self._pack(msg)
        self.sock.sendall(buf)
        self.t_send_s += time.perf_counter() - t0
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write(self.clock_us(), buf)

    def send_many(self, msgs: list[mavlink.MAVLink_message]) -> None:
        """Pack several messages into one send (one syscall per lockstep step)."""
        t0 = time.perf_counter()
        bufs = [self._pack(m) for m in msgs]
        self.sock.sendall(b"".join(bufs))
        self.t_send_s += time.perf_counter() - t0
        self.sent += len(bufs)
        if self.tlog is not None:
            now = self.clock_us()
            for b in bufs:
                self.tlog.write(now, b)

    def send_frames(self, frames: HilFrames) -> None:
        """Send a step's frames encoded into ``frames`` (this stream's :attr:`frames`) in one ``sendall``;
        ``t_send_s`` counts from the frames' reset (their encoding) to the end of the send."""
        if frames.mav is not self.mav:
            raise ValueError("the frames were numbered by another MAVLink link than this stream's")
        view = frames.view()
        self.sock.sendall(view)
        self.t_send_s += time.perf_counter() - frames.t_reset_s
        self.sent += len(frames)
        if self.tlog is not None:
            now = self.clock_us()
            for start, end in frames.spans():
                self.tlog.write(now, bytes(view[start:end]))

    def _pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack with the next sequence number (pymavlink's pack does not advance it; send does)."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def poll(self, timeout_s: float | None) -> list[Message]:
        """Messages available now, waiting up to ``timeout_s`` for the first bytes; [] on timeout.

        Sets ``closed`` when the peer closed the connection.
        """
        if timeout_s != self._timeout_s:
            self._set_timeout(timeout_s)
        t0 = time.perf_counter()
        try:
            data = self.sock.recv(65536)
        except (TimeoutError, BlockingIOError):  # SO_RCVTIMEO elapsed, or nothing there without waiting
            return []
        except (ConnectionResetError, BrokenPipeError):
            data = b""
        finally:
            self.t_wait_s += time.perf_counter() - t0
        if not data:
            self.closed = True
            return []
        return self._parse(data)

    def _set_timeout(self, timeout_s: float | None) -> None:
        """How ``poll`` waits, set only when it changes: one ``recv`` syscall per read.

        Python's own socket timeout makes every read a ``poll`` + ``recv`` (and every ``settimeout`` an
        ``ioctl``); a blocking socket with the kernel's SO_RCVTIMEO (and SO_SNDTIMEO, so a stalled peer
        cannot block a send for ever) waits in the ``recv`` itself. 0 is a non-blocking read.
        """
        self._timeout_s = timeout_s
        if timeout_s == 0.0:
            self.sock.settimeout(0.0)
            return
        self.sock.settimeout(None)
        whole = 0.0 if timeout_s is None else max(timeout_s, 1e-6)  # 0 in SO_RCVTIMEO: no timeout
        tv = struct.pack("ll", int(whole), int(round((whole - int(whole)) * 1e6)))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, tv)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, tv)

    def _parse(self, data: bytes) -> list[Message]:
        t0 = time.perf_counter()
        msgs = self.parser.feed(data)
        self.t_parse_s += time.perf_counter() - t0
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
                continue
            good.append(m)
            if self.tlog is not None:
                self.tlog.write(self.clock_us(), m.get_msgbuf())
        self.received += len(good)
        return good

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        finally:
            if self.tlog is not None:
                self.tlog.close()


def heartbeat(armed: bool) -> mavlink.MAVLink_heartbeat_message:
    """A flight stack's HEARTBEAT: a quadrotor with a generic autopilot (it is neither PX4 nor ArduPilot)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base, 0, status, 3
    )


def hil_sensor(time_us: int, accel_b: np.ndarray, gyro_b: np.ndarray) -> mavlink.MAVLink_hil_sensor_message:
    """IMU sample: specific force and body rates in FRD (magnetometer and barometer not simulated)."""
    return mavlink.MAVLink_hil_sensor_message(
        time_us, *map(float, accel_b), *map(float, gyro_b), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, FIELDS_ACCEL_GYRO, 0
    )


def hil_sensor_full(
    time_us: int,
    accel_b: np.ndarray,
    gyro_b: np.ndarray,
    mag_b_gauss: np.ndarray | None,
    baro: tuple[float, float, float] | None,
) -> mavlink.MAVLink_hil_sensor_message:
    """PX4's simulator HIL_SENSOR (sensor id 0, the one PX4's lockstep follows): IMU every step, the
    magnetometer (gauss) and the barometer (abs pressure hPa, pressure altitude m, temperature degC) when
    they have a new sample; ``fields_updated`` says which (PX4 takes only the fields whose bits are set)."""
    fields = FIELDS_ACCEL_GYRO
    mx = my = mz = 0.0
    p_hpa = alt = temp = 0.0
    if mag_b_gauss is not None:
        fields |= FIELDS_MAG
        mx, my, mz = (float(v) for v in mag_b_gauss)
    if baro is not None:
        fields |= FIELDS_BARO
        p_hpa, alt, temp = baro
    return mavlink.MAVLink_hil_sensor_message(
        time_us, *map(float, accel_b), *map(float, gyro_b), mx, my, mz, p_hpa, 0.0, alt, temp, fields, 0
    )


def hil_gps(
    time_us: int,
    lat_deg: float,
    lon_deg: float,
    alt_m: float,
    vel_ned_m_s: np.ndarray,
    eph_m: float,
    epv_m: float,
    fix_type: int,
    satellites: int,
) -> mavlink.MAVLink_hil_gps_message:
    """HIL_GPS as PX4's simulator reads it: lat/lon 1e7 deg, alt mm AMSL, eph/epv cm, velocities cm/s, course
    over ground cdeg (unknown when hardly moving), no yaw (0)."""
    vn, ve, vd = (float(v) for v in vel_ned_m_s)
    speed = math.hypot(vn, ve)
    cog = GPS_COG_UNKNOWN
    if speed >= GPS_MIN_SPEED_FOR_COG_M_S:
        cog = int(round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0)) % 36000
    cm = [int(max(-32767, min(32767, round(v * 100.0)))) for v in (vn, ve, vd)]
    return mavlink.MAVLink_hil_gps_message(
        time_us, fix_type, int(round(lat_deg * 1e7)), int(round(lon_deg * 1e7)), int(round(alt_m * 1000.0)),
        int(min(65535, round(eph_m * 100.0))), int(min(65535, round(epv_m * 100.0))),
        int(min(65535, round(speed * 100.0))), *cm, cog, satellites, 0, 0,
    )  # fmt: skip


def odometry(
    time_us: int, pos_ned: np.ndarray, euler: np.ndarray, vel_b: np.ndarray, omega_b: np.ndarray
) -> mavlink.MAVLink_odometry_message:
    """Mocap-style odometry: pose in LOCAL_NED, velocity and rates in BODY_FRD."""
    return mavlink.MAVLink_odometry_message(
        time_us,
        mavlink.MAV_FRAME_LOCAL_NED,
        mavlink.MAV_FRAME_BODY_FRD,
        *map(float, pos_ned),
        quat_from_euler(*map(float, euler)),
        *map(float, vel_b),
        *map(float, omega_b),
        UNKNOWN_COVARIANCE,
        UNKNOWN_COVARIANCE,
        0,
        mavlink.MAV_ESTIMATOR_TYPE_MOCAP,
        100,
    )


def hil_state_quaternion(
    time_us: int,
    pos_ned: np.ndarray,
    euler: np.ndarray,
    omega_b: np.ndarray,
    vel_ned: np.ndarray,
    acc_b: np.ndarray,
    home: tuple[float, float, float] | None = None,
) -> mavlink.MAVLink_hil_state_quaternion_message:
    """Ground truth, with NED position mapped to latitude/longitude around PX4's default home (spherical
    approximation), or exactly (WGS-84) around ``home`` = (lat deg, lon deg, alt m AMSL): the fields of
    :func:`mavlink_bridge.hil_codec.hil_state_quaternion_fields`, which the plant's encoder shares."""
    fields = hil_state_quaternion_fields(time_us, pos_ned, euler, omega_b, vel_ned, acc_b, home)
    return mavlink.MAVLink_hil_state_quaternion_message(*fields)


def actuator_controls(time_us: int, motors: np.ndarray, armed: bool) -> mavlink.MAVLink_hil_actuator_controls_message:
    """The flight stack's answer: controls[0..3] = motors in PX4 quad-X order, all zero when disarmed."""
    controls = [0.0] * 16
    if armed:
        for j in range(4):
            controls[j] = float(motors[j])
    mode = MODE_ARMED if armed else mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    return mavlink.MAVLink_hil_actuator_controls_message(time_us, controls, mode, HIL_FLAG_LOCKSTEP)


def gripper_release(target_system: int) -> mavlink.MAVLink_command_long_message:
    """The flight stack asks the plant to open the Y cable's release hook (MAV_CMD_DO_GRIPPER)."""
    return mavlink.MAVLink_command_long_message(
        target_system, 0, mavlink.MAV_CMD_DO_GRIPPER, 0, 1.0, GRIPPER_RELEASE, 0, 0, 0, 0, 0
    )


def named_value(time_boot_ms: int, name: str, value: float) -> mavlink.MAVLink_named_value_float_message:
    """NAMED_VALUE_FLOAT (name char[10]): the simulator's payload truth for the flight stacks."""
    return mavlink.MAVLink_named_value_float_message(time_boot_ms, name.encode(), float(value))


def statustext(severity: int, text: str) -> mavlink.MAVLink_statustext_message:
    return mavlink.MAVLink_statustext_message(severity, text[:50].encode())
