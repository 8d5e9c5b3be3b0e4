"""The ground-station side of one vehicle's flight stack: MAVLink 2 over UDP, serviced once per tick.

``GcsLink`` owns a non-blocking UDP socket. The flight-stack process calls ``update_state(meas)``
with the tick's measurements and ``service(t_s)`` with the simulated time, once per tick; each
``service`` drains the datagrams that arrived, answers them, and sends the telemetry that is due
by simulated time (so rates hold at any simulation speed, and a paused simulation is silent). No
thread, no clock of its own, no blocking call: the link cannot stall the control loop, and a
test drives it deterministically with the real ``FlightStack`` and real sockets.

Addressing. Telemetry, STATUSTEXT and the PARAM_VALUE that answers a PARAM_SET go to ``gcs_addr``
(UDP 14550 by default, like PX4) and to every ground station that has sent us a valid message
(at most ``MAX_KNOWN_GCS``, forgotten after ``GCS_TIMEOUT_S`` of simulated silence). Other answers
(parameter lists and reads, COMMAND_ACK, requested messages, TIMESYNC) go to the sender only. Each
destination has its own MAVLink sequence counter. Messages addressed to another system or
component are ignored.

Messages sent

* HEARTBEAT at 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC, base_mode CUSTOM_MODE_ENABLED
  (+ SAFETY_ARMED when armed), system_status ACTIVE when armed, STANDBY otherwise.
* Streams (rates in Hz, ``DEFAULT_STREAM_RATES_HZ``, changed by MAV_CMD_SET_MESSAGE_INTERVAL):
  ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED (from ``update_state``; not sent before it),
  ATTITUDE_TARGET (filtered roll/pitch reference, yaw reference, thrust / max thrust; body rates
  flagged ignored), POSITION_TARGET_LOCAL_NED (xi_d, xi_d'; accelerations flagged ignored),
  SYS_STATUS (no battery: voltage UINT16_MAX, current and remaining -1; errors_comm = bad datagrams)
  and NAMED_VALUE_FLOAT (the whole set below at the stream's rate).
* NAMED_VALUE_FLOAT names (char[10]); a value that is not finite, or comes from a missing ``truth``,
  is not sent:

  ========== ======= ===================================================================
  name       unit    meaning
  ========== ======= ===================================================================
  L          m       measured formation size ``truth()["L"]`` (ground truth or estimate)
  L_D        m       formation-size reference L_d the stack flies (``formation_size[0]``)
  FYAW       rad     formation-yaw reference: delta_d (vehicle 1), psi_1 (vehicle 2)
  ALPHA      rad     payload swing alpha (forward-backward), ``truth()["alpha"]``
  BETA       rad     payload swing beta (lateral), ``truth()["beta"]``
  TENSION    N       lower-cable tension T_p, ``truth()["tension"]``
  UDE_X      m/s^2   UDE estimate f_hat of the x channel (also UDE_Y, UDE_Z)
  UDE_PSI    rad/s^2 UDE estimate of the yaw channel
  UDE_PHI    rad/s^2 UDE estimate of the roll channel
  UDE_THE    rad/s^2 UDE estimate of the pitch channel
  PEER_MISS  -       peer packets missed so far (``FlightStack.peer_missing``)
  HOLDING    0/1     1 while vehicle 2 holds position because vehicle 1's packets stopped
  ========== ======= ===================================================================

Messages handled

* PARAM_REQUEST_LIST (every PARAM_VALUE with index and count, ``PARAMS_PER_SERVICE`` per tick),
  PARAM_REQUEST_READ (by index, or by id when the index is -1), PARAM_SET (always answered with a
  PARAM_VALUE holding the new value, or the old one when refused; a refusal also sends a WARNING
  STATUSTEXT with the reason; an accepted gain change is applied with ``stack.apply_gains`` at once).
* COMMAND_LONG and COMMAND_INT, every one answered with COMMAND_ACK: SET_MESSAGE_INTERVAL (511),
  GET_MESSAGE_INTERVAL (510), REQUEST_MESSAGE (512: AUTOPILOT_VERSION, PROTOCOL_VERSION, HEARTBEAT,
  MESSAGE_INTERVAL and every streamed message), REQUEST_PROTOCOL_VERSION (519),
  REQUEST_AUTOPILOT_CAPABILITIES (520), DO_GRIPPER (211: param2 0 releases the payload through
  ``on_release``). COMPONENT_ARM_DISARM is checked here (param1 0/1; disarm in flight needs
  param2 = 21196) and then decided by ``on_command``, like every other command (NAV_TAKEOFF,
  NAV_LAND, DO_SET_MODE, NAV_LOITER_UNLIM, ...); without ``on_command`` they are UNSUPPORTED.
  Bad parameters give DENIED; a failing hook gives FAILED.
* TIMESYNC with tc1 == 0 is answered with tc1 = simulated time in ns and the request's ts1.
* HEARTBEAT and any other valid message only register the sender as a ground station.

Robustness: garbage bytes, truncated datagrams, unknown message ids, bad CRCs, NaN parameters and
exceptions in hooks are counted (``stats()``), logged and otherwise ignored.

PROTOCOL_VERSION (id 300) is missing from pymavlink's ``common`` dialect (it is a work-in-progress
message upstream), so it is defined here and registered in that dialect's ``mavlink_map``, which
lets every pymavlink parser in the process decode it.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack.vehicle import FlightStack, Measurements
from ground.sitl_config import GCS_STREAMS
from mavlink_bridge.datagrams import DatagramParser, receive_datagrams
from mavlink_bridge.hil import quat_from_euler
from mavlink_bridge.params import PARAM_ID_LEN, ParamTable
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger(__name__)

GCS_PORT = 14550  # QGroundControl's default listening port (every PX4 instance sends there)
DEFAULT_GCS_ADDR = ("127.0.0.1", GCS_PORT)
HEARTBEAT_HZ = 1.0
MAVLINK_VERSION_FIELD = 3  # HEARTBEAT.mavlink_version
MAVLINK2_VERSION = 200  # PROTOCOL_VERSION: version * 100
MAVLINK1_VERSION = 100
DISARM_FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that forces a disarm (PX4, ArduPilot)
MAX_RX_PER_SERVICE = 64  # bounded work per tick: a flood cannot stall the control loop
MAX_KNOWN_GCS = 8
GCS_TIMEOUT_S = 30.0  # simulated seconds of silence after which a ground station is forgotten
PARAMS_PER_SERVICE = 10  # PARAM_VALUEs of a list answer sent per tick (per requester)
STATUSTEXT_LEN = 50
NAMED_VALUE_LEN = 10
MIN_INTERVAL_US = 1000  # fastest stream accepted by SET_MESSAGE_INTERVAL (1 kHz)
US_PER_S = 1e6
MS_PER_S = 1e3
NS_PER_S = 1e9
UINT16_MAX = 0xFFFF
UINT32_MAX = 0xFFFFFFFF
MAX_MSG_ID = 0xFFFFFF  # MAVLink 2 message ids are 24 bit
TIME_EPS_S = 1e-9  # tolerance of the schedule against float round-off in the tick time
INTERVAL_DISABLE = -1.0  # SET_MESSAGE_INTERVAL param2 values with a special meaning
INTERVAL_DEFAULT = 0.0
GRIPPER_RELEASE = float(mavlink.GRIPPER_ACTION_RELEASE)  # DO_GRIPPER param2
GRIPPER_GRAB = float(mavlink.GRIPPER_ACTION_GRAB)
GRIPPER_INSTANCES = (0.0, 1.0)  # 0 = all grippers, 1 = the only one (the Y cable's release hook)
SEVERITY_MIN, SEVERITY_MAX = mavlink.MAV_SEVERITY_EMERGENCY, mavlink.MAV_SEVERITY_DEBUG

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
MSG_ATTITUDE_TARGET = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
MSG_POSITION_TARGET_LOCAL_NED = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED
MSG_SYS_STATUS = mavlink.MAVLINK_MSG_ID_SYS_STATUS
MSG_NAMED_VALUE_FLOAT = mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT
MSG_AUTOPILOT_VERSION = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
MSG_MESSAGE_INTERVAL = mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL
MSG_PROTOCOL_VERSION = 300
PROTOCOL_VERSION_CRC_EXTRA = 217  # from the message definition (mavlink minimal.xml)

DEFAULT_STREAM_RATES_HZ: dict[str, float] = {
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 30.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE_TARGET": 30.0,
    "POSITION_TARGET_LOCAL_NED": 30.0,
    "SYS_STATUS": 1.0,
    "NAMED_VALUE_FLOAT": 10.0,
}
STREAM_IDS: dict[str, int] = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in GCS_STREAMS}
assert set(DEFAULT_STREAM_RATES_HZ) == set(GCS_STREAMS), "a default rate for every stream"
NAMED_VALUES = (
    "L", "L_D", "FYAW", "ALPHA", "BETA", "TENSION",
    "UDE_X", "UDE_Y", "UDE_Z", "UDE_PSI", "UDE_PHI", "UDE_THE", "PEER_MISS", "HOLDING",
)  # fmt: skip
TRUTH_KEYS = {"L": "L", "ALPHA": "alpha", "BETA": "beta", "TENSION": "tension"}

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
CONTROL_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
ATTITUDE_TARGET_IGNORE_RATES = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
POSITION_TARGET_IGNORE_ACCEL = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
HASH_LEN = 8
ZERO_HASH = [0] * HASH_LEN
MAV_RESULTS = frozenset(
    (
        mavlink.MAV_RESULT_ACCEPTED,
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
        mavlink.MAV_RESULT_DENIED,
        mavlink.MAV_RESULT_UNSUPPORTED,
        mavlink.MAV_RESULT_FAILED,
        mavlink.MAV_RESULT_IN_PROGRESS,
    )
)  # what an on_command hook may answer

CommandHook = Callable[[int, list[float]], tuple[int, str]]
Address = tuple[str, int]


# ----------------------------------------------------------------------------------------------
# PROTOCOL_VERSION, which pymavlink's common dialect lacks


class MAVLink_protocol_version_message(mavlink.MAVLink_message):  # pymavlink naming
    """PROTOCOL_VERSION (300): the MAVLink versions a system speaks, for the version handshake."""

    id = MSG_PROTOCOL_VERSION
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    ordered_fieldnames = fieldnames
    fieldtypes = ["uint16_t", "uint16_t", "uint16_t", "uint8_t", "uint8_t"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {}
    native_format = bytearray(b"<HHHBB")
    orders = [0, 1, 2, 3, 4]
    lengths = [1, 1, 1, HASH_LEN, HASH_LEN]
    array_lengths = [0, 0, 0, HASH_LEN, HASH_LEN]
    crc_extra = PROTOCOL_VERSION_CRC_EXTRA
    unpacker = struct.Struct(f"<HHH{HASH_LEN}B{HASH_LEN}B")
    instance_field = None
    instance_offset = -1

    def __init__(
        self,
        version: int,
        min_version: int,
        max_version: int,
        spec_version_hash: Sequence[int],
        library_version_hash: Sequence[int],
    ) -> None:
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = self.instance_field
        self._instance_offset = self.instance_offset
        self.version = version
        self.min_version = min_version
        self.max_version = max_version
        self.spec_version_hash = list(spec_version_hash)
        self.library_version_hash = list(library_version_hash)

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(
            self.version, self.min_version, self.max_version, *self.spec_version_hash, *self.library_version_hash
        )
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


mavlink.mavlink_map.setdefault(MSG_PROTOCOL_VERSION, MAVLink_protocol_version_message)


def _flight_sw_version() -> int:
    """AUTOPILOT_VERSION.flight_sw_version: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_DEV."""
    try:
        parts = metadata.version("ycable").split(".")
    except metadata.PackageNotFoundError:
        parts = []
    nums = [int(p) if p.isdigit() else 0 for p in (parts + ["0", "0", "0"])[:3]]
    return (nums[0] & 0xFF) << 24 | (nums[1] & 0xFF) << 16 | (nums[2] & 0xFF) << 8 | mavlink.FIRMWARE_VERSION_TYPE_DEV


def _clip_u16(n: int) -> int:
    return max(0, min(UINT16_MAX, int(n)))


def _as_int(value: float, lo: int, hi: int) -> int | None:
    """A command parameter that must hold an integer in [lo, hi]; None if it does not."""
    if not math.isfinite(value) or value != math.floor(value) or not lo <= value <= hi:
        return None
    return int(value)


def _decode_id(raw: object) -> str:
    """A char[16] field as text: up to the first NUL, trailing NULs of exactly-16 ids handled."""
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


# ----------------------------------------------------------------------------------------------


@dataclass
class _Stream:
    """A telemetry stream scheduled on simulated time; hz <= 0 means disabled."""

    name: str
    msg_id: int
    default_hz: float
    hz: float
    next_t: float = -math.inf

    @property
    def interval_us(self) -> int:
        """MESSAGE_INTERVAL semantics: -1 disabled, else the interval."""
        return -1 if self.hz <= 0 else int(round(US_PER_S / self.hz))


@dataclass
class _Gcs:
    """A ground station that has talked to us: where it is, who it is, when we last heard it."""

    addr: Address
    sysid: int
    compid: int
    last_seen_s: float


@dataclass
class _Destination:
    """Per-destination packer: MAVLink sequence numbers are per link."""

    packer: mavlink.MAVLink
    param_queue: deque[int] = field(default_factory=deque)


class GcsLink:
    """MAVLink ground-station endpoint of one flight stack (see the module docstring).

    ``truth`` returns a dict with any of ``L``, ``alpha``, ``beta``, ``tension`` (SI units);
    ``on_command(command, params)`` decides the commands this class does not handle itself and
    returns (MAV_RESULT, text; a non-empty text is also sent as STATUSTEXT); ``on_release()``
    releases the payload (returning False refuses; a str is sent as STATUSTEXT instead of "Payload
    released", e.g. when the release was only passed on to an autopilot); ``in_air()`` tells
    whether a disarm needs force (default: armed means flying, the scenarios start in hover).
    """

    def __init__(
        self,
        stack: FlightStack,
        params: ParamTable,
        sysid: int,
        compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        gcs_addr: Address | None = DEFAULT_GCS_ADDR,
        bind: Address = ("127.0.0.1", 0),
        truth: Callable[[], dict[str, float]] | None = None,
        *,
        rates_hz: dict[str, float] | None = None,
        on_command: CommandHook | None = None,
        on_release: Callable[[], object] | None = None,
        in_air: Callable[[], bool] | None = None,
        armed: bool = True,
        tlog: TlogWriter | None = None,
        tlog_epoch_us: int = 0,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255 (ground stations ignore 0), got {sysid}")
        if not 1 <= compid <= 255:
            raise ValueError(f"compid must be 1..255, got {compid}")
        self.stack = stack
        self.params = params
        self.sysid = sysid
        self.compid = compid
        self.gcs_addr = gcs_addr
        self.truth = truth
        self.on_command = on_command
        self.on_release = on_release
        self.in_air = in_air
        self.armed = armed
        self.tlog = tlog  # the link's traffic as a .tlog, stamped epoch + simulated time
        self.tlog_epoch_us = tlog_epoch_us
        self._last_logged: object = None
        self.custom_mode = 0
        self.released = False
        if stack.vehicle_id == 1 and not params.form_l_bound:
            params.bind_form_l(lambda: float(stack.formation_size[0]))
        rates = dict(DEFAULT_STREAM_RATES_HZ)
        for name, hz in (rates_hz or {}).items():
            if name not in STREAM_IDS:
                raise ValueError(f"unknown stream {name!r}; streams: {', '.join(STREAM_IDS)}")
            if not (math.isfinite(hz) and hz >= 0):
                raise ValueError(f"stream {name}: rate must be a finite number >= 0 Hz, got {hz!r}")
            rates[name] = float(hz)
        self._streams: dict[int, _Stream] = {
            STREAM_IDS[n]: _Stream(n, STREAM_IDS[n], DEFAULT_STREAM_RATES_HZ[n], rates[n]) for n in STREAM_IDS
        }
        self._producers: dict[int, Callable[[], list[mavlink.MAVLink_message]]] = {
            MSG_HEARTBEAT: lambda: [self._heartbeat()],
            MSG_ATTITUDE: self._attitude,
            MSG_ATTITUDE_QUATERNION: self._attitude_quaternion,
            MSG_LOCAL_POSITION_NED: self._local_position,
            MSG_ATTITUDE_TARGET: lambda: [self._attitude_target()],
            MSG_POSITION_TARGET_LOCAL_NED: lambda: [self._position_target()],
            MSG_SYS_STATUS: lambda: [self._sys_status()],
            MSG_NAMED_VALUE_FLOAT: self._named_values,
            MSG_AUTOPILOT_VERSION: lambda: [self._autopilot_version()],
            MSG_PROTOCOL_VERSION: lambda: [self._protocol_version()],
        }
        self._commands: dict[int, Callable[[list[float], Address], int]] = {
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_PROTOCOL_VERSION: lambda p, a: self._reply_message(MSG_PROTOCOL_VERSION, a),
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p, a: self._reply_message(MSG_AUTOPILOT_VERSION, a),
            mavlink.MAV_CMD_DO_GRIPPER: self._cmd_gripper,
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
        }
        self._handlers: dict[str, Callable[[mavlink.MAVLink_message, Address], None]] = {
            "HEARTBEAT": lambda m, a: None,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "TIMESYNC": self._on_timesync,
        }
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(bind)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)
        self._gcs: OrderedDict[Address, _Gcs] = OrderedDict()
        self._dest: dict[Address, _Destination] = {}
        self._now_s = 0.0
        self._next_heartbeat_s = -math.inf
        self._statustext_id = 0
        self._have_state = False
        self._t_meas_s = 0.0
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._euler = np.zeros(3)
        self._omega = np.zeros(3)
        self._flight_sw_version = _flight_sw_version()
        self._stats: dict[str, int] = dict.fromkeys(
            (
                "rx_datagrams", "rx_messages", "bad_data", "garbage_datagrams", "truncated_datagrams",
                "unknown_messages", "ignored_messages", "not_for_us", "parse_errors", "rx_errors",
                "handler_errors", "hook_errors", "truth_errors", "tx_messages", "tx_errors", "commands",
                "commands_accepted", "commands_refused", "param_sets_accepted", "param_sets_refused",
                "statustexts", "heartbeats", "bad_state",
            ),
            0,
        )  # fmt: skip
        self._rx = DatagramParser(self.sysid, self.compid, self._stats, "truncated_datagrams")

    # --- public ---------------------------------------------------------------------------------
    @property
    def address(self) -> Address:
        """The (host, port) the link listens on."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    def add_handler(self, msg_type: str, handler: Callable[[mavlink.MAVLink_message, Address], None]) -> None:
        """Handle one more message type (e.g. SET_POSITION_TARGET_LOCAL_NED on the offboard link)."""
        self._handlers[msg_type] = handler

    def known_gcs(self) -> list[Address]:
        """Addresses of the ground stations currently remembered, oldest first."""
        return list(self._gcs)

    def gcs_last_seen_s(self) -> float | None:
        """Link time (``service``'s clock) a ground station was last heard from, or None."""
        return max((g.last_seen_s for g in self._gcs.values()), default=None)

    def stats(self) -> dict[str, int]:
        """Counters of everything received, sent, refused and ignored."""
        out = dict(self._stats)
        out["known_gcs"] = len(self._gcs)
        out["armed"] = int(self.armed)
        out["released"] = int(self.released)
        return out

    def stream_rates_hz(self) -> dict[str, float]:
        """Current rate of each stream (0 = disabled)."""
        return {s.name: s.hz for s in self._streams.values()}

    def update_state(self, meas: Measurements) -> None:
        """Copy this tick's measurements (the caller reuses its Measurements object).

        A non-finite measurement (which the flight stack rejects too) is not shown: the last good
        state stays in the telemetry and ``stats()["bad_state"]`` counts it.
        """
        arrays = (meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad, meas.omega_b_rad_s)
        if not (math.isfinite(meas.t_s) and all(np.isfinite(a).all() for a in arrays)):
            self._stats["bad_state"] += 1
            return
        self._t_meas_s = float(meas.t_s)
        np.copyto(self._pos, meas.pos_ned_m)
        np.copyto(self._vel, meas.vel_ned_m_s)
        np.copyto(self._euler, meas.euler_rad)
        np.copyto(self._omega, meas.omega_b_rad_s)
        self._have_state = True

    def service(self, t_s: float) -> None:
        """One tick: drain and answer incoming datagrams, then send what is due at simulated time t_s."""
        if not math.isfinite(t_s):
            log.error("GCS link: non-finite time %r ignored", t_s)
            return
        self._now_s = float(t_s)
        self._drain()
        self._expire_gcs()
        self._send_param_queues()
        if self._now_s + TIME_EPS_S >= self._next_heartbeat_s:
            self._broadcast(self._heartbeat())
            self._stats["heartbeats"] += 1
            self._next_heartbeat_s = self._advance(self._next_heartbeat_s, 1.0 / HEARTBEAT_HZ, self._now_s)
        for s in self._streams.values():
            if s.hz > 0 and self._now_s + TIME_EPS_S >= s.next_t:
                s.next_t = self._advance(s.next_t, 1.0 / s.hz, self._now_s)
                for msg in self._produce(s.msg_id):
                    self._broadcast(msg)

    def statustext(self, severity: int, text: str) -> None:
        """Send an event to every ground station (split into 50-character chunks when longer)."""
        try:
            sev = int(severity)
        except (TypeError, ValueError):
            sev = mavlink.MAV_SEVERITY_WARNING
        sev = max(SEVERITY_MIN, min(SEVERITY_MAX, sev))
        data = str(text).encode("ascii", errors="replace") or b" "
        chunks = [data[i : i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
        msg_id = 0
        if len(chunks) > 1:  # chunked texts carry a non-zero id and their chunk sequence
            self._statustext_id = self._statustext_id % UINT16_MAX + 1
            msg_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            self._broadcast(mavlink.MAVLink_statustext_message(sev, chunk, msg_id, seq))
        if len(chunks) > 1 and len(chunks[-1]) == STATUSTEXT_LEN:  # an empty chunk ends an exact fit
            self._broadcast(mavlink.MAVLink_statustext_message(sev, b"", msg_id, len(chunks)))
        self._stats["statustexts"] += 1
        log.log(logging.WARNING if sev <= mavlink.MAV_SEVERITY_WARNING else logging.INFO, "STATUSTEXT %s", text)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> GcsLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- receive --------------------------------------------------------------------------------
    def _drain(self) -> None:
        for data, addr in receive_datagrams(self._sock, MAX_RX_PER_SERVICE, self._stats, "rx_errors"):
            self._on_datagram(data, addr)

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        msgs = self._rx.parse(data, addr)
        for m in msgs:
            kind = m.get_type()
            if self.tlog is not None:
                self.tlog.write(self._tlog_stamp(), m.get_msgbuf())
            self._note_gcs(addr, m)
            handler = self._handlers.get(kind)
            if handler is None:
                self._stats["ignored_messages"] += 1
                continue
            try:
                handler(m, addr)
            except Exception:
                self._stats["handler_errors"] += 1
                log.exception("GCS link: error handling %s from %s", kind, addr)
        if not msgs:
            self._stats["garbage_datagrams"] += 1
            log.debug("GCS link: %d garbage bytes from %s", len(data), addr)

    def _note_gcs(self, addr: Address, m: mavlink.MAVLink_message) -> None:
        gcs = self._gcs.get(addr)
        if gcs is None:
            while len(self._gcs) >= MAX_KNOWN_GCS:
                old, _ = self._gcs.popitem(last=False)
                self._forget(old)
            log.info("GCS link: ground station %d/%d at %s:%d", m.get_srcSystem(), m.get_srcComponent(), *addr)
            gcs = self._gcs[addr] = _Gcs(addr, m.get_srcSystem(), m.get_srcComponent(), self._now_s)
        gcs.last_seen_s = self._now_s
        self._gcs.move_to_end(addr)

    def _forget(self, addr: Address) -> None:
        if addr != self.gcs_addr:
            self._dest.pop(addr, None)
        log.info("GCS link: forgot ground station at %s:%d", *addr)

    def _expire_gcs(self) -> None:
        while self._gcs:
            addr, gcs = next(iter(self._gcs.items()))
            if self._now_s - gcs.last_seen_s <= GCS_TIMEOUT_S:
                return
            del self._gcs[addr]
            self._forget(addr)

    def _for_us(self, target_system: int, target_component: int | None) -> bool:
        ok = target_system in (0, self.sysid) and (target_component is None or target_component in (0, self.compid))
        if not ok:
            self._stats["not_for_us"] += 1
        return ok

    # --- send -----------------------------------------------------------------------------------
    @staticmethod
    def _advance(next_t: float, period: float, now_s: float) -> float:
        """Next due time on a fixed grid; after a stall (or at start) restart from now, no burst."""
        nxt = next_t + period
        return nxt if nxt > now_s else now_s + period

    def _destinations(self) -> list[Address]:
        out = [] if self.gcs_addr is None else [self.gcs_addr]
        out += [a for a in self._gcs if a != self.gcs_addr]
        return out

    def _dest_for(self, addr: Address) -> _Destination:
        dest = self._dest.get(addr)
        if dest is None:
            packer = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
            dest = self._dest[addr] = _Destination(packer)
        return dest

    def _tlog_stamp(self) -> int:
        return self.tlog_epoch_us + int(round(self._now_s * US_PER_S))

    def _send(self, msg: mavlink.MAVLink_message, addr: Address) -> None:
        dest = self._dest_for(addr)
        try:
            buf = msg.pack(dest.packer)
        except Exception:
            self._stats["handler_errors"] += 1
            log.exception("GCS link: cannot pack %s", msg.get_type())
            return
        dest.packer.seq = (dest.packer.seq + 1) % 256
        try:
            self._sock.sendto(buf, addr)
            self._stats["tx_messages"] += 1
            if self.tlog is not None and msg is not self._last_logged:  # a broadcast is logged once
                self._last_logged = msg
                self.tlog.write(self._tlog_stamp(), buf)
        except OSError as exc:
            self._stats["tx_errors"] += 1
            log.debug("GCS link: send to %s failed: %s", addr, exc)

    def _broadcast(self, msg: mavlink.MAVLink_message) -> None:
        for addr in self._destinations():
            self._send(msg, addr)

    def _produce(self, msg_id: int) -> list[mavlink.MAVLink_message]:
        try:
            return self._producers[msg_id]()
        except Exception:
            self._stats["handler_errors"] += 1
            log.exception("GCS link: cannot build message %d", msg_id)
            return []

    # --- messages -------------------------------------------------------------------------------
    def _time_boot_ms(self, t_s: float | None = None) -> int:
        """time_boot_ms of a message: simulated time (of the service call, or of a measurement)."""
        t = self._now_s if t_s is None else t_s
        return int(max(0.0, t) * MS_PER_S) & UINT32_MAX

    def _heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_GENERIC,
            base,
            int(self.custom_mode) & UINT32_MAX,
            status,
            MAVLINK_VERSION_FIELD,
        )

    def _attitude(self) -> list[mavlink.MAVLink_message]:
        if not self._have_state:
            return []
        t_ms = self._time_boot_ms(self._t_meas_s)
        return [mavlink.MAVLink_attitude_message(t_ms, *map(float, self._euler), *map(float, self._omega))]

    def _attitude_quaternion(self) -> list[mavlink.MAVLink_message]:
        if not self._have_state:
            return []
        t_ms = self._time_boot_ms(self._t_meas_s)
        q = quat_from_euler(*map(float, self._euler))
        return [mavlink.MAVLink_attitude_quaternion_message(t_ms, *q, *map(float, self._omega))]

    def _local_position(self) -> list[mavlink.MAVLink_message]:
        if not self._have_state:
            return []
        t_ms = self._time_boot_ms(self._t_meas_s)
        return [mavlink.MAVLink_local_position_ned_message(t_ms, *map(float, self._pos), *map(float, self._vel))]

    def _attitude_target(self) -> mavlink.MAVLink_attitude_target_message:
        fs = self.stack
        q = quat_from_euler(float(fs.eta_ref[0, 0]), float(fs.eta_ref[0, 1]), float(fs.xi_d[0]))
        thrust = float(fs.conv[0]) / fs.vehicle.max_thrust_n
        return mavlink.MAVLink_attitude_target_message(
            self._time_boot_ms(), ATTITUDE_TARGET_IGNORE_RATES, q, 0.0, 0.0, 0.0, thrust
        )

    def _position_target(self) -> mavlink.MAVLink_position_target_local_ned_message:
        fs = self.stack
        return mavlink.MAVLink_position_target_local_ned_message(
            self._time_boot_ms(), mavlink.MAV_FRAME_LOCAL_NED, POSITION_TARGET_IGNORE_ACCEL,
            *map(float, fs.xi_d[1:4]), *map(float, fs.xi_d_dot[1:4]), 0.0, 0.0, 0.0,
            float(fs.xi_d[0]), float(fs.xi_d_dot[0]),
        )  # fmt: skip

    def _sys_status(self) -> mavlink.MAVLink_sys_status_message:
        errors = self._stats["bad_data"] + self._stats["garbage_datagrams"] + self._stats["parse_errors"]
        return mavlink.MAVLink_sys_status_message(
            CONTROL_SENSORS, CONTROL_SENSORS, CONTROL_SENSORS, 0, UINT16_MAX, -1, -1, 0, _clip_u16(errors),
            _clip_u16(self.stack.nan_rejects), _clip_u16(self.stack.peer_missing), 0, 0,
        )  # fmt: skip

    def _named_values(self) -> list[mavlink.MAVLink_message]:
        fs = self.stack
        values: dict[str, float] = {
            "L_D": float(fs.formation_size[0]),
            "FYAW": float(fs.xi_d[0]),
            "UDE_PSI": float(fs.f_hat_xi[0]),
            "UDE_X": float(fs.f_hat_xi[1]),
            "UDE_Y": float(fs.f_hat_xi[2]),
            "UDE_Z": float(fs.f_hat_xi[3]),
            "UDE_PHI": float(fs.f_hat_eta[0]),
            "UDE_THE": float(fs.f_hat_eta[1]),
            "PEER_MISS": float(fs.peer_missing),
            "HOLDING": 1.0 if fs.holding else 0.0,
        }
        if self.truth is not None:
            try:
                truth = self.truth()
                for name, key in TRUTH_KEYS.items():
                    if key in truth:
                        values[name] = float(truth[key])
            except Exception as exc:
                self._stats["truth_errors"] += 1
                if self._stats["truth_errors"] == 1:
                    log.warning("GCS link: truth() failed: %s", exc)
        t_ms = self._time_boot_ms()
        return [
            mavlink.MAVLink_named_value_float_message(t_ms, name.encode("ascii"), values[name])
            for name in NAMED_VALUES
            if name in values and math.isfinite(values[name])
        ]

    def _autopilot_version(self) -> mavlink.MAVLink_autopilot_version_message:
        return mavlink.MAVLink_autopilot_version_message(
            CAPABILITIES, self._flight_sw_version, 0, 0, 0, ZERO_HASH, ZERO_HASH, ZERO_HASH, 0, 0, self.sysid
        )

    def _protocol_version(self) -> MAVLink_protocol_version_message:
        return MAVLink_protocol_version_message(
            MAVLINK2_VERSION, MAVLINK1_VERSION, MAVLINK2_VERSION, ZERO_HASH, ZERO_HASH
        )

    # --- parameters -----------------------------------------------------------------------------
    def _sync_params(self) -> None:
        if self.params.gains is not self.stack.gains:  # someone applied gains behind our back
            self.params.rebind(self.stack.gains)

    def _param_value(self, index: int) -> mavlink.MAVLink_param_value_message:
        name = self.params.name_at(index)
        value = self.params.get(name)
        spec = self.params.spec(name)
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii")[:PARAM_ID_LEN], value, spec.mav_type, len(self.params), index
        )

    def _on_param_request_list(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        self._sync_params()
        self._dest_for(addr).param_queue = deque(range(len(self.params)))  # a new request restarts the list
        self._send_param_queues()

    def _send_param_queues(self) -> None:
        for addr, dest in list(self._dest.items()):
            for _ in range(min(PARAMS_PER_SERVICE, len(dest.param_queue))):
                self._send(self._param_value(dest.param_queue.popleft()), addr)

    def _on_param_request_read(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        self._sync_params()
        index = int(m.param_index)
        if index < 0:
            name = _decode_id(m.param_id)
            if name not in self.params:
                self._stats["ignored_messages"] += 1
                log.info("GCS link: PARAM_REQUEST_READ of unknown %r", name)
                return
            index = self.params.index(name)
        elif index >= len(self.params):
            self._stats["ignored_messages"] += 1
            log.info("GCS link: PARAM_REQUEST_READ of index %d (only %d)", index, len(self.params))
            return
        self._send(self._param_value(index), addr)

    def _on_param_set(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        self._sync_params()
        name = _decode_id(m.param_id)
        value = float(m.param_value)
        if name not in self.params:
            self._stats["param_sets_refused"] += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param rejected: {name!r}: unknown parameter")
            return
        if m.param_type != self.params.spec(name).mav_type:
            ok, reason = False, f"{name}: type {m.param_type}, expected REAL32 ({self.params.spec(name).mav_type})"
        else:
            old = self.params.gains
            ok, reason, new = self.params.set(name, value)
            if ok and new is not None:
                try:
                    self.stack.apply_gains(new)  # bumpless: the flight stack rescales its UDE integrals
                except Exception as exc:
                    self.params.rebind(old)
                    self.stack.apply_gains(old)
                    ok, reason = False, f"{name}: flight stack refused: {exc}"
        if ok:
            self._stats["param_sets_accepted"] += 1
            log.info("GCS link: %s set to %g by %s:%d", name, self.params.get(name), *addr)
        else:
            self._stats["param_sets_refused"] += 1
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Param rejected: {reason}")
        if addr not in self._destinations():  # the sender is known by now unless it was just evicted
            self._send(self._param_value(self.params.index(name)), addr)
        self._broadcast(self._param_value(self.params.index(name)))  # every GCS keeps its cache in sync

    # --- commands -------------------------------------------------------------------------------
    def _on_command_long(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        params = [float(m.param1), float(m.param2), float(m.param3), float(m.param4),
                  float(m.param5), float(m.param6), float(m.param7)]  # fmt: skip
        self._command(int(m.command), params, m, addr)

    def _on_command_int(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        params = [float(m.param1), float(m.param2), float(m.param3), float(m.param4),
                  float(m.x), float(m.y), float(m.z)]  # fmt: skip
        self._command(int(m.command), params, m, addr)

    def _command(self, command: int, params: list[float], m: mavlink.MAVLink_message, addr: Address) -> None:
        self._stats["commands"] += 1
        handler = self._commands.get(command)
        try:
            result = handler(params, addr) if handler is not None else self._forward(command, params)
        except Exception:
            self._stats["handler_errors"] += 1
            log.exception("GCS link: command %d failed", command)
            result = mavlink.MAV_RESULT_FAILED
        key = "commands_accepted" if result == mavlink.MAV_RESULT_ACCEPTED else "commands_refused"
        self._stats[key] += 1
        ack = mavlink.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self._send(ack, addr)

    def _forward(self, command: int, params: list[float]) -> int:
        """Ask the flight-stack process (``on_command``); UNSUPPORTED without one."""
        if self.on_command is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        try:
            answer = self.on_command(command, list(params))
            result, text = int(answer[0]), str(answer[1])
        except Exception as exc:
            self._stats["hook_errors"] += 1
            log.error("GCS link: on_command(%d) failed: %s", command, exc)
            return mavlink.MAV_RESULT_FAILED
        if result not in MAV_RESULTS:
            self._stats["hook_errors"] += 1
            log.error("GCS link: on_command(%d) returned the unknown result %r", command, result)
            return mavlink.MAV_RESULT_FAILED
        if text:
            ok = result == mavlink.MAV_RESULT_ACCEPTED
            self.statustext(mavlink.MAV_SEVERITY_INFO if ok else mavlink.MAV_SEVERITY_WARNING, text)
        if result == mavlink.MAV_RESULT_ACCEPTED and command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = _as_int(params[1], 0, UINT32_MAX)
            if mode is not None:
                self.custom_mode = mode
        return result

    def _cmd_arm_disarm(self, params: list[float], addr: Address) -> int:
        arm = params[0]
        if arm not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED
        if arm == 0.0 and params[1] != DISARM_FORCE_MAGIC:
            flying = self.armed if self.in_air is None else bool(self.in_air())
            if flying:
                why = f"Disarm refused in flight (param2={DISARM_FORCE_MAGIC} forces)"
                self.statustext(mavlink.MAV_SEVERITY_WARNING, why)
                return mavlink.MAV_RESULT_DENIED
        result = self._forward(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params)
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.armed = arm == 1.0
        return result

    def _cmd_gripper(self, params: list[float], addr: Address) -> int:
        instance, action = params[0], params[1]
        if instance not in GRIPPER_INSTANCES or action not in (GRIPPER_RELEASE, GRIPPER_GRAB):
            return mavlink.MAV_RESULT_DENIED
        if action == GRIPPER_GRAB:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Gripper: grab is not possible in flight")
            return mavlink.MAV_RESULT_DENIED
        if self.on_release is None or self.released:
            why = "already released" if self.released else "no release hook"
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Payload release refused: {why}")
            return mavlink.MAV_RESULT_DENIED
        try:
            done = self.on_release()
        except Exception as exc:
            self._stats["hook_errors"] += 1
            log.error("GCS link: on_release failed: %s", exc)
            return mavlink.MAV_RESULT_FAILED
        if done is False:
            return mavlink.MAV_RESULT_DENIED
        self.released = True
        self.statustext(mavlink.MAV_SEVERITY_NOTICE, done if isinstance(done, str) else "Payload released")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_interval(self, params: list[float], addr: Address) -> int:
        msg_id = _as_int(params[0], 0, MAX_MSG_ID)
        interval = params[1]
        if msg_id is None or msg_id not in self._streams or not math.isfinite(interval):
            return mavlink.MAV_RESULT_DENIED
        s = self._streams[msg_id]
        if interval == INTERVAL_DISABLE:
            s.hz = 0.0
        elif interval == INTERVAL_DEFAULT:
            s.hz = s.default_hz
        elif interval >= MIN_INTERVAL_US:
            s.hz = US_PER_S / interval
        else:
            return mavlink.MAV_RESULT_DENIED
        s.next_t = self._now_s  # the new rate starts now
        log.info("GCS link: %s at %g Hz", s.name, s.hz)
        return mavlink.MAV_RESULT_ACCEPTED

    def _interval_us(self, msg_id: int) -> int:
        if msg_id == MSG_HEARTBEAT:
            return int(round(US_PER_S / HEARTBEAT_HZ))
        s = self._streams.get(msg_id)
        return 0 if s is None else s.interval_us  # 0: not available

    def _cmd_get_interval(self, params: list[float], addr: Address) -> int:
        msg_id = _as_int(params[0], 0, MAX_MSG_ID)
        if msg_id is None:
            return mavlink.MAV_RESULT_DENIED
        self._send(mavlink.MAVLink_message_interval_message(msg_id, self._interval_us(msg_id)), addr)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, params: list[float], addr: Address) -> int:
        msg_id = _as_int(params[0], 0, MAX_MSG_ID)
        if msg_id == MSG_MESSAGE_INTERVAL:  # param2 names the message whose interval is asked
            return self._cmd_get_interval(params[1:], addr)
        if msg_id is None:
            return mavlink.MAV_RESULT_DENIED
        return self._reply_message(msg_id, addr)

    def _reply_message(self, msg_id: int, addr: Address) -> int:
        if msg_id not in self._producers:
            return mavlink.MAV_RESULT_DENIED
        msgs = self._produce(msg_id)
        if not msgs:
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # e.g. ATTITUDE before the first measurement
        for msg in msgs:
            self._send(msg, addr)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_timesync(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if int(m.tc1) != 0:  # an answer to someone's request: we never ask
            self._stats["ignored_messages"] += 1
            return
        now_ns = max(1, int(self._now_s * NS_PER_S))  # tc1 must be non-zero in an answer
        self._send(mavlink.MAVLink_timesync_message(now_ns, int(m.ts1)), addr)
