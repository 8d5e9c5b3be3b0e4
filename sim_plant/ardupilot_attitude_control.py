"""ArduCopter's attitude control (AC_AttitudeControl_Multi, stock defaults) on ycable's airframe.

What a simulated ArduCopter (:class:`~sim_plant.arducopter_vehicle.ArduCopterVehicle`) does with a
GUIDED_NOGPS attitude target, in the structure of ``AC_AttitudeControl::input_quaternion``:

1. Rate control first, on the previous tick's body-rate target (ArduCopter's fast loop runs the rate
   controller before the flight mode): per axis AC_PID ``update_all``: target filtered at FLTT,
   error at FLTE, D of the error filtered at FLTD, I clamped to IMAX and frozen while the motors
   report the axis limited and the error would grow it.
2. Mixing: quad-X with ArduCopter's normalized factors (roll and pitch +-0.5 per motor, yaw +-0.5),
   thrust reduced first when a motor saturates, outputs clipped to [0, 1]; then the motor lag
   (``motor_tau_s`` topped up over the plant's own rotor lag, as the PX4 stand-in) and sqrt(u).
3. Input shaping: the attitude target moves towards the setpoint with the body-rate target from
   ``input_shaping_angle`` (sqrt controller with gain 1/ATC_INPUT_TC and ATC_ACCEL_*_MAX, then the
   rate change limited by ATC_ACCEL_*_MAX per tick) when ATC_RATE_FF_ENAB is set.
4. Angle P (``update_ang_vel_target_from_att_error``): sqrt controller with ATC_ANG_*_P and half of
   ATC_ACCEL_*_MAX (within ArduCopter's 40..720 deg/s^2 bounds) on the error between the target and
   the vehicle, plus the target's rate (feed-forward).

Simplifications (said where they matter): the attitude error is the rotation vector of
q^-1 q_target (ArduCopter splits it into thrust-vector and heading parts; the same for small
errors); the throttle-vs-attitude mix and angle boost are not modelled; it runs at the vehicle tick
(250 Hz), not SCHED_LOOP_RATE 400 Hz. The torque scale: one unit of ArduCopter's normalized roll
torque gives the angular acceleration one unit of PX4's gives on SIH
(:func:`~sim_plant.px4_attitude_control.torque_scale`'s numerator), since the stock gains' own
airframe (ArduPilot's SITL quad) is not modelled here.
"""

from __future__ import annotations

import math

import numpy as np

from ground.airframe import allocation_matrix
from ground.autopilot_attitude import ArduCopterAttitudeParams
from ground.config import VehicleParams
from sim_plant.motor_output import MotorOutput
from sim_plant.px4_attitude_control import Quat, canonical, qinv, qmul

