"""The autopilot's own loops of a simulated vehicle: the attitude loop under offboard setpoints and the hold.

A simulated PX4 or ArduCopter (:mod:`sim_plant.px4_vehicle`) decides *what* to fly (its commander);
this decides *how*: per attitude tick it reads the plant's state (perfect, like an EKF on motion
capture) and returns the four motor commands.

* ``fly_attitude(euler_d, thrust_n)``: follow an attitude setpoint (roll and pitch limited to the
  tilt limit) at a collective thrust through the autopilot's own attitude controller:
  ``autopilot="px4"`` PX4 v1.16's attitude + rate control, allocation and motor lag
  (:class:`~sim_plant.px4_attitude_control.Px4AttitudeControl`, stock gains, the receipt delay
  real PX4 shows); ``"ardupilot"`` ArduCopter's input shaping, angle P and rate PID
  (:class:`~sim_plant.ardupilot_attitude_control.ArduCopterAttitudeControl`); ``"legacy"`` the
  project's own attitude loop :func:`flightstack.laws.attitude_step` (command filter, PD + UDE,
  mixer) exactly as ``FlightStack`` calls it, which is much faster than PX4 (docs/px4.md) and kept
  only to compare. The position UDE keeps estimating meanwhile (from the acceleration the thrust
  and the attitude imply), so a failsafe hold starts already compensating the cable pull.
* ``hold()``: hold the position and yaw captured by ``capture_hold`` with the paper's
  single-vehicle law and a constant reference (``tracking_term`` + ``robust_input`` (PD + UDE) +
  ``command_conversion``), then the project's own attitude loop, started afresh at the switch (the
  autopilot's attitude structure with Table 3's position gains was too close to its margins).

Constants come from the flight stack's configs (:func:`flightstack.loop_gains.loop_gains`) and
``configs/autopilot_attitude.toml``. A non-finite state leaves the motors as they were.
"""

from __future__ import annotations

import math

import numpy as np

from flightstack import laws
from flightstack.loop_gains import Airframe, loop_gains
from ground.autopilot_attitude import (
    ArduCopterAttitudeParams,
    Px4AttitudeParams,
    load_ardupilot_attitude,
    load_px4_attitude,
)
from ground.config import Gains, VehicleParams
from ground.kinematics import quat_from_euler
from sim_plant.ardupilot_attitude_control import ArduCopterAttitudeControl
from sim_plant.plant import Plant
from sim_plant.px4_attitude_control import Px4AttitudeControl

AUTOPILOTS = ("px4", "ardupilot", "legacy")


