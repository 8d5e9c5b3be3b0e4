"""Vehicle mode, ArduPilot flavour: one simulated quadrotor that speaks ArduCopter's dialect.

The same onboard controllers and telemetry as :class:`~sim_plant.px4_vehicle.Px4Vehicle`; what
differs is what an offboard attitude controller meets on an ArduCopter (see the ArduPilot wiki,
"Copter Commands in Guided Mode", and GCS_Mavlink/mode_guided), each checked against real ArduCopter
SITL (4.7-dev) where noted:

* HEARTBEAT ``autopilot`` = MAV_AUTOPILOT_ARDUPILOTMEGA, ``custom_mode`` = the mode number. Modes
  here: GUIDED (4, the boot mode: the stand-in starts in the air, as a vehicle someone took off and left
  holding in GUIDED), LOITER (5), BRAKE (17) and GUIDED_NOGPS (20), set with MAV_CMD_DO_SET_MODE (param1 =
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = the number), any time: ArduPilot has no proof-of-life rule.
* GUIDED and BRAKE hold the position where they began. LOITER follows the pilot's sticks; with none (the
  throttle stick low, as in SITL without RC) it descends at PILOT_SPEED_UP (2.5 m/s, PILOT_SPEED_DN being
  0) while holding its horizontal position: real SITL fell at 2.44 m/s and hit the ground 3 s after a
  hand-back to LOITER (issue 15). The stand-in has no ground: it sinks on.
* SET_ATTITUDE_TARGET is taken in GUIDED_NOGPS and in GUIDED (where it switches GUIDED to attitude
  control until the next mode change: real ArduCopter does, and a setpoint sent during a GUIDED take-off
  ends it), only with a quaternion of unit norm to within 1e-3; ignored, not counted as rejected, in
  other modes.
* ``thrust``: with GUID_OPTIONS bit 3 (``guid_options & 8``) real collective thrust 0..1 of the
  maximum, as PX4; otherwise a climb-rate demand, 0.5 = hold altitude, 1 = climb at
  ``climb_up_m_s`` (WPNAV_SPEED_UP), 0 = descend at ``climb_down_m_s`` (WPNAV_SPEED_DN), flown by the
  vehicle's own vertical loop: ArduCopter's cascade (PSC_POSZ_P, PSC_VELZ_P defaults) on an altitude
  target moved at the demanded rate, plus the vehicle's disturbance estimate (its "I" term).
* GUID_TIMEOUT (3 s): with no setpoint for that long while flying them the vehicle levels and holds its
  altitude, and stays in the mode (it does not switch to a hold mode as PX4 does).
* Not simulated: NAV_TAKEOFF and landing (the stand-in starts airborne and has no ground), hence no
  landed auto-disarm either; real ArduCopter's are exercised by tests/test_ardupilot_offboard.py.
"""

from __future__ import annotations

import logging
import math

from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.modes import COPTER_BRAKE, COPTER_GUIDED, COPTER_GUIDED_NOGPS, COPTER_LOITER
from sim_plant.px4_vehicle import Px4Vehicle

log = logging.getLogger(__name__)

LOITER = COPTER_LOITER
BRAKE = COPTER_BRAKE
GUIDED = COPTER_GUIDED
GUIDED_NOGPS = COPTER_GUIDED_NOGPS
MODE_NAMES = {GUIDED: "GUIDED", LOITER: "LOITER", BRAKE: "BRAKE", GUIDED_NOGPS: "GUIDED_NOGPS"}
PILOT_SPEED_UP_M_S = 2.5  # ArduCopter's default; PILOT_SPEED_DN 0 means "as PILOT_SPEED_UP": the stick-low descent
GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST = 8  # bit 3: thrust is thrust, not a climb rate
GUID_TIMEOUT_S = 3.0
PSC_POSZ_P = 1.0  # ArduCopter's vertical position gain [1/s] (default)
PSC_VELZ_P = 5.0  # ... and vertical velocity gain [1/s]: a_z = VELZ_P (v_target + POSZ_P e_z - v_z)
QUAT_UNIT_TOL = 1e-3
CLIMB_RATE_HOLD = 0.5


