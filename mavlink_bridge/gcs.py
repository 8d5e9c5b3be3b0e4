"""The ground-station side of one vehicle's controller: MAVLink 2 over UDP, serviced once per tick.

``GcsLink`` is a :class:`~mavlink_bridge.server.component.ServerComponent` (the socket, the
ground-station registry, message-interval streams, command dispatch with ACKs, REQUEST_MESSAGE,
STATUSTEXT) with a :class:`~mavlink_bridge.server.param_server.ParamServer` and what a controller
adds: its telemetry, arming, the payload release and TIMESYNC. What it shows comes from a
:class:`TelemetrySource` (``flightstack.telemetry_view.StackTelemetry`` for a flight stack), never
from the controller's internals. The owner calls ``update_state(meas)`` with the tick's measurements
and ``service(t_s)`` with its clock (simulated time in SITL) once per tick: no thread, no clock of
its own, no blocking call, so the link cannot stall the control loop and a test drives it
deterministically with real sockets.

Addressing. Telemetry, STATUSTEXT and the PARAM_VALUE that answers a PARAM_SET go to ``gcs_addr``
(UDP 14550 by default, like PX4) and to every ground station that has sent us a valid message
(at most ``MAX_KNOWN_GCS``, forgotten after ``GCS_TIMEOUT_S`` of silence on the link's clock). Other
answers (parameter lists and reads, COMMAND_ACK, requested messages, TIMESYNC) go to the sender only.

Messages sent

* HEARTBEAT at 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_GENERIC, base_mode CUSTOM_MODE_ENABLED
  (+ SAFETY_ARMED when armed), system_status ACTIVE when armed, STANDBY otherwise.
* Streams (rates in Hz, ``DEFAULT_STREAM_RATES_HZ``, changed by MAV_CMD_SET_MESSAGE_INTERVAL):
  ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED (from ``update_state``; not sent before it),
  ATTITUDE_TARGET (the source's attitude target and thrust; body rates flagged ignored),
  POSITION_TARGET_LOCAL_NED (xi_d, xi_d'; accelerations flagged ignored), SYS_STATUS (no battery:
  voltage UINT16_MAX, current and remaining -1; errors_comm = bad datagrams) and NAMED_VALUE_FLOAT
  (the whole set below at the stream's rate).
* NAMED_VALUE_FLOAT names (char[10]); a value that is not finite, or comes from a missing ``truth``,
  is not sent:

  ========== ======= ===================================================================
  name       unit    meaning
  ========== ======= ===================================================================
  L          m       measured formation size ``truth()["L"]`` (ground truth or estimate)
  L_D        m       formation-size reference L_d the controller flies
  FYAW       rad     formation-yaw reference: delta_d (vehicle 1), psi_1 (vehicle 2)
  ALPHA      rad     payload swing alpha (forward-backward), ``truth()["alpha"]``
  BETA       rad     payload swing beta (lateral), ``truth()["beta"]``
  TENSION    N       lower-cable tension T_p, ``truth()["tension"]``
  UDE_X      m/s^2   UDE estimate f_hat of the x channel (also UDE_Y, UDE_Z)
  UDE_PSI    rad/s^2 UDE estimate of the yaw channel
  UDE_PHI    rad/s^2 UDE estimate of the roll channel
  UDE_THE    rad/s^2 UDE estimate of the pitch channel
  PEER_MISS  -       peer packets missed so far
  HOLDING    0/1     1 while vehicle 2 holds position because vehicle 1's packets stopped
  ========== ======= ===================================================================

Messages handled

* The parameter protocol (:mod:`~mavlink_bridge.server.param_server`): an accepted gain change is
  applied with the source's ``apply_gains`` at once.
* COMMAND_LONG and COMMAND_INT, every one answered with COMMAND_ACK: those of the server core
  (SET/GET_MESSAGE_INTERVAL, REQUEST_MESSAGE of AUTOPILOT_VERSION, PROTOCOL_VERSION, HEARTBEAT,
  MESSAGE_INTERVAL and every streamed message, REQUEST_PROTOCOL_VERSION,
  REQUEST_AUTOPILOT_CAPABILITIES), DO_GRIPPER (211: param2 0 releases the payload through
  ``on_release``). COMPONENT_ARM_DISARM is checked here (param1 0/1; disarm in flight needs
  param2 = 21196) and then decided by ``on_command``, like every other command (NAV_TAKEOFF,
  NAV_LAND, DO_SET_MODE, NAV_LOITER_UNLIM, ...); without ``on_command`` they are UNSUPPORTED.
  Bad parameters give DENIED; a failing hook gives FAILED.
* TIMESYNC with tc1 == 0 is answered with tc1 = the link's time in ns and the request's ts1.
* HEARTBEAT and any other valid message only register the sender as a ground station.

Robustness: garbage bytes, truncated datagrams, unknown message ids, bad CRCs, NaN parameters and
exceptions in hooks are counted (``stats()``), logged and otherwise ignored.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from importlib import metadata
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ground.config import Gains
from ground.kinematics import quat_from_euler
from ground.sitl_config import GCS_STREAMS
from mavlink_bridge.params import ParamTable
from mavlink_bridge.server.commands import as_int
from mavlink_bridge.server.component import UINT16_MAX, UINT32_MAX, Address, ServerComponent, ServerOwner
from mavlink_bridge.server.endpoint import GroundStations
from mavlink_bridge.server.param_server import ParamServer
from mavlink_bridge.signing import LinkSigning
from mavlink_bridge.tlog import TlogWriter

log = logging.getLogger(__name__)

GCS_PORT = 14550  # QGroundControl's default listening port (every PX4 instance sends there)
DEFAULT_GCS_ADDR = ("127.0.0.1", GCS_PORT)
DISARM_FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that forces a disarm (PX4, ArduPilot)
MAX_KNOWN_GCS = 8
GCS_TIMEOUT_S = 30.0  # seconds of link-clock silence after which a ground station is forgotten
NS_PER_S = 1e9
GRIPPER_RELEASE = float(mavlink.GRIPPER_ACTION_RELEASE)  # DO_GRIPPER param2
GRIPPER_GRAB = float(mavlink.GRIPPER_ACTION_GRAB)
GRIPPER_INSTANCES = (0.0, 1.0)  # 0 = all grippers, 1 = the only one (the Y cable's release hook)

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
NAMED_VALUES = (
    "L", "L_D", "FYAW", "ALPHA", "BETA", "TENSION",
    "UDE_X", "UDE_Y", "UDE_Z", "UDE_PSI", "UDE_PHI", "UDE_THE", "PEER_MISS", "HOLDING",
)  # fmt: skip
UDE_NAMES = ("UDE_PSI", "UDE_X", "UDE_Y", "UDE_Z", "UDE_PHI", "UDE_THE")  # the order of ude_estimates()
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
GCS_STATS = ("hook_errors", "truth_errors", "bad_state")

CommandHook = Callable[[int, list[float]], tuple[int, str]]


class TelemetrySource(Protocol):
    """What the link shows of the controller behind it, and the gains it tunes (see the module docstring)."""

    @property
    def gains(self) -> Gains: ...

    def apply_gains(self, gains: Gains) -> None: ...

    def attitude_target(self) -> tuple[float, float, float, float]: ...

    def position_target(self) -> tuple[Sequence[float], Sequence[float]]: ...

    def formation_reference(self) -> tuple[float, float]: ...

    def ude_estimates(self) -> Sequence[float]: ...

    def peer_state(self) -> tuple[int, bool]: ...

    def rejected_measurements(self) -> int: ...


def flight_sw_version() -> int:
    """AUTOPILOT_VERSION.flight_sw_version: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_DEV."""
    try:
        parts = metadata.version("ycable").split(".")
    except metadata.PackageNotFoundError:
        parts = []
    nums = [int(p) if p.isdigit() else 0 for p in (parts + ["0", "0", "0"])[:3]]
    return (nums[0] & 0xFF) << 24 | (nums[1] & 0xFF) << 16 | (nums[2] & 0xFF) << 8 | mavlink.FIRMWARE_VERSION_TYPE_DEV


def _clip_u16(n: int) -> int:
    return max(0, min(UINT16_MAX, int(n)))


class GcsLink(ServerOwner):
    """MAVLink ground-station endpoint of one controller (see the module docstring).

    ``truth`` returns a dict with any of ``L``, ``alpha``, ``beta``, ``tension`` (SI units);
    ``on_command(command, params)`` decides the commands this class does not handle itself and
    returns (MAV_RESULT, text; a non-empty text is also sent as STATUSTEXT); ``on_release()``
    releases the payload (returning False refuses; a str is sent as STATUSTEXT instead of "Payload
    released", e.g. when the release was only passed on to an autopilot); ``in_air()`` tells
    whether a disarm needs force (default: armed means flying, the scenarios start in hover).
    """

    def __init__(
        self,
        source: TelemetrySource,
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
        signing: LinkSigning | None = None,
    ) -> None:
        """``signing``: sign what is sent and refuse what arrives unsigned (:mod:`mavlink_bridge.signing`)."""
        self.source = source
        self.params = params
        self.gcs_addr = gcs_addr
        self.truth = truth
        self.on_command = on_command
        self.on_release = on_release
        self.in_air = in_air
        self.released = False
        self._peers = GroundStations(gcs_addr, MAX_KNOWN_GCS, GCS_TIMEOUT_S)
        self.server = ServerComponent(
            sysid, compid, bind, self._peers, autopilot=mavlink.MAV_AUTOPILOT_GENERIC, capabilities=CAPABILITIES,
            streams_hz=DEFAULT_STREAM_RATES_HZ, rates_hz=rates_hz, flight_sw_version=flight_sw_version(),
            extra_stats=GCS_STATS, tlog=tlog, tlog_epoch_us=tlog_epoch_us, name="GCS link", signing=signing,
        )  # fmt: skip
        self.server.armed = armed
        self._param_server = ParamServer(self.server, params, source)
        srv = self.server
        srv.producers.update({
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: lambda: [self._attitude_target()],
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: lambda: [self._position_target()],
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: lambda: [self._sys_status()],
            mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: self._named_values,
        })  # fmt: skip
        srv.commands.on(mavlink.MAV_CMD_DO_GRIPPER, self._cmd_gripper)
        srv.commands.on(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, self._cmd_arm_disarm)
        srv.commands.fallback = lambda command, params, addr: self._forward(command, params)
        srv.handlers["TIMESYNC"] = self._on_timesync
        self._have_state = False
        self._t_meas_s = 0.0
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._euler = np.zeros(3)
        self._omega = np.zeros(3)

    # --- public ---------------------------------------------------------------------------------
    @property
    def tlog(self) -> TlogWriter | None:
        return self.server.endpoint.tlog

    def add_handler(self, msg_type: str, handler: Callable[[mavlink.MAVLink_message, Address], None]) -> None:
        """Handle one more message type (e.g. SET_POSITION_TARGET_LOCAL_NED on the offboard link)."""
        self.server.handlers[msg_type] = handler

    def known_gcs(self) -> list[Address]:
        """Addresses of the ground stations currently remembered, oldest first."""
        return self._peers.known()

    def gcs_last_seen_s(self) -> float | None:
        """Link time (``service``'s clock) a ground station was last heard from, or None."""
        return self._peers.last_seen_s()

    def stats(self) -> dict[str, int]:
        """Counters of everything received, sent, refused and ignored."""
        out = dict(self.server.stats)
        out["known_gcs"] = len(self._peers.known())
        out["armed"] = int(self.armed)
        out["released"] = int(self.released)
        return out

    def stream_rates_hz(self) -> dict[str, float]:
        """Current rate of each telemetry stream (0 = disabled)."""
        return {n: hz for n, hz in self.server.streams.rates_hz().items() if n in DEFAULT_STREAM_RATES_HZ}

    def update_state(self, meas: object) -> None:
        """Copy this tick's measurements (``pos_ned_m``, ``vel_ned_m_s``, ``euler_rad``, ``omega_b_rad_s``, ``t_s``).

        A non-finite measurement (which the flight stack rejects too) is not shown: the last good
        state stays in the telemetry and ``stats()["bad_state"]`` counts it.
        """
        m = meas
        arrays = (m.pos_ned_m, m.vel_ned_m_s, m.euler_rad, m.omega_b_rad_s)  # type: ignore[attr-defined]
        if not (math.isfinite(m.t_s) and all(np.isfinite(a).all() for a in arrays)):  # type: ignore[attr-defined]
            self.server.stats["bad_state"] += 1
            return
        self._t_meas_s = float(m.t_s)  # type: ignore[attr-defined]
        for dst, src in zip((self._pos, self._vel, self._euler, self._omega), arrays, strict=True):
            np.copyto(dst, src)
        self._have_state = True

    def service(self, t_s: float) -> None:
        """One tick: drain and answer incoming datagrams, then send what is due at time t_s."""
        if not self.server.set_time(t_s):
            return
        self.server.receive()
        self._param_server.service()
        self.server.send_due()

    # --- commands -------------------------------------------------------------------------------
    def _forward(self, command: int, params: list[float]) -> int:
        """Ask the controller's process (``on_command``); UNSUPPORTED without one."""
        if self.on_command is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        stats = self.server.stats
        try:
            answer = self.on_command(command, list(params))
            result, text = int(answer[0]), str(answer[1])
        except Exception as exc:
            stats["hook_errors"] += 1
            log.error("GCS link: on_command(%d) failed: %s", command, exc)
            return mavlink.MAV_RESULT_FAILED
        if result not in MAV_RESULTS:
            stats["hook_errors"] += 1
            log.error("GCS link: on_command(%d) returned the unknown result %r", command, result)
            return mavlink.MAV_RESULT_FAILED
        if text:
            ok = result == mavlink.MAV_RESULT_ACCEPTED
            self.statustext(mavlink.MAV_SEVERITY_INFO if ok else mavlink.MAV_SEVERITY_WARNING, text)
        if result == mavlink.MAV_RESULT_ACCEPTED and command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = as_int(params[1], 0, UINT32_MAX)
            if mode is not None:
                self.server.custom_mode = mode
        return result

    def _cmd_arm_disarm(self, params: list[float], addr: Address) -> int:
        arm = params[0]
        if arm not in (0.0, 1.0):
            return mavlink.MAV_RESULT_DENIED
        if arm == 0.0 and params[1] != DISARM_FORCE_MAGIC:
            flying = self.armed if self.in_air is None else bool(self.in_air())
            if flying:
                self.statustext(mavlink.MAV_SEVERITY_WARNING,
                                f"Disarm refused in flight (param2={DISARM_FORCE_MAGIC} forces)")  # fmt: skip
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
            self.server.stats["hook_errors"] += 1
            log.error("GCS link: on_release failed: %s", exc)
            return mavlink.MAV_RESULT_FAILED
        if done is False:
            return mavlink.MAV_RESULT_DENIED
        self.released = True
        self.statustext(mavlink.MAV_SEVERITY_NOTICE, done if isinstance(done, str) else "Payload released")
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_timesync(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        if int(m.tc1) != 0:  # an answer to someone's request: we never ask
            self.server.stats["ignored_messages"] += 1
            return
        now_ns = max(1, int(self.server.now_s * NS_PER_S))  # tc1 must be non-zero in an answer
        self.server.send(mavlink.MAVLink_timesync_message(now_ns, int(m.ts1)), addr)

    # --- telemetry ------------------------------------------------------------------------------
    def _attitude(self) -> list[mavlink.MAVLink_message]:
        if not self._have_state:
            return []
        t_ms = self.server.time_boot_ms(self._t_meas_s)
        return [mavlink.MAVLink_attitude_message(t_ms, *map(float, self._euler), *map(float, self._omega))]

    def _attitude_quaternion(self) -> list[mavlink.MAVLink_message]:
        if not self._have_state:
            return []
        t_ms = self.server.time_boot_ms(self._t_meas_s)
        q = quat_from_euler(*map(float, self._euler))
        return [mavlink.MAVLink_attitude_quaternion_message(t_ms, *q, *map(float, self._omega))]

    def _local_position(self) -> list[mavlink.MAVLink_message]:
        if not self._have_state:
            return []
        t_ms = self.server.time_boot_ms(self._t_meas_s)
        return [mavlink.MAVLink_local_position_ned_message(t_ms, *map(float, self._pos), *map(float, self._vel))]

    def _attitude_target(self) -> mavlink.MAVLink_attitude_target_message:
        roll, pitch, yaw, thrust = self.source.attitude_target()
        return mavlink.MAVLink_attitude_target_message(
            self.server.time_boot_ms(), ATTITUDE_TARGET_IGNORE_RATES, quat_from_euler(roll, pitch, yaw),
            0.0, 0.0, 0.0, thrust,
        )  # fmt: skip

    def _position_target(self) -> mavlink.MAVLink_position_target_local_ned_message:
        xi_d, xi_d_dot = self.source.position_target()
        return mavlink.MAVLink_position_target_local_ned_message(
            self.server.time_boot_ms(), mavlink.MAV_FRAME_LOCAL_NED, POSITION_TARGET_IGNORE_ACCEL,
            *xi_d[1:4], *xi_d_dot[1:4], 0.0, 0.0, 0.0, xi_d[0], xi_d_dot[0],
        )  # fmt: skip

    def _sys_status(self) -> mavlink.MAVLink_sys_status_message:
        s = self.server.stats
        errors = s["bad_data"] + s["garbage_datagrams"] + s["parse_errors"]
        peer_missing, _ = self.source.peer_state()
        return mavlink.MAVLink_sys_status_message(
            CONTROL_SENSORS, CONTROL_SENSORS, CONTROL_SENSORS, 0, UINT16_MAX, -1, -1, 0, _clip_u16(errors),
            _clip_u16(self.source.rejected_measurements()), _clip_u16(peer_missing), 0, 0,
        )  # fmt: skip

    def _named_values(self) -> list[mavlink.MAVLink_message]:
        src = self.source
        l_d, fyaw = src.formation_reference()
        peer_missing, holding = src.peer_state()
        values: dict[str, float] = {"L_D": l_d, "FYAW": fyaw, "PEER_MISS": float(peer_missing),
                                    "HOLDING": 1.0 if holding else 0.0}  # fmt: skip
        values.update(zip(UDE_NAMES, src.ude_estimates(), strict=True))
        if self.truth is not None:
            try:
                truth = self.truth()
                for name, key in TRUTH_KEYS.items():
                    if key in truth:
                        values[name] = float(truth[key])
            except Exception as exc:
                self.server.stats["truth_errors"] += 1
                if self.server.stats["truth_errors"] == 1:
                    log.warning("GCS link: truth() failed: %s", exc)
        t_ms = self.server.time_boot_ms()
        return [
            mavlink.MAVLink_named_value_float_message(t_ms, name.encode("ascii"), values[name])
            for name in NAMED_VALUES
            if name in values and math.isfinite(values[name])
        ]