class OnboardController:
    """Vehicle ``index`` of ``plant``: its attitude loop and position hold (module docstring)."""

    def __init__(
        self,
        plant: Plant,
        index: int,
        vehicle_params: VehicleParams,
        gains: Gains,
        autopilot: str = "px4",
        attitude_params: Px4AttitudeParams | ArduCopterAttitudeParams | None = None,
    ) -> None:
        if autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
        self.plant = plant
        self.index = index
        self.autopilot = autopilot
        self.dt_s = 1.0 / gains.attitude_hz
        self.att: Px4AttitudeControl | ArduCopterAttitudeControl | None = None
        if autopilot == "px4":
            p4 = attitude_params if isinstance(attitude_params, Px4AttitudeParams) else load_px4_attitude()
            if abs(p4.loop_rate_hz - gains.attitude_hz) > 1e-9:
                raise ValueError(f"PX4 loop_rate_hz {p4.loop_rate_hz:g} must equal the vehicle tick "
                                 f"(gains attitude_hz {gains.attitude_hz:g})")  # fmt: skip
            self.att = Px4AttitudeControl(p4, vehicle_params)
        elif autopilot == "ardupilot":
            pa = attitude_params if isinstance(attitude_params, ArduCopterAttitudeParams) else load_ardupilot_attitude()
            self.att = ArduCopterAttitudeControl(pa, vehicle_params, gains.attitude_hz)
        af = Airframe.of(vehicle_params)
        self.mass, self.g, self.inertia, self.alloc_inv = af.mass_kg, af.gravity_m_s2, af.inertia, af.alloc_inv
        self.rotor_thrust_max, self.ideal = af.rotor_thrust_max_n, af.ideal
        self.max_thrust_n = vehicle_params.max_thrust_n
        lg = loop_gains(gains, vehicle_params, self.dt_s)
        self.kp_xi, self.kd_xi, self.kp_eta, self.kd_eta = lg.kp_xi, lg.kd_xi, lg.kp_eta, lg.kd_eta
        self.t_xi, self.t_eta = lg.t_xi, lg.t_eta
        self.thrust_min_n, self.thrust_max_n, self.max_tilt = lg.thrust_min_n, lg.thrust_max_n, lg.max_tilt_rad
        self.filt_w2, self.filt_2zw, self.filt_ad, self.filt_bd = lg.filt_w2, lg.filt_2zw, lg.filt_ad, lg.filt_bd
        # state: the measurement, the hold target, the UDE and command-filter memories, the outputs
        self.pos_ned_m = np.zeros(3)
        self.vel_ned_m_s = np.zeros(3)
        self.euler_rad = np.zeros(3)
        self.omega_b_rad_s = np.zeros(3)
        self.xi = np.zeros(4)
        self.xi_dot = np.zeros(4)
        self.eta = np.zeros(2)
        self.eta_dot = np.zeros(2)
        self.euler_dot = np.zeros(3)
        self.hold_xi = np.zeros(4)
        self.hold_xi_dot = np.zeros(4)  # a hold that moves (ArduCopter's LOITER sinking without a pilot)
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
        self.measured = self.measure()

    def measure(self) -> bool:
        """Read the plant (perfect state, like PX4's EKF on mocap); False if not finite."""
        self.plant.read_vehicle(self.index, self.pos_ned_m, self.vel_ned_m_s, self.euler_rad, self.omega_b_rad_s)
        self.measured = bool(
            laws.ingest(
                self.pos_ned_m, self.vel_ned_m_s, self.euler_rad, self.omega_b_rad_s,
                self.xi, self.xi_dot, self.eta, self.eta_dot, self.euler_dot,
            )
        )  # fmt: skip
        return self.measured

    def capture_hold(self) -> None:
        """Hold the current position and yaw (PX4 AUTO.LOITER: hold where the switch happened); the hold's
        attitude loop starts from the current attitude (it did not run while the autopilot's flew)."""
        self.hold_xi[:] = self.xi
        self.hold_xi_dot[:] = 0.0
        self.cmd_filter[:, 0] = self.eta
        self.cmd_filter[:, 1] = 0.0
        self.ude_eta_rate0[:] = self.eta_dot
        self.ude_eta_int[:] = 0.0
        self.f_hat_eta[:] = 0.0

    def reset(self) -> None:
        """At arming: the attitude loop from the current attitude, the position UDE from zero."""
        self.cmd_filter[:, 0] = self.eta
        self.cmd_filter[:, 1] = 0.0
        self.ude_eta_rate0[:] = self.eta_dot
        self.ude_eta_int[:] = 0.0
        self.f_hat_eta[:] = 0.0
        self.ude_xi_rate0[:] = self.xi_dot
        self.ude_xi_int[:] = 0.0
        self.f_hat_xi[:] = 0.0
        if self.att is not None:
            q = quat_from_euler(*map(float, self.euler_rad))
            hover = self.mass * self.g / self.max_thrust_n
            self.att.reset((float(self.omega_b_rad_s[0]), float(self.omega_b_rad_s[1]), float(self.omega_b_rad_s[2])),
                           q, hover)  # fmt: skip

    def fly_attitude(self, euler_d: np.ndarray, thrust_n: float) -> bool:
        """Follow (roll, pitch, yaw) setpoint ``euler_d`` at collective ``thrust_n``; False if the mixer refused."""
        phi_d = min(max(float(euler_d[0]), -self.max_tilt), self.max_tilt)
        theta_d = min(max(float(euler_d[1]), -self.max_tilt), self.max_tilt)
        e_psi = laws.wrap_pi(float(euler_d[2]) - self.xi[0])
        u_psi = self.kp_xi[0] * e_psi - self.kd_xi[0] * self.xi_dot[0]
        self.conv[0] = thrust_n
        self.conv[1], self.conv[2] = phi_d, theta_d
        self._track_disturbance(thrust_n, u_psi)
        if self.att is not None:
            return self._autopilot_attitude(phi_d, theta_d, float(euler_d[2]), thrust_n, delayed=True)
        return self._attitude(u_psi)

    def hold(self) -> bool:
        """Hold ``hold_xi`` (moving at ``hold_xi_dot``) with the single-vehicle law; False if the mixer refused."""
        laws.tracking_term(
            self._zero4, self.hold_xi, self.hold_xi_dot, self.xi, self.xi_dot, self.kp_xi, self.kd_xi, self.u_t
        )
        laws.robust_input(
            True, self.xi_dot, self.ude_xi_rate0, self.ude_xi_int, self.t_xi, self.dt_s,
            self.u_t, self._zero4, self.f_hat_xi, self.u_xi,
        )  # fmt: skip
        laws.command_conversion(
            self.u_xi, self.euler_rad, self.mass, self.g, self.thrust_min_n, self.thrust_max_n, self.max_tilt,
            self.conv,
        )  # fmt: skip
        # the hold's attitude is the project's own loop (as PX4's hold is its own position controller, not
        # modelled): the paper's Table 3 gains above keep 7 deg of phase margin in z on PX4's slower attitude
        # loop, and a hold flown through it let the pair drift apart now and then (tests/test_offboard_failsafe)
        return self._attitude(float(self.u_xi[0]))

    def _autopilot_attitude(self, phi_d: float, theta_d: float, psi_d: float, thrust_n: float, delayed: bool) -> bool:
        """Fly the attitude setpoint through the autopilot's controller; the motors from its outputs."""
        assert self.att is not None
        q = quat_from_euler(float(self.euler_rad[0]), float(self.euler_rad[1]), float(self.euler_rad[2]))
        w = (float(self.omega_b_rad_s[0]), float(self.omega_b_rad_s[1]), float(self.omega_b_rad_s[2]))
        if not self.att.update(q, w, quat_from_euler(phi_d, theta_d, psi_d), thrust_n / self.max_thrust_n, delayed):
            return False
        self.att.plant_commands(self.motors)
        return True

    def _attitude(self, u_psi: float) -> bool:
        self._eta_d[:] = self.conv[1:]
        return not (
            laws.attitude_step(
                self.cmd_filter, self._eta_d, self.filt_ad, self.filt_bd, self.filt_w2, self.filt_2zw,
                self.eta, self.eta_dot, self.kp_eta, self.kd_eta,
                True, self.ude_eta_rate0, self.ude_eta_int, self.t_eta, self.dt_s,
                float(self.conv[0]), float(u_psi), self.inertia, self.alloc_inv, self.rotor_thrust_max, self.ideal,
                self.eta_ref, self.u_t_eta, self.f_hat_eta, self.u_eta, self.wrench, self.motors,
            )
            & laws.MIX_REFUSED
        )  # fmt: skip

    def _track_disturbance(self, thrust_n: float, u_psi: float) -> None:
        """Keep the position UDE running under attitude setpoints, so a hold starts with f_hat (the cable pull).

        The acceleration the thrust and the measured attitude imply is ``command_conversion``
        inverted (the same linearised (55)-(58)); integrating it plus f_hat makes (54) filter
        xi'' - u_applied, exactly as in the hold, so the estimate is continuous across the switch (PX4
        likewise keeps its velocity integrator and hover-thrust estimate across mode changes).
        """
        laws.ude_estimate(self.xi_dot, self.ude_xi_rate0, self.ude_xi_int, self.t_xi, self.f_hat_xi)
        phi, theta, psi = float(self.euler_rad[0]), float(self.euler_rad[1]), float(self.euler_rad[2])
        a_fwd = -theta * thrust_n * math.cos(phi) / self.mass  # along the yaw heading
        a_lat = -phi * thrust_n / self.mass
        sp, cp = math.sin(psi), math.cos(psi)
        self.u_t[0] = u_psi
        self.u_t[1] = a_fwd * cp + a_lat * sp
        self.u_t[2] = a_fwd * sp - a_lat * cp
        self.u_t[3] = self.g - thrust_n * math.cos(phi) * math.cos(theta) / self.mass
        for k in range(4):
            self.ude_xi_int[k] += (self.u_t[k] + self.f_hat_xi[k]) * self.dt_s
