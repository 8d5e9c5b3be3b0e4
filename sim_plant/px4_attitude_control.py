"""PX4 v1.16's multicopter attitude and rate control, in the structure of its source, on ycable's airframe.

What a simulated PX4 (:class:`~sim_plant.px4_vehicle.Px4Vehicle`) does with an attitude setpoint,
so that an offboard controller meets PX4's response (docs/px4.md) and not a flattering one. One
``update`` per 4 ms tick (``loop_rate_hz``: SIH's lockstep rate in SITL), in PX4's order:

1. Gyro filtering (``VehicleAngularVelocity``): the rate through a 2nd-order Butterworth at
   IMU_GYRO_CUTOFF (``LowPassFilter2p``, bilinear with pre-warping); the angular acceleration is
   the raw rate's difference through a 1st-order low-pass at IMU_DGYRO_CUTOFF (``AlphaFilter``).
2. Rate control (``RateControl::update``): torque = K P e + I - K D alpha + FF rate_sp (D on the
   measured angular acceleration, not on the error); the integrator takes K I e dt, reduced for
   large errors (i_factor, 400 deg/s), clamped to MC_*R_INT_LIM, frozen in the direction the
   allocator reported saturated. It uses the rate setpoint of the previous tick: in PX4
   mc_rate_control runs on the gyro sample, before EKF2 and mc_att_control produce this sample's
   attitude and rate setpoint. The yaw torque goes through a 1st-order low-pass at MC_YAW_TQ_CUTOFF.
3. Control allocation (``ControlAllocationSequentialDesaturation``, MC_AIRMODE 0): motor thrusts
   u = mix (roll, pitch, thrust) with PX4's normalized quad-X mix, then desaturated as PX4 does
   (thrust only reduced, then roll, then pitch), yaw mixed last with its own desaturation, outputs
   clipped to [0, 1]; the torque left unallocated sets the saturation flags of step 2.
4. Motors: a first-order lag on u so that, with the plant's own rotor lag, the total is SIH_T_TAU
   (the sum of the two time constants; the plant's rotors have 20 ms, SIH's 50 ms), then the
   plant's command sqrt(u): our rotors' thrust goes with speed squared, SIH's and PX4's normalized
   thrust are linear in u (a vehicle with its thrust curve THR_MDL_FAC fitted).
5. Attitude control (``AttitudeControl::update``): the setpoint, after ``setpoint_delay_s`` in a
   FIFO (the receipt-to-controller delay real PX4 shows beyond this loop), quaternion error with
   reduced-priority yaw (MC_YAW_WEIGHT; MC_YAW_P divided by it), rate setpoint = P * 2 imag(q_e),
   limited to MC_*RATE_MAX; used by step 2 on the next tick.

The airframe mapping: PX4's rate controller outputs normalized torque, which on SIH (1 kg, I_xx
0.025 kg m^2, 5 N per rotor on 0.2 m arms) gives a definite angular acceleration per unit. ycable's
vehicle (configs/vehicle.toml) has other inertia and authority, so each axis's normalized torque
is scaled by (SIH's angular acceleration per unit) / (ours per unit) before the mixer: the stock
gains then produce on our airframe the angular accelerations they produce on SIH, i.e. the vehicle
is "tuned like SIH". Beyond the linear range ours saturates where its own motors do.

Pure: no I/O, no clock. Non-finite inputs leave the outputs as they were and return False.
"""

from __future__ import annotations

import math

import numpy as np

from ground.airframe import allocation_matrix
from ground.autopilot_attitude import Px4AttitudeParams
from ground.config import VehicleParams
from sim_plant.motor_output import MotorOutput

I_FACTOR_RATE_RAD_S = math.radians(400.0)  # RateControl::updateIntegral
MINIMUM_YAW_MARGIN = 0.15  # ControlAllocationSequentialDesaturation.hpp
DESATURATION_MIN_EFFECTIVENESS = 0.2  # computeDesaturationGain skips weaker actuators

Quat = tuple[float, float, float, float]


