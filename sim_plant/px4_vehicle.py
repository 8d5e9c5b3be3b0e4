"""Vehicle mode: one simulated quadrotor that behaves like a PX4 vehicle on its MAVLink offboard port.

``Px4Vehicle`` owns a non-blocking UDP socket and runs, in process, the part of PX4 an offboard
controller talks to: commander (arming, modes, offboard proof of life and offboard-loss failsafe),
the attitude controller that follows SET_ATTITUDE_TARGET, a position controller for the hold modes
and the telemetry streams. A harness calls, once per attitude tick of simulated time,
``service(t_s)`` (drain and answer MAVLink, send due telemetry) and ``control(t_s)`` (the four
normalized motor commands, PX4 quad-X order, for ``plant.set_motor_commands``). No thread, no
clock of its own: simulated time drives every rate and timeout, so a test is deterministic.

PX4 semantics mirrored (see the PX4 user guide, "Offboard Mode", and commander's
``OffboardChecks``/failsafe):

* HEARTBEAT at 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base_mode CUSTOM_MODE_ENABLED
  (+ SAFETY_ARMED when armed), ``custom_mode = main << 16 | sub << 24`` (px4_custom_mode.h).
* Modes: POSCTL (3, the boot mode; without RC sticks it holds position), AUTO.LOITER (main 4,
  sub 3: "Hold") and OFFBOARD (6). MAV_CMD_DO_SET_MODE (176): param1 must have
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 the main mode, param3 the sub mode (AUTO only).
* OFFBOARD is DENIED until proof of life: valid setpoints (SET_ATTITUDE_TARGET with thrust, i.e.
  type_mask bit 64 clear, finite, attitude either valid or ignored) arriving with no gap longer
  than ``1 / OFFBOARD_MIN_RATE_HZ`` (PX4: "faster than 2 Hz") for more than ``PROOF_OF_LIFE_S``.
* Offboard loss (COM_OF_LOSS_T = ``com_of_loss_t_s``): in OFFBOARD, no valid setpoint for that long
  switches to AUTO.LOITER (COM_OBL_RC_ACT = 5, Hold) at the current position and sends a WARNING
  STATUSTEXT "offboard lost ...".
* Arming: MAV_CMD_COMPONENT_ARM_DISARM (400), param1 1/0. The plant has no ground, so the vehicle
  is always "in air": like PX4 in flight, a disarm needs param2 = 21196 (force). Disarmed: motors 0.
* In OFFBOARD the attitude controller follows ``q`` (roll and pitch limited to the tilt limit, yaw
  from ``q``) through PX4 v1.16's attitude + rate control at stock gains
  (:mod:`sim_plant.px4_attitude_control`; measured against real PX4 in docs/px4.md) and the
  collective thrust ``thrust * max_thrust``. Body rates are never followed
  (accepted and ignored whatever type_mask bits 1/2/4 say); with type_mask bit 128 (ignore
  attitude) the previous attitude setpoint is kept.
* Telemetry by simulated time (``STREAMS_HZ``, HEARTBEAT at 1 Hz), changed with
  MAV_CMD_SET_MESSAGE_INTERVAL (511); MAV_CMD_REQUEST_MESSAGE (512) answers AUTOPILOT_VERSION,
  PROTOCOL_VERSION, HEARTBEAT, HOME_POSITION, EXTENDED_SYS_STATE and every streamed message;
  MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520) answers AUTOPILOT_VERSION. Every COMMAND_LONG or
  COMMAND_INT gets a COMMAND_ACK (UNSUPPORTED for unknown commands).
* Release hook: the vehicle whose gripper output is wired to the Y cable's hook (``release_hook``)
  answers MAV_CMD_DO_GRIPPER (211) param2 0 (release) by opening it and ACCEPTED (again ACCEPTED
  once open: the hook stays open); grab (param2 1) is DENIED, since no payload can be re-hooked in
  flight. A vehicle without the hook answers UNSUPPORTED (PX4 with no gripper configured).
* The estimate (:mod:`sim_plant.sim_estimate`, configs/sim_estimate.toml): LOCAL_POSITION_NED and
  HOME_POSITION in the vehicle's own EKF frame, with its errors; ESTIMATOR_STATUS (accuracies) and,
  with ``source = "gps"``, GPS_GLOBAL_ORIGIN and GPS_RAW_INT as PX4 reports them outdoors.
* SYS_STATUS sensor bits as PX4 on an external position source: gyro, accel, mag, vision position,
  AHRS, the controllers and motor outputs present/enabled/healthy, PREARM_CHECK healthy (armable); no
  GPS, no RC. MAVSDK's ``Telemetry.health`` is built from these bits.

The loops that fly the setpoints and the holds are :class:`~sim_plant.onboard_controller.OnboardController`;
the MAVLink side (socket, streams, command ACKs, REQUEST_MESSAGE, STATUSTEXT) is the project's one
server core, :class:`~mavlink_bridge.server.component.ServerComponent`. REQUEST_MESSAGE of a message
the vehicle cannot produce is DENIED and a SET_MESSAGE_INTERVAL it cannot do FAILED, as PX4's
``MavlinkReceiver`` answers.

Addressing: like PX4's onboard UDP link, messages go to ``remote`` until a message arrives, then to
the address of the last sender. Robustness: garbage, truncated datagrams, unknown ids, messages for
another system and non-finite or out-of-range setpoints and command parameters are counted in
``stats`` and ignored; a NaN never reaches a motor.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from ground.config import Gains, VehicleParams
from ground.kinematics import euler_from_quat, quat_from_euler
from ground.sim_estimate_config import SimEstimateConfig
from mavlink_bridge.autopilot import encode_param_value
from mavlink_bridge.modes import (
    PX4_AUTO_SUB_MODE_LOITER,
    PX4_CUSTOM_MODE_HOLD,
    PX4_CUSTOM_MODE_OFFBOARD,
    PX4_CUSTOM_MODE_POSCTL,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
)
from mavlink_bridge.server.component import UINT16_MAX, Address, ServerComponent, ServerOwner
from mavlink_bridge.server.endpoint import LastSender
from mavlink_bridge.signing import LinkSigning
from sim_plant.onboard_controller import OnboardController
from sim_plant.plant import Plant
from sim_plant.sim_estimate import ESTIMATOR_HEALTHY_FLAGS, EstimateModel

log = logging.getLogger(__name__)

CUSTOM_MODE_POSCTL = PX4_CUSTOM_MODE_POSCTL
CUSTOM_MODE_HOLD = PX4_CUSTOM_MODE_HOLD
MAX_TAKEOFF_HEIGHT_M = 100.0  # a NAV_TAKEOFF further above home is taken for a bad altitude
CUSTOM_MODE_OFFBOARD = PX4_CUSTOM_MODE_OFFBOARD
HOLD_MODES = (CUSTOM_MODE_POSCTL, CUSTOM_MODE_HOLD)

# --- commander ---------------------------------------------------------------------------------------
COM_OF_LOSS_T_DEFAULT_S = 1.0  # PX4 COM_OF_LOSS_T
OFFBOARD_MIN_RATE_HZ = 2.0  # setpoints must arrive faster than this ...
PROOF_OF_LIFE_S = 1.0  # ... for more than this before OFFBOARD is accepted
MAX_SETPOINT_GAP_S = 1.0 / OFFBOARD_MIN_RATE_HZ
DISARM_FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that forces a disarm in flight
ATT_TYPE_IGNORE_THRUST = 64  # SET_ATTITUDE_TARGET type_mask bits
ATT_TYPE_IGNORE_ATTITUDE = 128
QUAT_MIN_NORM = 0.5  # a setpoint quaternion further from unit norm than this is rejected
QUAT_MAX_NORM = 1.5

# --- telemetry ---------------------------------------------------------------------------------------
STREAMS_HZ = {"LOCAL_POSITION_NED": 50.0, "ATTITUDE_QUATERNION": 50.0, "ATTITUDE": 50.0, "SYS_STATUS": 1.0}
# the estimate's quality (sim_plant.sim_estimate): off until an offboard controller asks for them
ESTIMATE_STREAMS_HZ = {"ESTIMATOR_STATUS": 0.0}
GPS_STREAMS_HZ = {"GPS_RAW_INT": 0.0}
# SYS_STATUS sensor bits: what PX4 reports for a vehicle on an external position source (mocap: vision
# position; no GPS, no RC). MAVSDK's Telemetry.health reads them (gyro/accel/mag calibration, local position
# from VISION_POSITION, is_armable from PREARM_CHECK); all zero, it reports an unarmable vehicle without position.
SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)  # fmt: skip
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
)
# Not advertised until handled: MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED.
US_PER_S = 1e6
COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1
VEHICLE_STATS = ("rejected_setpoints", "accepted_setpoints", "offboard_losses", "nan_rejects")


class Px4Vehicle(ServerOwner):
    """Vehicle ``index`` (0/1) of ``plant`` as a PX4 vehicle on a MAVLink UDP offboard port.

    The dialect lives in the class attributes and the ``_cmd_set_mode`` / ``_check_offboard_loss`` /
    ``_setpoint_acceptable`` / ``_offboard_force_n`` hooks, so another autopilot's vehicle
    (:class:`sim_plant.arducopter_vehicle.ArduCopterVehicle`) is a subclass.
    """

    AUTOPILOT = mavlink.MAV_AUTOPILOT_PX4
    SENDS_ESTIMATOR_STATUS = True  # PX4 does; ArduPilot sends EKF_STATUS_REPORT instead
    PARAMS_BYTEWISE = True  # PX4 puts an INT32 parameter's bits in PARAM_VALUE's float
    BOOT_MODE = CUSTOM_MODE_POSCTL
    OFFBOARD_MODE = CUSTOM_MODE_OFFBOARD  # the mode that follows SET_ATTITUDE_TARGET
    HOLD_MODES: tuple[int, ...] = HOLD_MODES
    MODE_NAMES = {CUSTOM_MODE_POSCTL: "POSCTL", CUSTOM_MODE_HOLD: "AUTO.LOITER", CUSTOM_MODE_OFFBOARD: "OFFBOARD"}
    # whose attitude loop flies the setpoints (OnboardController, configs/autopilot_attitude.toml)
    ATTITUDE_CONTROL = "px4"
    TAKES_OFF = True  # MAV_CMD_NAV_TAKEOFF with PX4's meaning (param7: altitude AMSL)

    def __init__(
        self,
        plant: Plant,
        index: int,
        sysid: int,
        vehicle_params: VehicleParams,
        gains: Gains,
        bind: Address = ("127.0.0.1", 0),
        remote: Address | None = None,
        com_of_loss_t_s: float = COM_OF_LOSS_T_DEFAULT_S,
        release_hook: Callable[[], None] | None = None,
        estimate: SimEstimateConfig | None = None,
        signing: LinkSigning | None = None,
    ) -> None:
        """``signing``: MAVLink signing on the vehicle's link, for the ArduPilot stand-in only (real PX4 v1.16's
        MAVLink module has none, so the PX4 stand-in is built without it)."""
        if index not in (0, 1):
            raise ValueError(f"index must be 0 or 1, got {index}")
        if not (math.isfinite(com_of_loss_t_s) and com_of_loss_t_s > 0):
            raise ValueError(f"com_of_loss_t_s must be > 0, got {com_of_loss_t_s}")
        self.index = index
        self.com_of_loss_t_s = float(com_of_loss_t_s)
        self.release_hook = release_hook  # opens the Y cable's hook (None: no gripper on this vehicle)
        remote = ("127.0.0.1", 14540 + index) if remote is None else remote
        est_cfg = estimate if estimate is not None else SimEstimateConfig()  # default: the plant's frame, exact
        gps = est_cfg.source == "gps"
        streams = {**STREAMS_HZ, **(ESTIMATE_STREAMS_HZ if self.SENDS_ESTIMATOR_STATUS else {}),
                   **(GPS_STREAMS_HZ if gps else {})}  # fmt: skip
        self.server = ServerComponent(
            sysid, COMPID, bind, LastSender(remote), autopilot=self.AUTOPILOT, capabilities=CAPABILITIES,
            streams_hz=streams, extra_stats=VEHICLE_STATS, interval_refused=mavlink.MAV_RESULT_FAILED,
            name=f"vehicle {sysid}", signing=signing,
        )  # fmt: skip
        self.stats = self.server.stats
        self.ctl = OnboardController(plant, index, vehicle_params, gains, autopilot=self.ATTITUDE_CONTROL)
        srv = self.server
        srv.custom_mode = self.BOOT_MODE
        srv.producers.update({
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda: [self._local_position()],
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: lambda: [self._attitude_quaternion()],
            mavlink.MAVLINK_MSG_ID_ATTITUDE: lambda: [self._attitude()],
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: lambda: [self._sys_status()],
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: lambda: [self._home_position()],
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda: [self._extended_sys_state()],
        })  # fmt: skip
        self.estimate = EstimateModel(est_cfg, index, self.ctl.pos_ned_m)
        if self.SENDS_ESTIMATOR_STATUS:
            srv.producers[mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS] = lambda: [self._estimator_status()]
        if gps:  # no GPS, no GPS_GLOBAL_ORIGIN (PX4 on vision alone has no global origin unless one is set)
            srv.producers[mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = lambda: [self._gps_global_origin()]
            srv.producers[mavlink.MAVLINK_MSG_ID_GPS_RAW_INT] = lambda: [self._gps_raw_int()]
        srv.commands.on(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, lambda p, a: self._cmd_arm_disarm(p))
        srv.commands.on(mavlink.MAV_CMD_DO_SET_MODE, lambda p, a: self._cmd_set_mode(p))
        srv.commands.on(mavlink.MAV_CMD_DO_GRIPPER, lambda p, a: self._cmd_gripper(p))
        srv.commands.on(mavlink.MAV_CMD_NAV_TAKEOFF, lambda p, a: self._cmd_takeoff(p))
        srv.handlers["SET_ATTITUDE_TARGET"] = lambda m, a: self._on_set_attitude_target(m)
        srv.handlers["PARAM_REQUEST_READ"] = self._on_param_request_read

        # --- commander state ---
        self.now_s = 0.0
        self._sp_last_s = -math.inf  # last valid setpoint
        self._sp_stream_start_s = math.inf  # start of the current unbroken (> 2 Hz) stream
        self.sp_euler = np.zeros(3)  # phi_d, theta_d, psi_d from q
        self.sp_thrust = 0.0  # normalized collective thrust 0..1
        # PX4 sets home where it armed, on the ground; the plant starts in hover above it (z = 0: the ground)
        self.home_ned_m = np.array([self.ctl.pos_ned_m[0], self.ctl.pos_ned_m[1], 0.0])

    # --- public API ---------------------------------------------------------------------------------
    @property
    def mode_name(self) -> str:
        return self.MODE_NAMES[self.custom_mode]

    def offboard_signal_ok(self, t_s: float) -> bool:
        """PX4's offboard availability: an unbroken > 2 Hz valid stream for more than 1 s."""
        return t_s - self._sp_last_s <= MAX_SETPOINT_GAP_S and t_s - self._sp_stream_start_s > PROOF_OF_LIFE_S

    def service(self, t_s: float) -> None:
        """Drain and answer the MAVLink that arrived, then send the telemetry due at simulated ``t_s``."""
        self._set_time(t_s)
        self.ctl.measure()
        self.server.receive()
        self._check_offboard_loss()
        self.server.send_due()

    def control(self, t_s: float) -> np.ndarray:
        """The four normalized motor commands (PX4 quad-X order) for this attitude tick.

        Disarmed: zeros. OFFBOARD: the attitude controller follows the last SET_ATTITUDE_TARGET.
        POSCTL / AUTO.LOITER: hold the position and yaw captured when the mode (or arming) began.
        A non-finite measurement holds the last commands (counted in ``stats["nan_rejects"]``).
        """
        self._set_time(t_s)
        ctl = self.ctl
        measured = ctl.measure()
        self._check_offboard_loss()
        if not self.armed:
            ctl.motors[:] = 0.0
            return ctl.motors.copy()
        if not measured:
            self.stats["nan_rejects"] += 1
            return ctl.motors.copy()
        if self._follows_setpoints():
            ok = ctl.fly_attitude(self.sp_euler, self._offboard_force_n())
        else:
            ok = self._hold()
        if not ok:  # the mixer left the motors untouched
            self.stats["nan_rejects"] += 1
        return ctl.motors.copy()

    def _follows_setpoints(self) -> bool:
        """The attitude controller flies the last SET_ATTITUDE_TARGET (PX4: in OFFBOARD)."""
        return self.custom_mode == self.OFFBOARD_MODE

    def _hold(self) -> bool:
        """The hold modes: the position and yaw captured when the mode began."""
        return self.ctl.hold()

    # --- commander ------------------------------------------------------------------------------------
    def _set_time(self, t_s: float) -> None:
        if math.isfinite(t_s):
            self.now_s = float(t_s)
            self.server.set_time(t_s)

    def _set_mode(self, custom_mode: int) -> None:
        if custom_mode != self.custom_mode:
            log.info("vehicle %d: mode %s -> %s", self.sysid, self.custom_mode, custom_mode)
        if custom_mode in self.HOLD_MODES and (self.custom_mode not in self.HOLD_MODES or not self.armed):
            self.ctl.capture_hold()
        self.server.custom_mode = custom_mode

    def _check_offboard_loss(self) -> None:
        """COM_OF_LOSS_T failsafe: OFFBOARD without a valid setpoint for that long -> Hold."""
        if self.custom_mode != self.OFFBOARD_MODE:
            return
        if self.now_s - self._sp_last_s <= self.com_of_loss_t_s:
            return
        self.stats["offboard_losses"] += 1
        self._set_mode(CUSTOM_MODE_HOLD)
        log.warning("vehicle %d: offboard lost at t=%.3f s, holding", self.sysid, self.now_s)
        self.statustext(mavlink.MAV_SEVERITY_WARNING, "offboard lost: Hold (COM_OF_LOSS_T)")

    def _cmd_arm_disarm(self, p: list[float]) -> int:
        if p[0] == 1.0:
            if not self.ctl.measured:
                return mavlink.MAV_RESULT_DENIED
            if not self.armed:
                self.server.armed = True
                self.ctl.reset()
                self.ctl.capture_hold()
            return mavlink.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if self.armed and p[1] != DISARM_FORCE_MAGIC:
                return mavlink.MAV_RESULT_DENIED  # always in air: PX4 refuses a non-forced disarm
            self.server.armed = False
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def _cmd_set_mode(self, p: list[float]) -> int:
        if not (math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])):
            return mavlink.MAV_RESULT_DENIED
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        main, sub = int(p[1]), int(p[2])
        if main == PX4_MAIN_MODE_OFFBOARD:
            if not self.offboard_signal_ok(self.now_s):
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_DENIED
            self._set_mode(CUSTOM_MODE_OFFBOARD)
        elif main == PX4_MAIN_MODE_POSCTL:
            self._set_mode(CUSTOM_MODE_POSCTL)
        elif main == PX4_MAIN_MODE_AUTO and sub == PX4_AUTO_SUB_MODE_LOITER:
            self._set_mode(CUSTOM_MODE_HOLD)
        else:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, p: list[float]) -> int:
        """MAV_CMD_NAV_TAKEOFF as PX4: param7 an altitude AMSL; straight up (or down) to it, here, then hold.

        PX4 flies AUTO.TAKEOFF and switches to AUTO.LOITER at the altitude; this vehicle holds the new
        height at once (reported as AUTO.LOITER throughout). Refused disarmed, and for a non-finite or
        implausible altitude (PX4 would use MIS_TAKEOFF_ALT for NaN; nothing here relies on that).
        """
        if not self.TAKES_OFF:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        home = self._home_position()
        height_m = float(p[6]) - home.altitude * 1e-3  # metres above home
        if not (math.isfinite(height_m) and 0.0 < height_m <= MAX_TAKEOFF_HEIGHT_M):
            return mavlink.MAV_RESULT_DENIED
        self._set_mode(CUSTOM_MODE_HOLD)  # holds here (captured if it was not holding already) ...
        self.ctl.hold_xi[3] = self.home_ned_m[2] - height_m  # ... at the new height (plant frame, NED)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_gripper(self, p: list[float]) -> int:
        """MAV_CMD_DO_GRIPPER: param1 the gripper instance (this vehicle has at most one), param2 the action."""
        if self.release_hook is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if p[1] == mavlink.GRIPPER_ACTION_GRAB:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, "Gripper: cannot grab in flight")
            return mavlink.MAV_RESULT_DENIED
        if p[1] != mavlink.GRIPPER_ACTION_RELEASE:
            return mavlink.MAV_RESULT_DENIED
        self.release_hook()
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_set_attitude_target(self, m: mavlink.MAVLink_set_attitude_target_message) -> None:
        """Validate a setpoint; only a finite one with thrust counts as proof of life (PX4)."""
        if not self.server.for_us(m.target_system, m.target_component):
            return
        mask = int(m.type_mask)
        if mask & ATT_TYPE_IGNORE_THRUST:
            self.stats["rejected_setpoints"] += 1  # no thrust: not usable, not proof of life
            return
        thrust = float(m.thrust)
        if not math.isfinite(thrust):
            self.stats["rejected_setpoints"] += 1
            return
        euler: tuple[float, float, float] | None = None
        if not mask & ATT_TYPE_IGNORE_ATTITUDE:
            q = [float(v) for v in m.q]
            norm = math.sqrt(sum(v * v for v in q)) if all(math.isfinite(v) for v in q) else math.nan
            if not QUAT_MIN_NORM <= norm <= QUAT_MAX_NORM:  # False for NaN too
                self.stats["rejected_setpoints"] += 1
                return
            if not self._setpoint_acceptable(norm):
                self.stats["rejected_setpoints"] += 1
                return
            euler = euler_from_quat(*q)
        elif self._sp_last_s == -math.inf:  # attitude ignored and none yet: level, current yaw
            euler = (0.0, 0.0, float(self.ctl.xi[0]))
        if euler is not None:
            self.sp_euler[:] = euler
        self.sp_thrust = min(max(thrust, 0.0), 1.0)
        if self.now_s - self._sp_last_s > MAX_SETPOINT_GAP_S:
            self._sp_stream_start_s = self.now_s  # the stream (re)starts
        self._sp_last_s = self.now_s
        self.stats["accepted_setpoints"] += 1

    def _setpoint_acceptable(self, q_norm: float) -> bool:
        """Dialect check of an otherwise valid setpoint (PX4 normalizes any near-unit quaternion)."""
        return True

    def _offboard_force_n(self) -> float:
        """Collective thrust [N] in the offboard mode: PX4's thrust is normalized 0..1 of the maximum."""
        return self.sp_thrust * self.ctl.max_thrust_n

    def autopilot_params(self) -> dict[str, tuple[float, int]]:
        """The autopilot's own parameters an offboard controller reads back (flightstack.autopilot_checks),
        with their MAVLink types. PX4's: the offboard-loss timeout it flies by, Hold as the loss action
        (what ``_check_offboard_loss`` does), and its hover thrust (this vehicle's, as a tuned PX4 reports)."""
        hover = self.ctl.mass * self.ctl.g / self.ctl.max_thrust_n
        real32, int32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        return {"COM_OF_LOSS_T": (self.com_of_loss_t_s, real32), "COM_OBL_RC_ACT": (5.0, int32),
                "MPC_THR_HOVER": (hover, real32)}  # fmt: skip

    def _on_param_request_read(self, m: mavlink.MAVLink_message, addr: Address) -> None:
        """PARAM_REQUEST_READ of one of ``autopilot_params``, by id (index -1) or index; others are ignored."""
        if not self.server.for_us(m.target_system, m.target_component):
            return
        params = self.autopilot_params()
        names = list(params)
        index = int(m.param_index)
        name = str(m.param_id).split("\x00", 1)[0] if index < 0 else (names[index] if index < len(names) else "")
        if name not in params:
            self.stats["ignored_messages"] += 1
            return
        value, kind = params[name]
        encoded = encode_param_value(value, kind, self.PARAMS_BYTEWISE)
        self.server.send(mavlink.MAVLink_param_value_message(name.encode("ascii"), encoded, kind, len(names),
                                                             names.index(name)), addr)  # fmt: skip

    # --- telemetry --------------------------------------------------------------------------------------
    def _local_position(self) -> mavlink.MAVLink_local_position_ned_message:
        """The estimate in the vehicle's own EKF frame (sim_plant.sim_estimate: its origin and its errors)."""
        self.estimate.advance_to(self.now_s)
        est = self.estimate
        pos, vel = est.delayed(self.ctl.pos_ned_m, self.ctl.vel_ned_m_s)  # EKF2's output lags the vehicle
        p, v = est.local_ned_m(pos), est.local_vel_ned_m_s(vel)
        return mavlink.MAVLink_local_position_ned_message(self.server.time_boot_ms(), *map(float, p), *map(float, v))

    def _attitude_quaternion(self) -> mavlink.MAVLink_attitude_quaternion_message:
        q = quat_from_euler(*map(float, self.ctl.euler_rad))
        w = map(float, self.ctl.omega_b_rad_s)
        return mavlink.MAVLink_attitude_quaternion_message(self.server.time_boot_ms(), *q, *w)

    def _attitude(self) -> mavlink.MAVLink_attitude_message:
        e, w = map(float, self.ctl.euler_rad), map(float, self.ctl.omega_b_rad_s)
        return mavlink.MAVLink_attitude_message(self.server.time_boot_ms(), *e, *w)

    def _sys_status(self) -> mavlink.MAVLink_sys_status_message:
        """Sensors present/enabled; healthy (and PREARM_CHECK passed: arming allowed) while the state is finite."""
        s = self.stats
        bad = s["bad_data"] + s["parse_errors"] + s["truncated_datagrams"] + s["rejected_setpoints"]
        health = SENSORS_PRESENT if self.ctl.measured else 0
        return mavlink.MAVLink_sys_status_message(SENSORS_PRESENT, SENSORS_PRESENT, health, 0, UINT16_MAX, -1, -1, 0,
                                                  min(bad, UINT16_MAX), 0, 0, 0, 0)  # fmt: skip

    def _home_position(self) -> mavlink.MAVLink_home_position_message:
        """Home: on the ground below the start, in the local frame; with GPS also its lat/lon/alt (the EKF's
        belief: its origin's fix carried the GPS error), without (mocap) latitude/longitude 0, as PX4."""
        est = self.estimate
        local = est.home_local_ned_m(self.home_ned_m)
        lat_e7 = lon_e7 = alt_mm = 0
        if est.gps:
            lat, lon, alt = est.geodetic_of_local(local)
            lat_e7, lon_e7, alt_mm = round(lat * 1e7), round(lon * 1e7), round(alt * 1e3)
        x, y, z = map(float, local)
        return mavlink.MAVLink_home_position_message(lat_e7, lon_e7, alt_mm, x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0,
                                                     0.0, int(self.now_s * US_PER_S))  # fmt: skip

    def _gps_global_origin(self) -> mavlink.MAVLink_gps_global_origin_message:
        """The EKF origin: where the vehicle's first GPS fix put it (sim_plant.sim_estimate)."""
        lat, lon, alt = self.estimate.origin_geodetic
        return mavlink.MAVLink_gps_global_origin_message(round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
                                                         int(self.now_s * US_PER_S))  # fmt: skip

    def _gps_raw_int(self) -> mavlink.MAVLink_gps_raw_int_message:
        """The receiver's fix at the estimate (the GPS error is the estimate's bias); eph/epv are dilutions x 100."""
        est, cfg = self.estimate, self.estimate.cfg
        est.advance_to(self.now_s)
        lat, lon, alt = est.geodetic_of_local(est.local_ned_m(self.ctl.pos_ned_m))
        v = self.ctl.vel_ned_m_s
        vel_cm_s = min(int(round(100.0 * math.hypot(float(v[0]), float(v[1])))), UINT16_MAX - 1)
        return mavlink.MAVLink_gps_raw_int_message(
            int(self.now_s * US_PER_S), cfg.gps_fix_type, round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
            80, 120, vel_cm_s, UINT16_MAX, cfg.gps_satellites, round(alt * 1e3),
            round(est.h_acc_m * 1e3), round(est.v_acc_m * 1e3), 30, 0, 0,
        )  # fmt: skip

    def _estimator_status(self) -> mavlink.MAVLink_estimator_status_message:
        """The EKF's view of its position: healthy, absolute, with the estimate model's accuracies."""
        est = self.estimate
        flags = ESTIMATOR_HEALTHY_FLAGS if self.ctl.measured else 0
        return mavlink.MAVLink_estimator_status_message(int(self.now_s * US_PER_S), flags, 0.1, 0.1, 0.1, 0.1, 0.0,
                                                        0.0, est.h_acc_m, est.v_acc_m)  # fmt: skip

    def _extended_sys_state(self) -> mavlink.MAVLink_extended_sys_state_message:
        landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.armed else mavlink.MAV_LANDED_STATE_ON_GROUND
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC, landed)