class ArduCopterVehicle(Px4Vehicle):
    """A Px4Vehicle with ArduCopter's modes, setpoint rules and thrust meanings (module docstring)."""

    AUTOPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    SENDS_ESTIMATOR_STATUS = False  # ArduPilot reports EKF_STATUS_REPORT; the accuracy comes from GPS_RAW_INT
    PARAMS_BYTEWISE = False  # ArduPilot sends the number itself (C cast)
    BOOT_MODE = GUIDED
    OFFBOARD_MODE = GUIDED_NOGPS
    HOLD_MODES = (GUIDED, LOITER, BRAKE)
    MODE_NAMES = MODE_NAMES
    # AC_AttitudeControl's structure and stock gains (sim_plant/ardupilot_attitude_control.py)
    ATTITUDE_CONTROL = "ardupilot"
    TAKES_OFF = False  # ArduPilot's NAV_TAKEOFF (GUIDED, relative altitude) is not simulated

    def __init__(self, *args: object, guid_options: int = 0, climb_up_m_s: float = 2.5,
                 climb_down_m_s: float = 1.5, **kwargs: object) -> None:  # fmt: skip
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        if not (climb_up_m_s > 0 and climb_down_m_s > 0):
            raise ValueError("climb rates must be > 0")
        self.guid_options = int(guid_options)
        self.climb_up_m_s = climb_up_m_s
        self.climb_down_m_s = climb_down_m_s
        self.z_target_m = 0.0  # the vertical loop's altitude target in the climb-rate meaning
        self.guid_timeouts = 0
        self.guided_angle = False  # GUIDED took an attitude target: it flies them until the next mode change

    def autopilot_params(self) -> dict[str, tuple[float, int]]:
        """ArduCopter's: GUID_TIMEOUT, GUID_OPTIONS (this vehicle's) and MOT_THST_HOVER (its hover thrust)."""
        hover = self.ctl.mass * self.ctl.g / self.ctl.max_thrust_n
        real32 = mavlink.MAV_PARAM_TYPE_REAL32
        return {"GUID_TIMEOUT": (GUID_TIMEOUT_S, real32),
                "GUID_OPTIONS": (float(self.guid_options), mavlink.MAV_PARAM_TYPE_INT32),
                "MOT_THST_HOVER": (hover, real32)}  # fmt: skip

    @property
    def thrust_is_thrust(self) -> bool:
        return bool(self.guid_options & GUID_OPTIONS_SET_ATTITUDE_TARGET_THRUST)

    def _set_mode(self, custom_mode: int) -> None:
        if custom_mode == GUIDED_NOGPS and self.custom_mode != GUIDED_NOGPS:
            self._start_angle_control()
        self.guided_angle = False  # any mode change: GUIDED starts in position hold
        super()._set_mode(custom_mode)

    def _start_angle_control(self) -> None:
        """Entering attitude control: level at this yaw, holding this altitude, until the first setpoint."""
        self.z_target_m = float(self.ctl.xi[3])
        self.sp_euler[:] = (0.0, 0.0, float(self.ctl.xi[0]))
        self.sp_thrust = CLIMB_RATE_HOLD if not self.thrust_is_thrust else self.sp_thrust
        self._sp_last_s = self.now_s

    def _follows_setpoints(self) -> bool:
        return self.custom_mode == GUIDED_NOGPS or (self.custom_mode == GUIDED and self.guided_angle)

    def _hold(self) -> bool:
        """GUIDED and BRAKE hold where they began; LOITER without a pilot sinks at the stick-low rate."""
        ctl = self.ctl
        ctl.hold_xi_dot[3] = PILOT_SPEED_UP_M_S if self.custom_mode == LOITER else 0.0  # NED: down
        ctl.hold_xi[3] += ctl.hold_xi_dot[3] * ctl.dt_s
        return ctl.hold()

    def _cmd_set_mode(self, p: list[float]) -> int:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return mavlink.MAV_RESULT_DENIED
        if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = int(p[1])
        if mode not in MODE_NAMES:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._set_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def _on_set_attitude_target(self, m: mavlink.MAVLink_set_attitude_target_message) -> None:
        if self.custom_mode not in (GUIDED, GUIDED_NOGPS):
            return  # ArduPilot takes attitude targets only in its guided modes
        if self.custom_mode == GUIDED and not self.guided_angle:
            self._start_angle_control()  # GUIDED switches to attitude control (mode_guided.cpp angle_control_start)
            self.guided_angle = True
        super()._on_set_attitude_target(m)

    def _setpoint_acceptable(self, q_norm: float) -> bool:
        return abs(q_norm - 1.0) <= QUAT_UNIT_TOL

    def _check_offboard_loss(self) -> None:
        """GUID_TIMEOUT: level out and hold altitude, stay in the mode (no mode change)."""
        if not self._follows_setpoints() or self.now_s - self._sp_last_s <= GUID_TIMEOUT_S:
            return
        if self.sp_euler[0] != 0.0 or self.sp_euler[1] != 0.0 or self.sp_thrust != CLIMB_RATE_HOLD:
            self.guid_timeouts += 1
            log.warning("vehicle %d: GUID_TIMEOUT at t=%.3f s: level, holding altitude", self.sysid, self.now_s)
        self.sp_euler[0] = self.sp_euler[1] = 0.0
        self.sp_thrust = CLIMB_RATE_HOLD

    def _offboard_force_n(self) -> float:
        timed_out = self.now_s - self._sp_last_s > GUID_TIMEOUT_S
        if self.thrust_is_thrust and not timed_out:
            return super()._offboard_force_n()
        # climb-rate meaning: the vehicle's vertical loop tracks an altitude target moved at the demand
        ctl = self.ctl
        t = self.sp_thrust - CLIMB_RATE_HOLD
        climb_up = 2.0 * t * (self.climb_up_m_s if t >= 0 else self.climb_down_m_s)
        vz_ref = -climb_up  # NED
        self.z_target_m += vz_ref * ctl.dt_s
        v_target = vz_ref + PSC_POSZ_P * (self.z_target_m - float(ctl.xi[3]))
        u_z = PSC_VELZ_P * (v_target - float(ctl.xi_dot[3])) - float(ctl.f_hat_xi[3])  # f_hat: the base's UDE
        cf, ct = max(math.cos(float(ctl.euler_rad[0])), 0.2), max(math.cos(float(ctl.euler_rad[1])), 0.2)
        force = ctl.mass * (ctl.g - u_z) / (cf * ct)
        return min(max(force, ctl.thrust_min_n), ctl.thrust_max_n)