# --- quaternions (w, x, y, z), body to NED, as PX4's matrix::Quatf -------------------------------------
def qmul(a: Quat, b: Quat) -> Quat:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def qinv(q: Quat) -> Quat:
    """Inverse of a unit quaternion (its conjugate)."""
    return (q[0], -q[1], -q[2], -q[3])


def dcm_z(q: Quat) -> tuple[float, float, float]:
    """The body z axis in NED: the third column of the rotation matrix of ``q``."""
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def quat_between(src: tuple[float, float, float], dst: tuple[float, float, float]) -> Quat:
    """The shortest rotation taking ``src`` to ``dst`` (matrix::Quaternion(src, dst), its 180 deg corner case too)."""
    cx, cy, cz = src[1] * dst[2] - src[2] * dst[1], src[2] * dst[0] - src[0] * dst[2], src[0] * dst[1] - src[1] * dst[0]
    dot = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and dot < 0:
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            axis = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            axis = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cx = src[1] * axis[2] - src[2] * axis[1]
        cy = src[2] * axis[0] - src[0] * axis[2]
        cz = src[0] * axis[1] - src[1] * axis[0]
        w = 0.0
    else:
        w = dot + math.sqrt((src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2))
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


def canonical(q: Quat) -> Quat:
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


# --- mixing ---------------------------------------------------------------------------------------------
def sih_effectiveness(p: Px4AttitudeParams) -> np.ndarray:
    """SIH's [roll, pitch, yaw] moments [N m] per unit motor output (sih.cpp, quad-X, PX4 motor order)."""
    r, q = p.sih_l_roll * p.sih_t_max, p.sih_l_pitch * p.sih_t_max
    return np.array([[-r, r, r, -r], [q, -q, q, -q], [p.sih_q_max, p.sih_q_max, -p.sih_q_max, -p.sih_q_max]])


def normalized_mix(moments: np.ndarray) -> np.ndarray:
    """PX4's normalized mix (4 motors x [roll, pitch, yaw, thrust_z]) of a quad whose moments per output are given.

    The pseudo-inverse of the effectiveness (thrust_z = -sum of outputs), its columns scaled as
    ``ControlAllocationPseudoInverse::updateControlAllocationMatrixScale`` does with roll/pitch/yaw
    normalization: roll and pitch by sqrt(|column|^2 / (n / 2)) (the larger of the two for both),
    yaw by the column's maximum, thrust by its mean magnitude. For a symmetric quad-X: roll and pitch
    entries +-1/sqrt(2), yaw +-1, thrust_z -1.
    """
    eff = np.vstack([moments, -np.ones(4)])
    mix = np.linalg.pinv(eff)
    n_r = int(np.sum(np.abs(mix[:, 0]) > 1e-3))
    n_p = int(np.sum(np.abs(mix[:, 1]) > 1e-3))
    s_r = math.sqrt(float(mix[:, 0] @ mix[:, 0]) / (n_r / 2.0))
    s_p = math.sqrt(float(mix[:, 1] @ mix[:, 1]) / (n_p / 2.0))
    s_rp = max(s_r, s_p)
    mix[:, 0] /= s_rp
    mix[:, 1] /= s_rp
    mix[:, 2] /= float(mix[:, 2].max())
    mix[:, 3] /= float(np.mean(np.abs(mix[:, 3])))
    mix[np.abs(mix) < 1e-3] = 0.0
    return mix


def torque_scale(p: Px4AttitudeParams, vehicle: VehicleParams) -> tuple[float, float, float]:
    """Per axis: SIH's angular acceleration per unit normalized torque over ycable's airframe's.

    Both through the same normalized mix; ours from ``ground.airframe.allocation_matrix`` with
    each motor's output u meaning u times its maximum thrust.
    """
    sih = sih_effectiveness(p)
    mix = normalized_mix(sih)
    ours = allocation_matrix(vehicle.rotor)[1:4] * vehicle.rotor.max_rotor_thrust_n
    i_sih = (p.sih_ixx, p.sih_iyy, p.sih_izz)
    out = []
    for axis in range(3):
        a_sih = float(sih[axis] @ mix[:, axis]) / i_sih[axis]
        a_ours = float(ours[axis] @ mix[:, axis]) / vehicle.inertia_kg_m2[axis]
        out.append(a_sih / a_ours)
    return out[0], out[1], out[2]