RP_ACCEL_MIN, RP_ACCEL_MAX = math.radians(40.0), math.radians(720.0)  # AC_ATTITUDE_ACCEL_RP_CONTROLLER_*
Y_ACCEL_MIN, Y_ACCEL_MAX = math.radians(10.0), math.radians(120.0)  # AC_ATTITUDE_ACCEL_Y_CONTROLLER_*
# AP_MotorsMatrix quad-X factors (PX4 motor order: front-right, rear-left, front-left, rear-right)
MIX_ROLL = (-0.5, 0.5, 0.5, -0.5)
MIX_PITCH = (0.5, -0.5, 0.5, -0.5)
MIX_YAW = (0.5, 0.5, -0.5, -0.5)
# The reference angular acceleration of one unit of normalized torque (PX4 on SIH: roll/pitch 4 x 0.707 x
# 0.2 m x 5 N / 0.025 kg m^2, yaw 4 x 0.1 N m / 0.03 kg m^2), docs/model.md.
REFERENCE_ACCEL_RAD_S2 = (4 * math.sqrt(0.5) * 0.2 * 5.0 / 0.025, 4 * math.sqrt(0.5) * 0.2 * 5.0 / 0.025, 0.4 / 0.03)


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """AP_Math's sqrt_controller: linear near zero, sqrt-shaped (limited deceleration) beyond."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error) if error != 0.0 else 0.0
    else:
        linear = second_ord_lim / (p * p)
        if error > linear:
            rate = math.sqrt(2.0 * second_ord_lim * (error - linear / 2.0))
        elif error < -linear:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - linear / 2.0))
        else:
            rate = error * p
    if dt > 0.0:
        return min(max(rate, -abs(error) / dt), abs(error) / dt)
    return rate


def _alpha(dt: float, hz: float) -> float:
    return 1.0 if hz <= 0.0 else dt / (dt + 1.0 / (2.0 * math.pi * hz))


def _rotvec(q: Quat) -> tuple[float, float, float]:
    """Rotation vector (axis times angle) of a unit quaternion (to_axis_angle)."""
    q = canonical(q)
    s = math.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if s < 1e-9:
        return (2.0 * q[1], 2.0 * q[2], 2.0 * q[3])
    k = 2.0 * math.atan2(s, q[0]) / s
    return (k * q[1], k * q[2], k * q[3])


def _from_rotvec(v: tuple[float, float, float]) -> Quat:
    a = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if a < 1e-12:
        return (1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), v[0] * s, v[1] * s, v[2] * s)


def _rotate(q: Quat, v: tuple[float, float, float]) -> tuple[float, float, float]:
    r = qmul(qmul(q, (0.0, *v)), qinv(q))
    return (r[1], r[2], r[3])


def _normalize(q: Quat) -> Quat:
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


class ArduCopterAttitudeControl:
    """One vehicle's ArduCopter attitude + rate loop, mixer and motor lag (module docstring)."""

    def __init__(self, params: ArduCopterAttitudeParams, vehicle: VehicleParams, rate_hz: float) -> None:
        p = params
        self.params = p
        self.dt_s = dt = 1.0 / rate_hz
        steps = p.setpoint_delay_s * rate_hz
        if abs(steps - round(steps)) > 1e-6:
            raise ValueError(f"ArduPilot setpoint_delay_s {p.setpoint_delay_s:g} is not a multiple of the tick")
        self.delay_ticks = int(round(steps))
        self.ang_p = (p.atc_ang_rll_p, p.atc_ang_pit_p, p.atc_ang_yaw_p)
        self.accel_max = tuple(
            math.radians(v / 100.0) for v in (p.atc_accel_r_max, p.atc_accel_p_max, p.atc_accel_y_max)
        )
        self.ctrl_accel = (
            min(max(self.accel_max[0] / 2.0, RP_ACCEL_MIN), RP_ACCEL_MAX),
            min(max(self.accel_max[1] / 2.0, RP_ACCEL_MIN), RP_ACCEL_MAX),
            min(max(self.accel_max[2] / 2.0, Y_ACCEL_MIN), Y_ACCEL_MAX),
        )
        self.kp = (p.atc_rat_rll_p, p.atc_rat_pit_p, p.atc_rat_yaw_p)
        self.ki = (p.atc_rat_rll_i, p.atc_rat_pit_i, p.atc_rat_yaw_i)
        self.kd = (p.atc_rat_rll_d, p.atc_rat_pit_d, p.atc_rat_yaw_d)
        self.imax = (p.atc_rat_rll_imax, p.atc_rat_pit_imax, p.atc_rat_yaw_imax)
        self.a_t = tuple(_alpha(dt, f) for f in (p.atc_rat_rll_fltt, p.atc_rat_pit_fltt, p.atc_rat_yaw_fltt))
        self.a_e = tuple(_alpha(dt, f) for f in (p.atc_rat_rll_flte, p.atc_rat_pit_flte, p.atc_rat_yaw_flte))
        self.a_d = tuple(_alpha(dt, f) for f in (p.atc_rat_rll_fltd, p.atc_rat_pit_fltd, p.atc_rat_yaw_fltd))
        # torque scale: our angular acceleration per unit of ArduCopter's normalized torque -> the reference's
        ours = allocation_matrix(vehicle.rotor)[1:4] * vehicle.rotor.max_rotor_thrust_n
        mix = (MIX_ROLL, MIX_PITCH, MIX_YAW)
        self.scale = tuple(
            REFERENCE_ACCEL_RAD_S2[k] / (float(ours[k] @ np.array(mix[k])) / vehicle.inertia_kg_m2[k]) for k in range(3)
        )
        self.motors = MotorOutput(vehicle, p.motor_tau_s, dt)
        self.u = np.zeros(4)
        self.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0)

    def reset(self, omega_b: tuple[float, float, float], q: Quat, thrust: float) -> None:
        """At arming: the target at the current attitude and rates, integrators zero, motors at ``thrust``."""
        self.att_target: Quat = q
        self.ang_vel_target = [0.0, 0.0, 0.0]  # input shaping's body-rate target
        self.ang_vel_body = list(omega_b)  # the rate controller's target
        self.pid_target = list(omega_b)
        self.pid_error = [0.0, 0.0, 0.0]
        self.pid_deriv = [0.0, 0.0, 0.0]
        self.pid_int = [0.0, 0.0, 0.0]
        self.limit = [False, False, False]
        self.thrust_cmd = thrust
        self.fifo: list[tuple[Quat, float]] = [(q, thrust)] * (self.delay_ticks + 1)
        self.u[:] = thrust
        self.motors.reset(thrust)

    def update(self, q: Quat, omega_b: tuple[float, float, float], q_sp: Quat, thrust_sp: float,
               delayed: bool = True) -> bool:  # fmt: skip
        """One tick (as :meth:`Px4AttitudeControl.update`); False, outputs untouched, on non-finite input."""
        if not all(math.isfinite(v) for v in (*q, *omega_b, *q_sp, thrust_sp)):
            return False
        if math.sqrt(sum(v * v for v in q_sp)) < 1e-6:
            return False
        q_sp = _normalize(q_sp)
        thrust_sp = min(max(thrust_sp, 0.0), 1.0)
        torque = self._rate_control(omega_b)
        self._mix(torque, self.thrust_cmd)
        self.motors.step(self.u)
        self.fifo.append((q_sp, thrust_sp))
        del self.fifo[0]
        sp = self.fifo[0] if delayed else self.fifo[-1]
        self._attitude(q, sp[0])
        self.thrust_cmd = sp[1]
        return True

    @property
    def u_motor(self) -> np.ndarray:
        """After the motor lag: the thrust fractions the plant is asked for."""
        return self.motors.u_motor

    def plant_commands(self, out: np.ndarray) -> None:
        """The plant's normalized rotor-speed commands (:meth:`MotorOutput.plant_commands`)."""
        self.motors.plant_commands(out)

    def _rate_control(self, gyro: tuple[float, float, float]) -> list[float]:
        out = [0.0, 0.0, 0.0]
        dt = self.dt_s
        for i in range(3):
            self.pid_target[i] += self.a_t[i] * (self.ang_vel_body[i] - self.pid_target[i])
            last = self.pid_error[i]
            self.pid_error[i] += self.a_e[i] * ((self.pid_target[i] - gyro[i]) - self.pid_error[i])
            self.pid_deriv[i] += self.a_d[i] * ((self.pid_error[i] - last) / dt - self.pid_deriv[i])
            e = self.pid_error[i]
            integ = self.pid_int[i]
            if not self.limit[i] or (integ > 0.0 > e) or (integ < 0.0 < e):
                self.pid_int[i] = min(max(integ + e * self.ki[i] * dt, -self.imax[i]), self.imax[i])
            out[i] = self.kp[i] * e + self.pid_int[i] + self.kd[i] * self.pid_deriv[i]
        return out

    def _mix(self, torque: list[float], thrust: float) -> None:
        r, p, y = (torque[k] * self.scale[k] for k in range(3))
        rp = [MIX_ROLL[i] * r + MIX_PITCH[i] * p + MIX_YAW[i] * y for i in range(4)]
        hi, lo = max(rp), min(rp)
        t = min(thrust, 1.0 - hi) if hi < 1.0 else thrust  # thrust gives way first ...
        t = max(t, -lo) if -lo < 1.0 else t  # ... but not below what the lowest motor needs
        limited = thrust + hi > 1.0 or thrust + lo < 0.0
        for i in range(4):
            self.u[i] = min(max(t + rp[i], 0.0), 1.0)
        clipped = any(t + rp[i] > 1.0 or t + rp[i] < 0.0 for i in range(4))
        self.limit = [limited and clipped] * 3

    def _attitude(self, q: Quat, q_desired: Quat) -> None:
        dt = self.dt_s
        # update_attitude_target: the target moves on by its rate
        self.att_target = _normalize(qmul(self.att_target, _from_rotvec(tuple(w * dt for w in self.ang_vel_target))))
        if self.params.atc_rate_ff_enab:
            err = _rotvec(qmul(qinv(self.att_target), q_desired))
            for i in range(3):
                desired = sqrt_controller(err[i], 1.0 / max(self.params.atc_input_tc, 0.01), self.accel_max[i], dt)
                step = self.accel_max[i] * dt
                prev = self.ang_vel_target[i]
                self.ang_vel_target[i] = min(max(desired, prev - step), prev + step)
        else:
            self.att_target = q_desired
            self.ang_vel_target = [0.0, 0.0, 0.0]
        # attitude_controller_run_quat: angle P on the error plus the target's rate, rotated into the body
        err = _rotvec(qmul(qinv(q), self.att_target))
        ff = _rotate(qmul(qinv(q), self.att_target), tuple(self.ang_vel_target))
        self.ang_vel_body = [sqrt_controller(err[i], self.ang_p[i], self.ctrl_accel[i], dt) + ff[i] for i in range(3)]
