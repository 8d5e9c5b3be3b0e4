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
  from ``q``) and the collective thrust ``thrust * max_thrust``. Body rates are never followed
  (accepted and ignored whatever type_mask bits 1/2/4 say); with type_mask bit 128 (ignore
  attitude) the previous attitude setpoint is kept.
* Telemetry by simulated time (``DEFAULT_INTERVALS_S``), changed with MAV_CMD_SET_MESSAGE_INTERVAL
  (511); MAV_CMD_REQUEST_MESSAGE (512) answers AUTOPILOT_VERSION, HEARTBEAT and every streamed
  message; MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES (520) answers AUTOPILOT_VERSION. Every
  COMMAND_LONG or COMMAND_INT gets a COMMAND_ACK (UNSUPPORTED for unknown commands).
* Release hook: the vehicle whose gripper output is wired to the Y cable's hook (``release_hook``)
  answers MAV_CMD_DO_GRIPPER (211) param2 0 (release) by opening it and ACCEPTED (again ACCEPTED
  once open: the hook stays open); grab (param2 1) is DENIED, since no payload can be re-hooked in
  flight. A vehicle without the hook answers UNSUPPORTED (PX4 with no gripper configured).
* SYS_STATUS sensor bits as PX4 on an external position source: gyro, accel, mag, vision position,
  AHRS, the controllers and motor outputs present/enabled/healthy, PREARM_CHECK healthy (armable); no
  GPS, no RC. MAVSDK's ``Telemetry.health`` is built from these bits.

Control laws are the project's own (:mod:`flightstack.laws`): the attitude loop is
``attitude_step`` (command filter, PD + UDE, mixer) exactly as ``FlightStack._attitude_tick`` calls
it; the hold loop is ``tracking_term`` + ``robust_input`` (PD + UDE on position and yaw) +
``command_conversion``, i.e. the paper's single-vehicle law with a constant reference. The position
UDE keeps estimating during OFFBOARD (from the acceleration the offboard thrust and attitude imply),
so a failsafe Hold starts already compensating the cable pull.

Addressing: like PX4's onboard UDP link, messages go to ``remote`` until a message arrives, then to
the address of the last sender. Robustness: garbage, truncated datagrams, unknown ids, messages for
another system and non-finite or out-of-range setpoints and command parameters are counted in
``stats`` and ignored; a NaN never reaches a motor.
"""

from __future__ import annotations

import logging
import math
import socket
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flightstack import laws
from flightstack.loop_gains import Airframe, loop_gains
from ground.config import Gains, VehicleParams
from ground.kinematics import euler_from_quat, quat_from_euler
from mavlink_bridge.datagrams import DatagramParser, receive_datagrams
from sim_plant.plant import Plant

log = logging.getLogger(__name__)

Address = tuple[str, int]

# --- PX4 custom modes (src/modules/commander/px4_custom_mode.h) -----------------------------------
PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_OFFBOARD = 6
PX4_AUTO_SUB_MODE_LOITER = 3
MAIN_MODE_SHIFT = 16
SUB_MODE_SHIFT = 24


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 mode: main << 16 | sub << 24."""
    return (main << MAIN_MODE_SHIFT) | (sub << SUB_MODE_SHIFT)


CUSTOM_MODE_POSCTL = px4_custom_mode(PX4_MAIN_MODE_POSCTL)
CUSTOM_MODE_HOLD = px4_custom_mode(PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_MODE_LOITER)
CUSTOM_MODE_OFFBOARD = px4_custom_mode(PX4_MAIN_MODE_OFFBOARD)
HOLD_MODES = (CUSTOM_MODE_POSCTL, CUSTOM_MODE_HOLD)

# --- commander ---------------------------------------------------------------------------------------
COM_OF_LOSS_T_DEFAULT_S = 1.0  # PX4 COM_OF_LOSS_T
OFFBOARD_MIN_RATE_HZ = 2.0  # setpoints must arrive faster than this ...
PROOF_OF_LIFE_S = 1.0  # ... for more than this before OFFBOARD is accepted
MAX_SETPOINT_GAP_S = 1.0 / OFFBOARD_MIN_RATE_HZ
DISARM_FORCE_MAGIC = 21196  # COMPONENT_ARM_DISARM param2 that forces a disarm in flight
ATT_TYPE_IGNORE_ROLL_RATE = 1  # SET_ATTITUDE_TARGET type_mask bits
ATT_TYPE_IGNORE_PITCH_RATE = 2
ATT_TYPE_IGNORE_YAW_RATE = 4
ATT_TYPE_IGNORE_THRUST = 64
ATT_TYPE_IGNORE_ATTITUDE = 128
QUAT_MIN_NORM = 0.5  # a setpoint quaternion further from unit norm than this is rejected
QUAT_MAX_NORM = 1.5