class Px4AttitudeControl:
    """One vehicle's PX4 attitude + rate loop, control allocation and motor lag (module docstring)."""

    def __init__(self, params: Px4AttitudeParams, vehicle: VehicleParams) -> None:
        p = params
        self.params = p
        self.dt_s = 1.0 / p.loop_rate_hz
        dt = self.dt_s
        # attitude control (AttitudeControl::setProportionalGain, setRateLimit)
        self.yaw_w = min(max(p.mc_yaw_weight, 0.0), 1.0)
        yaw_p = p.mc_yaw_p / self.yaw_w if self.yaw_w > 1e-4 else p.mc_yaw_p
        self.att_p = (p.mc_roll_p, p.mc_pitch_p, yaw_p)
        self.rate_max = tuple(math.radians(v) for v in (p.mc_rollrate_max, p.mc_pitchrate_max, p.mc_yawrate_max))
        # rate control (MulticopterRateControl::parameters_updated: K times the parallel gains)
        self.kp = (
            p.mc_rollrate_k * p.mc_rollrate_p,
            p.mc_pitchrate_k * p.mc_pitchrate_p,
            p.mc_yawrate_k * p.mc_yawrate_p,
        )
        self.ki = (
            p.mc_rollrate_k * p.mc_rollrate_i,
            p.mc_pitchrate_k * p.mc_pitchrate_i,
            p.mc_yawrate_k * p.mc_yawrate_i,
        )
        self.kd = (
            p.mc_rollrate_k * p.mc_rollrate_d,
            p.mc_pitchrate_k * p.mc_pitchrate_d,
            p.mc_yawrate_k * p.mc_yawrate_d,
        )
        self.kff = (p.mc_rollrate_ff, p.mc_pitchrate_ff, p.mc_yawrate_ff)
        self.int_lim = (p.mc_rr_int_lim, p.mc_pr_int_lim, p.mc_yr_int_lim)
        # gyro filters: LowPassFilter2p (IMU_GYRO_CUTOFF), AlphaFilter (IMU_DGYRO_CUTOFF, MC_YAW_TQ_CUTOFF)
        ohm = math.tan(math.pi * p.imu_gyro_cutoff * dt)
        c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
        self.lp_b0 = ohm * ohm / c
        self.lp_a1 = 2.0 * (ohm * ohm - 1.0) / c
        self.lp_a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
        self.dgyro_alpha = dt / (dt + 1.0 / (2.0 * math.pi * p.imu_dgyro_cutoff))
        self.yaw_tq_alpha = dt / (dt + 1.0 / (2.0 * math.pi * p.mc_yaw_tq_cutoff))
        # allocation: PX4's normalized mix, our torque scale, our motors
        self.mix = normalized_mix(sih_effectiveness(p))
        self.mix_list = self.mix.tolist()
        self.eff = np.linalg.pinv(self.mix)  # allocated [roll, pitch, yaw, thrust_z] of a motor vector
        self.scale = torque_scale(p, vehicle)
        self.motors = MotorOutput(vehicle, p.sih_t_tau, dt)
        # setpoint FIFO: setpoint_delay_s worth of ticks (0: this tick's setpoint)
        self.delay_ticks = int(round(p.setpoint_delay_s * p.loop_rate_hz))
        self.output_delay_ticks = int(round(p.output_delay_s * p.loop_rate_hz))
        self.u = np.zeros(4)  # allocator outputs [0, 1]
        self.reset((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 0.0)

    def reset(self, omega_b: tuple[float, float, float], q: Quat, thrust: float) -> None:
        """At arming: integrators zero, filters at the current rate, setpoint = ``q``, motors at ``thrust``."""
        self.rate_int = [0.0, 0.0, 0.0]
        self.sat_pos = [False, False, False]
        self.sat_neg = [False, False, False]
        self.lp_d1 = [w / (1.0 + self.lp_a1 + self.lp_a2) for w in omega_b]  # LowPassFilter2p::reset
        self.lp_d2 = list(self.lp_d1)
        self.rate_f = list(omega_b)
        self.omega_prev = list(omega_b)
        self.accel_f = [0.0, 0.0, 0.0]
        self.yaw_tq = 0.0
        self.rates_sp = [0.0, 0.0, 0.0]
        self.thrust_cmd = thrust
        self.torque = [0.0, 0.0, 0.0]
        self.fifo: list[tuple[Quat, float]] = [(q, thrust)] * (self.delay_ticks + 1)
        self.u[:] = thrust
        self.motors.reset(thrust)
        self.out_fifo = [self.u.copy() for _ in range(self.output_delay_ticks)]

    # --- one tick ---------------------------------------------------------------------------------------
    def update(self, q: Quat, omega_b: tuple[float, float, float], q_sp: Quat, thrust_sp: float,
               delayed: bool = True) -> bool:  # fmt: skip
        """One 4 ms tick: measured attitude ``q`` and body rates, setpoint ``q_sp`` and thrust 0..1.

        ``delayed``: the setpoint came over MAVLink and waits ``setpoint_delay_s`` (offboard); False
        for a setpoint PX4 makes itself (the hold's position loop). Either way it enters the FIFO,
        so a switch between the two never replays stale setpoints. ``u_motor`` holds the result.
        """
        vals = (*q, *omega_b, *q_sp, thrust_sp)
        if not all(math.isfinite(v) for v in vals):
            return False
        n_sp = math.sqrt(sum(v * v for v in q_sp))
        if n_sp < 1e-6:
            return False
        q_sp = (q_sp[0] / n_sp, q_sp[1] / n_sp, q_sp[2] / n_sp, q_sp[3] / n_sp)
        thrust_sp = min(max(thrust_sp, 0.0), 1.0)
        self._filter_gyro(omega_b)
        torque = self._rate_control()
        self._allocate(torque, self.thrust_cmd)
        self.out_fifo.append(self.u.copy())
        u_out = self.out_fifo.pop(0)
        self.motors.step(u_out)
        self.fifo.append((q_sp, thrust_sp))
        del self.fifo[0]
        sp = self.fifo[0] if delayed else self.fifo[-1]
        self.rates_sp = self.attitude_control(q, sp[0])
        self.thrust_cmd = sp[1]  # travels with the rate setpoint (vehicle_rates_setpoint.thrust_body)
        return True

    @property
    def u_motor(self) -> np.ndarray:
        """After the motor lag: the thrust fractions the plant is asked for."""
        return self.motors.u_motor

    def plant_commands(self, out: np.ndarray) -> None:
        """The plant's normalized rotor-speed commands (:meth:`MotorOutput.plant_commands`)."""
        self.motors.plant_commands(out)

    # --- the stages -----------------------------------------------------------------------------------
    def _filter_gyro(self, omega_b: tuple[float, float, float]) -> None:
        inv_dt = 1.0 / self.dt_s
        b0, a1, a2 = self.lp_b0, self.lp_a1, self.lp_a2
        for i in range(3):
            w = omega_b[i]
            d0 = w - self.lp_d1[i] * a1 - self.lp_d2[i] * a2
            self.rate_f[i] = b0 * d0 + 2.0 * b0 * self.lp_d1[i] + b0 * self.lp_d2[i]
            self.lp_d2[i] = self.lp_d1[i]
            self.lp_d1[i] = d0
            acc = (w - self.omega_prev[i]) * inv_dt
            self.accel_f[i] += self.dgyro_alpha * (acc - self.accel_f[i])
            self.omega_prev[i] = w

    def _rate_control(self) -> list[float]:
        torque = [0.0, 0.0, 0.0]
        for i in range(3):
            e = self.rates_sp[i] - self.rate_f[i]
            torque[i] = (
                self.kp[i] * e + self.rate_int[i] - self.kd[i] * self.accel_f[i] + self.kff[i] * self.rates_sp[i]
            )
            if self.sat_pos[i]:
                e = min(e, 0.0)
            if self.sat_neg[i]:
                e = max(e, 0.0)
            f = e / I_FACTOR_RATE_RAD_S
            f = max(0.0, 1.0 - f * f)
            r = self.rate_int[i] + f * self.ki[i] * e * self.dt_s
            if math.isfinite(r):
                self.rate_int[i] = min(max(r, -self.int_lim[i]), self.int_lim[i])
        self.yaw_tq += self.yaw_tq_alpha * (torque[2] - self.yaw_tq)
        torque[2] = self.yaw_tq
        self.torque = torque
        return torque

    def _allocate(self, torque: list[float], thrust: float) -> None:
        """MC_AIRMODE 0 sequential desaturation on our scaled torque; saturation flags for the integrator."""
        c = [torque[0] * self.scale[0], torque[1] * self.scale[1], torque[2] * self.scale[2], -thrust]
        m = self.mix_list
        sp = [m[i][0] * c[0] + m[i][1] * c[1] + m[i][3] * c[3] for i in range(4)]
        col = [[m[i][k] for i in range(4)] for k in range(4)]
        _desaturate(sp, col[3], 1.0, increase_only=True)
        _desaturate(sp, col[0], 1.0)
        _desaturate(sp, col[1], 1.0)
        for i in range(4):
            sp[i] += m[i][2] * c[2]
        _desaturate(sp, col[2], 1.0 + MINIMUM_YAW_MARGIN)
        _desaturate(sp, col[3], 1.0, increase_only=True)
        for i in range(4):
            self.u[i] = min(max(sp[i], 0.0), 1.0)
        allocated = self.eff @ self.u
        for k in range(3):
            un = c[k] - float(allocated[k])
            self.sat_pos[k] = un > 1e-6
            self.sat_neg[k] = un < -1e-6

    def attitude_control(self, q: Quat, qd: Quat) -> list[float]:
        """AttitudeControl::update: the body-rate setpoint [rad/s] taking ``q`` to ``qd`` (no yaw-rate feed-forward)."""
        e_z, e_z_d = dcm_z(q), dcm_z(qd)
        qd_red = quat_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = qd
        else:
            qd_red = qmul(qd_red, q)
        dyaw = canonical(qmul(qinv(qd_red), qd))
        w = min(max(dyaw[0], -1.0), 1.0)
        z = min(max(dyaw[3], -1.0), 1.0)
        qd = qmul(qd_red, (math.cos(self.yaw_w * math.acos(w)), 0.0, 0.0, math.sin(self.yaw_w * math.asin(z))))
        qe = canonical(qmul(qinv(q), qd))
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            r = 2.0 * qe[i + 1] * self.att_p[i]
            out[i] = min(max(r, -self.rate_max[i]), self.rate_max[i])
        return out


def _desaturate(sp: list[float], vec: list[float], u_max: float, increase_only: bool = False) -> None:
    """ControlAllocationSequentialDesaturation::desaturateActuators on outputs in [0, u_max]."""
    gain = _desaturation_gain(sp, vec, u_max)
    if increase_only and gain < 0.0:
        return
    for i in range(4):
        sp[i] += gain * vec[i]
    gain = 0.5 * _desaturation_gain(sp, vec, u_max)
    for i in range(4):
        sp[i] += gain * vec[i]


def _desaturation_gain(sp: list[float], vec: list[float], u_max: float) -> float:
    k_min = k_max = 0.0
    for i in range(4):
        if abs(vec[i]) < DESATURATION_MIN_EFFECTIVENESS:
            continue
        if sp[i] < 0.0:
            k = -sp[i] / vec[i]
            k_min, k_max = min(k_min, k), max(k_max, k)
        if sp[i] > u_max:
            k = (u_max - sp[i]) / vec[i]
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max