# --- telemetry ---------------------------------------------------------------------------------------
HEARTBEAT_INTERVAL_S = 1.0
DEFAULT_INTERVALS_S: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: HEARTBEAT_INTERVAL_S,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
}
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
MAVLINK_VERSION_FIELD = 3
MIN_INTERVAL_US = 1000
INTERVAL_DISABLE = -1.0
INTERVAL_DEFAULT = 0.0
MAX_RX_PER_SERVICE = 64
STATUSTEXT_LEN = 50
HASH_LEN = 8
UINT16_MAX = 0xFFFF
UINT32_MAX = 0xFFFFFFFF
MS_PER_S = 1e3
US_PER_S = 1e6
TIME_EPS_S = 1e-9
COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1


class Px4Vehicle:
    """Vehicle ``index`` (0/1) of ``plant`` as a PX4 vehicle on a MAVLink UDP offboard port.

    The dialect lives in the class attributes and the ``_cmd_set_mode`` / ``_check_offboard_loss`` /
    ``_setpoint_acceptable`` / ``_offboard_force_n`` hooks, so another autopilot's vehicle
    (:class:`sim_plant.arducopter_vehicle.ArduCopterVehicle`) is a subclass.
    """

    AUTOPILOT = mavlink.MAV_AUTOPILOT_PX4
    BOOT_MODE = CUSTOM_MODE_POSCTL
    OFFBOARD_MODE = CUSTOM_MODE_OFFBOARD  # the mode that follows SET_ATTITUDE_TARGET
    HOLD_MODES: tuple[int, ...] = HOLD_MODES
    MODE_NAMES = {CUSTOM_MODE_POSCTL: "POSCTL", CUSTOM_MODE_HOLD: "AUTO.LOITER", CUSTOM_MODE_OFFBOARD: "OFFBOARD"}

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
    ) -> None:
        if index not in (0, 1):
            raise ValueError(f"index must be 0 or 1, got {index}")
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {sysid}")
        if not (math.isfinite(com_of_loss_t_s) and com_of_loss_t_s > 0):
            raise ValueError(f"com_of_loss_t_s must be > 0, got {com_of_loss_t_s}")
        self.plant = plant
        self.index = index
        self.sysid = sysid
        self.compid = COMPID
        self.vehicle = vehicle_params
        self.gains = gains
        self.com_of_loss_t_s = float(com_of_loss_t_s)
        self.release_hook = release_hook  # opens the Y cable's hook (None: no gripper on this vehicle)
        self.remote: Address = ("127.0.0.1", 14540 + index) if remote is None else remote
        self._peer: Address | None = None  # last sender: PX4's UDP link answers there

        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._sock.bind(bind)
        self._packer = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=self.compid)

        # --- commander state ---
        self.armed = False
        self.custom_mode = self.BOOT_MODE
        self.now_s = 0.0
        self._sp_last_s = -math.inf  # last valid setpoint
        self._sp_stream_start_s = math.inf  # start of the current unbroken (> 2 Hz) stream
        self.sp_euler = np.zeros(3)  # phi_d, theta_d, psi_d from q
        self.sp_thrust = 0.0  # normalized collective thrust 0..1
        self.stats: dict[str, int] = dict.fromkeys(
            (
                "rx_datagrams", "rx_messages", "bad_data", "unknown_messages", "parse_errors", "not_for_us",
                "rejected_setpoints", "accepted_setpoints", "rejected_commands", "handler_errors",
                "tx_messages", "tx_errors", "offboard_losses", "nan_rejects",
            ),
            0,
        )  # fmt: skip
        self._rx = DatagramParser(sysid, self.compid, self.stats, "parse_errors")

        # --- telemetry schedule ---
        self.intervals_s: dict[int, float] = dict(DEFAULT_INTERVALS_S)
        self._next_due_s: dict[int, float] = dict.fromkeys(self.intervals_s, 0.0)
        self._producers: dict[int, Callable[[], mavlink.MAVLink_message]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
        }
        self._commands: dict[int, Callable[[list[float]], int]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_DO_GRIPPER: self._cmd_gripper,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p: self._reply_message(
                mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            ),
        }
        self._reply_to: Address | None = None

        # --- controller: constants (the FlightStack's, from the same configs) ---
        self.dt_s = 1.0 / gains.attitude_hz
        af = Airframe.of(vehicle_params)
        self.mass, self.g, self.inertia, self.alloc_inv = af.mass_kg, af.gravity_m_s2, af.inertia, af.alloc_inv
        self.rotor_thrust_max, self.ideal = af.rotor_thrust_max_n, af.ideal
        self.max_thrust_n = vehicle_params.max_thrust_n
        lg = loop_gains(gains, vehicle_params, self.dt_s)
        self.kp_xi, self.kd_xi, self.kp_eta, self.kd_eta = lg.kp_xi, lg.kd_xi, lg.kp_eta, lg.kd_eta
        self.t_xi, self.t_eta = lg.t_xi, lg.t_eta
        self.thrust_min_n, self.thrust_max_n, self.max_tilt = lg.thrust_min_n, lg.thrust_max_n, lg.max_tilt_rad
        self.filt_w2, self.filt_2zw, self.filt_ad, self.filt_bd = lg.filt_w2, lg.filt_2zw, lg.filt_ad, lg.filt_bd

        # --- controller: state ---
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.euler = np.zeros(3)
        self.omega = np.zeros(3)
        self.xi = np.zeros(4)
        self.xi_dot = np.zeros(4)
        self.eta = np.zeros(2)
        self.eta_dot = np.zeros(2)
        self.euler_dot = np.zeros(3)
        self.hold_xi = np.zeros(4)
        self.ude_xi_rate0 = np.zeros(4)
        self.ude_xi_int = np.zeros(4)
        self.f_hat_xi = np.zeros(4)
        self.u_t = np.zeros(4)
        self.u_xi = np.zeros(4)
        self.conv = np.zeros(3)  # F [N], phi_d, theta_d
        self.cmd_filter = np.zeros((2, 2))
        self.ude_eta_rate0 = np.zeros(2)
        self.ude_eta_int = np.zeros(2)
        self.f_hat_eta = np.zeros(2)
        self.eta_ref = np.zeros((3, 2))
        self.u_t_eta = np.zeros(2)
        self.u_eta = np.zeros(2)
        self.wrench = np.zeros(4)
        self.motors = np.zeros(4)
        self._zero4 = np.zeros(4)
        self._eta_d = np.zeros(2)
        self._measured = self._measure()
        self.home_ned_m = self.pos.copy()  # PX4 sets home where it armed; the plant starts in hover here

    # --- public API ---------------------------------------------------------------------------------
    @property
    def address(self) -> Address:
        """The bound (host, port) of the vehicle's UDP socket."""
        host, port = self._sock.getsockname()[:2]
        return str(host), int(port)

    @property
    def mode_name(self) -> str:
        return self.MODE_NAMES[self.custom_mode]

    def offboard_signal_ok(self, t_s: float) -> bool:
        """PX4's offboard availability: an unbroken > 2 Hz valid stream for more than 1 s."""
        return t_s - self._sp_last_s <= MAX_SETPOINT_GAP_S and t_s - self._sp_stream_start_s > PROOF_OF_LIFE_S

    def service(self, t_s: float) -> None:
        """Drain and answer the MAVLink that arrived, then send the telemetry due at simulated ``t_s``."""
        if math.isfinite(t_s):
            self.now_s = float(t_s)
        self._measured = self._measure()
        self._drain()
        self._check_offboard_loss()
        for msg_id, interval in self.intervals_s.items():
            if interval <= 0 or self.now_s + TIME_EPS_S < self._next_due_s[msg_id]:
                continue
            nxt = self._next_due_s[msg_id] + interval
            self._next_due_s[msg_id] = nxt if nxt > self.now_s else self.now_s + interval
            self._emit(msg_id, None)

    def control(self, t_s: float) -> np.ndarray:
        """The four normalized motor commands (PX4 quad-X order) for this attitude tick.

        Disarmed: zeros. OFFBOARD: the attitude controller follows the last SET_ATTITUDE_TARGET.
        POSCTL / AUTO.LOITER: hold the position and yaw captured when the mode (or arming) began.
        A non-finite measurement holds the last commands (counted in ``stats["nan_rejects"]``).
        """
        if math.isfinite(t_s):
            self.now_s = float(t_s)
        self._measured = self._measure()
        self._check_offboard_loss()
        if not self.armed:
            self.motors[:] = 0.0
            return self.motors.copy()
        if not self._measured:
            self.stats["nan_rejects"] += 1
            return self.motors.copy()
        if self.custom_mode == self.OFFBOARD_MODE:
            phi_d = min(max(self.sp_euler[0], -self.max_tilt), self.max_tilt)
            theta_d = min(max(self.sp_euler[1], -self.max_tilt), self.max_tilt)
            e_psi = laws.wrap_pi(self.sp_euler[2] - self.xi[0])
            u_psi = self.kp_xi[0] * e_psi - self.kd_xi[0] * self.xi_dot[0]
            self.conv[0] = self._offboard_force_n()
            self.conv[1], self.conv[2] = phi_d, theta_d
            self._track_disturbance(float(self.conv[0]), u_psi)
        else:
            laws.tracking_term(
                self._zero4, self.hold_xi, self._zero4, self.xi, self.xi_dot, self.kp_xi, self.kd_xi, self.u_t
            )
            laws.robust_input(
                True, self.xi_dot, self.ude_xi_rate0, self.ude_xi_int, self.t_xi, self.dt_s,
                self.u_t, self._zero4, self.f_hat_xi, self.u_xi,
            )  # fmt: skip
            laws.command_conversion(
                self.u_xi, self.euler, self.mass, self.g, self.thrust_min_n, self.thrust_max_n, self.max_tilt, self.conv
            )
            u_psi = self.u_xi[0]
        self._eta_d[:] = self.conv[1:]
        ok = laws.attitude_step(
            self.cmd_filter, self._eta_d, self.filt_ad, self.filt_bd, self.filt_w2, self.filt_2zw,
            self.eta, self.eta_dot, self.kp_eta, self.kd_eta,
            True, self.ude_eta_rate0, self.ude_eta_int, self.t_eta, self.dt_s,
            float(self.conv[0]), float(u_psi), self.inertia, self.alloc_inv, self.rotor_thrust_max, self.ideal,
            self.eta_ref, self.u_t_eta, self.f_hat_eta, self.u_eta, self.wrench, self.motors,
        )  # fmt: skip
        if not ok:  # the mixer left the motors untouched
            self.stats["nan_rejects"] += 1
        return self.motors.copy()

    def _offboard_force_n(self) -> float:
        """Collective thrust [N] in the offboard mode: PX4's thrust is normalized 0..1 of the maximum."""
        return self.sp_thrust * self.max_thrust_n

    def _track_disturbance(self, thrust_n: float, u_psi: float) -> None:
        """Keep the position UDE running while OFFBOARD flies, so Hold starts with f_hat (the cable pull).

        The acceleration the offboard thrust and the measured attitude imply is ``command_conversion``
        inverted (the same linearised (55)-(58)); integrating it plus f_hat makes (54) filter
        xi'' - u_applied, exactly as in Hold, so the estimate is continuous across the switch (PX4
        likewise keeps its velocity integrator and hover-thrust estimate across mode changes).
        """
        laws.ude_estimate(self.xi_dot, self.ude_xi_rate0, self.ude_xi_int, self.t_xi, self.f_hat_xi)
        phi, theta, psi = float(self.euler[0]), float(self.euler[1]), float(self.euler[2])
        a_fwd = -theta * thrust_n * math.cos(phi) / self.mass  # along the yaw heading
        a_lat = -phi * thrust_n / self.mass
        sp, cp = math.sin(psi), math.cos(psi)
        self.u_t[0] = u_psi
        self.u_t[1] = a_fwd * cp + a_lat * sp
        self.u_t[2] = a_fwd * sp - a_lat * cp
        self.u_t[3] = self.g - thrust_n * math.cos(phi) * math.cos(theta) / self.mass
        for k in range(4):
            self.ude_xi_int[k] += (self.u_t[k] + self.f_hat_xi[k]) * self.dt_s

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT (truncated to 50 characters)."""
        raw = text.encode("ascii", "replace")[:STATUSTEXT_LEN]
        self._send(mavlink.MAVLink_statustext_message(severity, raw, 0, 0))

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Px4Vehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- commander ------------------------------------------------------------------------------------
    def _set_mode(self, custom_mode: int) -> None:
        if custom_mode != self.custom_mode:
            log.info("vehicle %d: mode %s -> %s", self.sysid, self.custom_mode, custom_mode)
        if custom_mode in self.HOLD_MODES and (self.custom_mode not in self.HOLD_MODES or not self.armed):
            self._start_hold()
        self.custom_mode = custom_mode

    def _start_hold(self) -> None:
        """Capture the position and yaw to hold (PX4 AUTO.LOITER: hold where the switch happened)."""
        self.hold_xi[:] = self.xi

    def _reset_position_ude(self) -> None:
        self.ude_xi_rate0[:] = self.xi_dot
        self.ude_xi_int[:] = 0.0
        self.f_hat_xi[:] = 0.0

    def _reset_attitude_loop(self) -> None:
        self.cmd_filter[:, 0] = self.eta
        self.cmd_filter[:, 1] = 0.0
        self.ude_eta_rate0[:] = self.eta_dot
        self.ude_eta_int[:] = 0.0
        self.f_hat_eta[:] = 0.0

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
            if not self._measured:
                return mavlink.MAV_RESULT_DENIED
            if not self.armed:
                self.armed = True
                self._reset_attitude_loop()
                self._reset_position_ude()
                self._start_hold()
            return mavlink.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if self.armed and p[1] != DISARM_FORCE_MAGIC:
                return mavlink.MAV_RESULT_DENIED  # always in air: PX4 refuses a non-forced disarm
            self.armed = False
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

    def _cmd_set_interval(self, p: list[float]) -> int:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return mavlink.MAV_RESULT_DENIED
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in DEFAULT_INTERVALS_S:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == INTERVAL_DISABLE:
            self.intervals_s[msg_id] = 0.0
        elif interval_us == INTERVAL_DEFAULT:
            self.intervals_s[msg_id] = DEFAULT_INTERVALS_S[msg_id]
        elif interval_us >= MIN_INTERVAL_US:
            self.intervals_s[msg_id] = interval_us / US_PER_S
        else:
            return mavlink.MAV_RESULT_DENIED
        self._next_due_s[msg_id] = self.now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> int:
        if not math.isfinite(p[0]):
            return mavlink.MAV_RESULT_DENIED
        return self._reply_message(int(p[0]))

    def _reply_message(self, msg_id: int) -> int:
        if msg_id not in self._producers:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._emit(msg_id, self._reply_to)
        return mavlink.MAV_RESULT_ACCEPTED

    # --- receive ----------------------------------------------------------------------------------------
    def _drain(self) -> None:
        for data, addr in receive_datagrams(self._sock, MAX_RX_PER_SERVICE, self.stats, "tx_errors"):
            self._on_datagram(data, addr)

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        for m in self._rx.parse(data, addr):
            kind = m.get_type()
            self._peer = addr
            try:
                if kind == "SET_ATTITUDE_TARGET":
                    self._on_set_attitude_target(m)
                elif kind == "COMMAND_LONG":
                    self._on_command_long(m, addr)
                elif kind == "COMMAND_INT":
                    self._on_command_int(m, addr)
            except Exception:
                self.stats["handler_errors"] += 1
                log.exception("vehicle %d: error handling %s", self.sysid, kind)

    def _for_us(self, target_system: int, target_component: int) -> bool:
        ok = target_system in (0, self.sysid) and target_component in (0, self.compid)
        if not ok:
            self.stats["not_for_us"] += 1
        return ok

    def _on_set_attitude_target(self, m: mavlink.MAVLink_set_attitude_target_message) -> None:
        """Validate a setpoint; only a finite one with thrust counts as proof of life (PX4)."""
        if not self._for_us(m.target_system, m.target_component):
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
            euler = (0.0, 0.0, float(self.xi[0]))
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

    def _on_command_long(self, m: mavlink.MAVLink_command_long_message, addr: Address) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        params = [float(m.param1), float(m.param2), float(m.param3), float(m.param4)]
        params += [float(m.param5), float(m.param6), float(m.param7)]
        self._on_command(m, addr, params)

    def _on_command_int(self, m: mavlink.MAVLink_command_int_message, addr: Address) -> None:
        """COMMAND_INT: the same commands, params 5-7 carried as x, y (int32) and z (PX4 answers both)."""
        if not self._for_us(m.target_system, m.target_component):
            return
        params = [float(m.param1), float(m.param2), float(m.param3), float(m.param4)]
        params += [float(m.x), float(m.y), float(m.z)]
        self._on_command(m, addr, params)

    def _on_command(self, m: mavlink.MAVLink_message, addr: Address, params: list[float]) -> None:
        handler = self._commands.get(int(m.command))
        self._reply_to = addr
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            try:
                result = handler(params)
            except Exception:
                self.stats["handler_errors"] += 1
                log.exception("vehicle %d: command %d failed", self.sysid, m.command)
                result = mavlink.MAV_RESULT_FAILED
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.stats["rejected_commands"] += 1
        ack = mavlink.MAVLink_command_ack_message(int(m.command), result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        self._send(ack, addr)
        self._reply_to = None

    # --- send -------------------------------------------------------------------------------------------
    def _destination(self) -> Address:
        return self._peer if self._peer is not None else self.remote

    def _send(self, msg: mavlink.MAVLink_message, addr: Address | None = None) -> None:
        try:
            buf = msg.pack(self._packer)
        except Exception:
            self.stats["handler_errors"] += 1
            log.exception("vehicle %d: cannot pack %s", self.sysid, msg.get_type())
            return
        self._packer.seq = (self._packer.seq + 1) % 256
        try:
            self._sock.sendto(buf, addr or self._destination())
            self.stats["tx_messages"] += 1
        except OSError:
            self.stats["tx_errors"] += 1

    def _emit(self, msg_id: int, addr: Address | None) -> None:
        try:
            msg = self._producers[msg_id]()
        except Exception:
            self.stats["handler_errors"] += 1
            log.exception("vehicle %d: cannot build message %d", self.sysid, msg_id)
            return
        self._send(msg, addr)

    def _measure(self) -> bool:
        """Read the plant (perfect state, like PX4's EKF on mocap); False if not finite."""
        self.plant.read_vehicle(self.index, self.pos, self.vel, self.euler, self.omega)
        return bool(
            laws.ingest(
                self.pos, self.vel, self.euler, self.omega,
                self.xi, self.xi_dot, self.eta, self.eta_dot, self.euler_dot,
            )
        )  # fmt: skip

    def _time_boot_ms(self) -> int:
        return int(max(0.0, self.now_s) * MS_PER_S) & UINT32_MAX

    def _heartbeat(self) -> mavlink.MAVLink_heartbeat_message:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, self.AUTOPILOT, base, self.custom_mode, status, MAVLINK_VERSION_FIELD
        )

    def _local_position(self) -> mavlink.MAVLink_local_position_ned_message:
        p, v = self.pos, self.vel
        return mavlink.MAVLink_local_position_ned_message(self._time_boot_ms(), *map(float, p), *map(float, v))

    def _attitude_quaternion(self) -> mavlink.MAVLink_attitude_quaternion_message:
        q = quat_from_euler(*map(float, self.euler))
        return mavlink.MAVLink_attitude_quaternion_message(self._time_boot_ms(), *q, *map(float, self.omega))

    def _attitude(self) -> mavlink.MAVLink_attitude_message:
        return mavlink.MAVLink_attitude_message(self._time_boot_ms(), *map(float, self.euler), *map(float, self.omega))

    def _sys_status(self) -> mavlink.MAVLink_sys_status_message:
        """Sensors present/enabled; healthy (and PREARM_CHECK passed: arming allowed) while the state is finite."""
        bad = self.stats["bad_data"] + self.stats["parse_errors"] + self.stats["rejected_setpoints"]
        health = SENSORS_PRESENT if self._measured else 0
        return mavlink.MAVLink_sys_status_message(SENSORS_PRESENT, SENSORS_PRESENT, health, 0, UINT16_MAX, -1, -1, 0,
                                                  min(bad, UINT16_MAX), 0, 0, 0, 0)  # fmt: skip

    def _home_position(self) -> mavlink.MAVLink_home_position_message:
        """Home: the start position in the local frame (no GPS: latitude/longitude 0, as PX4 with mocap)."""
        x, y, z = map(float, self.home_ned_m)
        return mavlink.MAVLink_home_position_message(0, 0, 0, x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                     int(self.now_s * US_PER_S))  # fmt: skip

    def _extended_sys_state(self) -> mavlink.MAVLink_extended_sys_state_message:
        landed = mavlink.MAV_LANDED_STATE_IN_AIR if self.armed else mavlink.MAV_LANDED_STATE_ON_GROUND
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC, landed)

    def _autopilot_version(self) -> mavlink.MAVLink_autopilot_version_message:
        zero = [0] * HASH_LEN
        return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, 0, 0, 0, 0, zero, zero, zero, 0, 0, self.sysid)
