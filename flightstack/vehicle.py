"""One vehicle's flight stack: a fixed-rate scheduler around the laws of :mod:`flightstack.laws`.

``FlightStack.step(meas)`` is called at the attitude-loop rate and returns normalized motor
commands; every ``attitude_hz / position_hz``-th call also runs the position loop (guidance, UDE,
command conversion) and exchanges a packet with the peer. No sockets, files or clocks: the
in-process harness, the SITL process and the offboard process all drive this same class.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from flightstack import laws
from flightstack.autopilot_response import AutopilotResponse
from flightstack.loop_gains import Airframe, loop_gains, zoh
from flightstack.peer import PeerLink
from flightstack.trajectory import Trajectory
from ground.config import Gains, VehicleParams
from ground.peer_packet import PeerPacket
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CH_Z

log = logging.getLogger(__name__)


@dataclass
class Measurements:
    """State estimate handed to the flight stack each attitude tick (reused, never reallocated)."""

    t_s: float = 0.0
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel_ned_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    euler_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))  # phi, theta, psi (ZYX)
    omega_b_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class LimitCounts:
    """How many ticks each limit changed what the law asked for: the thrust and tilt limits of (55)-(58)
    (position ticks) and the mixer's reductions (attitude ticks). A run that leans on its limits is not
    the law the paper analyses; these counts say how much (reported in every run's summary)."""

    thrust: int = 0
    tilt: int = 0
    collective: int = 0
    roll_pitch: int = 0
    yaw: int = 0

    def count_conversion(self, flags: int) -> None:
        self.thrust += flags & laws.CONV_THRUST_LIMITED != 0
        self.tilt += flags & laws.CONV_TILT_LIMITED != 0

    def count_mix(self, flags: int) -> None:
        self.collective += flags & laws.MIX_COLLECTIVE_REDUCED != 0
        self.roll_pitch += flags & laws.MIX_ROLL_PITCH_REDUCED != 0
        self.yaw += flags & laws.MIX_YAW_REDUCED != 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def add(self, other: LimitCounts) -> LimitCounts:
        """The sum of two vehicles' counts."""
        return LimitCounts(**{k: v + getattr(other, k) for k, v in asdict(self).items()})


class FlightStack:
    """Controller of vehicle 1 (global reference, source of L_d) or vehicle 2 (guidance law)."""

    def __init__(
        self,
        vehicle_id: int,
        vehicle: VehicleParams,
        gains: Gains,
        peer: PeerLink,
        trajectory: Trajectory | None = None,
        ude_enabled: bool = True,
    ) -> None:
        if vehicle_id not in (1, 2):
            raise ValueError(f"vehicle_id must be 1 or 2, got {vehicle_id}")
        if vehicle_id == 1 and trajectory is None:
            raise ValueError("vehicle 1 needs the global reference trajectory")
        if vehicle_id == 2 and trajectory is not None:
            raise ValueError("vehicle 2 never sees the global reference (Figure 4)")
        self.vehicle_id = vehicle_id
        self.vehicle = vehicle
        self.peer = peer
        self.trajectory = trajectory
        self.ude_enabled = ude_enabled
        self.ratio = int(round(gains.attitude_hz / gains.position_hz))
        self.rates_hz = (gains.attitude_hz, gains.position_hz)  # fixed for the stack's life (apply_gains)
        self.dt_att_s = 1.0 / gains.attitude_hz
        self.dt_pos_s = 1.0 / gains.position_hz
        af = Airframe.of(vehicle)
        self.mass, self.g, self.inertia, self.alloc_inv = af.mass_kg, af.gravity_m_s2, af.inertia, af.alloc_inv
        self.rotor_thrust_max, self.ideal = af.rotor_thrust_max_n, af.ideal
        self.apply_gains(gains)

        # --- state (all of it) ---
        self.tick = 0
        self.ude_xi_int = np.zeros(4)
        self.ude_xi_rate0 = np.zeros(4)
        self.ude_eta_int = np.zeros(2)
        self.ude_eta_rate0 = np.zeros(2)
        self.cmd_filter = np.zeros((2, 2))
        self.lso = np.zeros(2)  # psi_1 estimate, psi_1' estimate (38)
        self.lso_ready = False
        self.hold_xi = np.zeros(4)
        self.holding = False
        self.peer_missing = 0
        self.nan_rejects = 0
        self.limits = LimitCounts()
        self.conv_flags = 0  # the last position tick's command_conversion flags (laws.CONV_*)
        self.ude_xi_mask = np.ones(4)  # 0 for a channel whose loop the autopilot closes (no UDE there)
        self._ude_masked = False
        self.response: AutopilotResponse | None = None  # the lag-aware UDE's autopilot model (offboard path)
        self._delivered = np.zeros(4)
        # --- per-tick values, kept for telemetry ---
        self.xi = np.zeros(4)
        self.xi_dot = np.zeros(4)
        self._vel_ned = self.xi_dot[1:]  # x', y', z': a view, the velocity the response's drag term reads
        self.euler_dot = np.zeros(3)
        self.xi_d = np.zeros(4)
        self.xi_d_dot = np.zeros(4)
        self.u_d = np.zeros(4)
        self.offset = np.zeros((3, 4))
        self.u_t = np.zeros(4)
        self.u_c = np.zeros(4)
        self.f_hat_xi = np.zeros(4)
        self.u_xi = np.zeros(4)
        self.conv = np.zeros(3)  # F, phi_d, theta_d
        self.eta_ref = np.zeros((3, 2))  # filtered eta_d, eta_d', eta_d''
        self.u_t_eta = np.zeros(2)
        self.f_hat_eta = np.zeros(2)
        self.u_eta = np.zeros(2)
        self.wrench = np.zeros(4)
        self.motors = np.zeros(4)
        self.formation_size = np.zeros(3)
        self.packet = PeerPacket(vehicle_id=vehicle_id)
        self._eta = np.zeros(2)
        self._eta_dot = np.zeros(2)
        self._zero4 = np.zeros(4)

    # ------------------------------------------------------------------------------------------
    def apply_gains(self, gains: Gains) -> None:
        """Load gains (at construction, or live: UDE integrals are rescaled so f_hat does not jump)."""
        if (gains.attitude_hz, gains.position_hz) != self.rates_hz:  # the rates themselves: 1 / (1 / hz) is not hz
            raise ValueError("loop rates cannot change while the flight stack runs")
        self.gains = gains
        lg = loop_gains(gains, self.vehicle, self.dt_att_s)
        self.kp_xi, self.kd_xi, self.alpha, self.beta = lg.kp_xi, lg.kd_xi, lg.alpha, lg.beta
        self.kp_eta, self.kd_eta = lg.kp_eta, lg.kd_eta
        new_t_xi, new_t_eta = lg.t_xi, lg.t_eta
        if hasattr(self, "t_xi"):
            # bumpless: shift the integrals so that T f_hat = rate - rate0 - int continues from T_new f_hat
            self.ude_xi_int += (self.t_xi - new_t_xi) * self.f_hat_xi
            self.ude_eta_int += (self.t_eta - new_t_eta) * self.f_hat_eta
        self.t_xi = new_t_xi
        self.t_eta = new_t_eta
        self.thrust_min, self.thrust_max, self.max_tilt = lg.thrust_min_n, lg.thrust_max_n, lg.max_tilt_rad
        self.filt_w2, self.filt_2zw, self.filt_ad, self.filt_bd = lg.filt_w2, lg.filt_2zw, lg.filt_ad, lg.filt_bd
        l1, l2 = gains.observer_l1, gains.observer_l2
        self.lso_ad, self.lso_bd = zoh(
            np.array([[-l1, 1.0], [-l2, 0.0]]), np.array([[l1, 0.0], [l2, 1.0]]), self.dt_pos_s
        )

    def reset(self, meas: Measurements, keep_tick: bool = False) -> None:
        """Initialise all state from the first measurement and publish the tick -1 packet.

        ``keep_tick``: restart the estimators and filters mid-run (an offboard controller taking
        control) but keep the tick count, so the peer sees one unbroken packet sequence.
        """
        if not keep_tick:
            self.tick = 0
        if not self._read(meas):
            raise ValueError(f"vehicle {self.vehicle_id}: cannot start from a non-finite measurement")
        self.ude_xi_int[:] = 0.0
        self.ude_xi_rate0[:] = self.xi_dot
        self.ude_eta_int[:] = 0.0
        self.ude_eta_rate0[:] = self._eta_dot
        self.cmd_filter[:, 0] = self._eta
        self.cmd_filter[:, 1] = 0.0
        self.lso_ready = False
        self.holding = False
        self.hold_xi[:] = self.xi
        self.f_hat_xi[:] = 0.0
        self.f_hat_eta[:] = 0.0
        if self.response is not None:
            self.response.reset()  # the autopilot was holding: nothing of ours in flight
        self.conv[0] = self.mass * self.g
        self.conv[1:] = self._eta
        if self.vehicle_id == 1:
            assert self.trajectory is not None
            self.formation_size[:] = self.trajectory.sample(meas.t_s)[CH_L]
        self.u_t[:] = 0.0
        if not keep_tick:
            self._publish(-1, meas.t_s)

    def step(self, meas: Measurements) -> np.ndarray:
        """One attitude tick (and, every ``ratio`` ticks, a position tick); returns motor commands.

        A non-finite measurement is rejected: the state stays untouched and the last commands hold.
        """
        if not (math.isfinite(meas.t_s) and self._read(meas)):
            self.nan_rejects += 1
            log.error("vehicle %d: non-finite measurement rejected at t=%.3f s", self.vehicle_id, meas.t_s)
            self.tick += 1
            return self.motors
        if self.tick % self.ratio == 0:
            self._position_tick(self.tick // self.ratio, meas.t_s)
        self._attitude_tick()
        self.tick += 1
        return self.motors

    def log_row(self, out: np.ndarray) -> None:
        """One stack row of :mod:`ground.log_rows`: thrust command, the six UDE estimates, xi_d, L_d."""
        out[0] = self.conv[0]
        out[1:5] = self.f_hat_xi
        out[5:7] = self.f_hat_eta
        out[7:11] = self.xi_d  # vehicle 1: its global reference (psi = delta_d, x, y, z)
        out[11] = self.formation_size[0]

    def use_autopilot_response(self, response: AutopilotResponse) -> None:
        """Make the xi UDE lag-aware: compare the measured rate with what ``response`` says the autopilot
        delivered of the commands (:mod:`flightstack.autopilot_response`), for the offboard path."""
        self.response = response
        response.reset()

    def close_by_autopilot(self, channel: int) -> None:
        """No UDE on xi channel ``channel`` (0 psi .. 3 z): the autopilot closes that loop itself (e.g.
        ArduPilot's climb-rate thrust), so an estimate of what our command did not do would only wind up."""
        self.ude_xi_mask[channel] = 0.0
        self._ude_masked = True

    def position_step(self, meas: Measurements) -> bool:
        """One position tick without the attitude loop, for an autopilot that flies attitude itself.

        ``ycable offboard`` calls this at ``position_hz``: guidance, UDE and command conversion
        (55)-(58) leave the attitude setpoint in ``conv`` (F [N], phi_d, theta_d) and the yaw
        reference in ``xi_d[0]``. Returns False (state untouched) for a non-finite measurement.
        """
        if not (math.isfinite(meas.t_s) and self._read(meas)):
            self.nan_rejects += 1
            log.error("vehicle %d: non-finite measurement rejected at t=%.3f s", self.vehicle_id, meas.t_s)
            return False
        self._position_tick(self.tick, meas.t_s)
        self.tick += 1
        return True

    # ------------------------------------------------------------------------------------------
    def _read(self, meas: Measurements) -> bool:
        self._euler = meas.euler_rad
        return laws.ingest(
            meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad, meas.omega_b_rad_s,
            self.xi, self.xi_dot, self._eta, self._eta_dot, self.euler_dot,
        )  # fmt: skip

    def _position_tick(self, k: int, t_s: float) -> None:
        peer = self.peer.receive(k - 1)
        if peer is not None and not peer.is_valid():
            peer = None
        if peer is None:
            self.peer_missing += 1
        if self.vehicle_id == 1:
            self._leader_terms(t_s, peer)
        else:
            self._follower_terms(peer)
        laws.robust_input(
            self.ude_enabled, self.xi_dot, self.ude_xi_rate0, self.ude_xi_int, self.t_xi, self.dt_pos_s,
            self.u_t, self.u_c, self.f_hat_xi, self.u_xi,
        )  # fmt: skip
        if self._ude_masked:
            self.f_hat_xi *= self.ude_xi_mask
            np.subtract(self.u_t + self.u_c, self.f_hat_xi, out=self.u_xi)
        if self.response is not None and all(math.isfinite(v) for v in self.u_xi):
            # lag-aware UDE: integrate what the autopilot delivers of u (plus f_hat), not u itself:
            # robust_input added (u + f_hat) dt, so add (delivered - u) dt (in place: a tick allocates nothing)
            self.response.step(self.u_xi, self._vel_ned, self._delivered)
            self._delivered -= self.u_xi
            self._delivered *= self.dt_pos_s
            self.ude_xi_int += self._delivered
        self.conv_flags = laws.command_conversion(
            self.u_xi, self._euler, self.mass, self.g, self.thrust_min, self.thrust_max, self.max_tilt, self.conv
        )
        self.limits.count_conversion(self.conv_flags)
        self._publish(k, t_s)

    def _leader_terms(self, t_s: float, peer: PeerPacket | None) -> None:
        """Vehicle 1: global reference (29)-(31), tracking (42), cooperation (46)."""
        assert self.trajectory is not None
        ref = self.trajectory.sample(t_s)
        for col, ch in enumerate((CH_YAW, CH_X, CH_Y, CH_Z)):
            self.xi_d[col] = ref[ch, 0]
            self.xi_d_dot[col] = ref[ch, 1]
            self.u_d[col] = ref[ch, 2]
        self.formation_size[:] = ref[CH_L]
        L = ref[CH_L]
        yaw = ref[CH_YAW]
        laws.formation_offset(L[0], L[1], L[2], yaw[0], yaw[1], yaw[2], self.offset)
        laws.tracking_term(self.u_d, self.xi_d, self.xi_d_dot, self.xi, self.xi_dot, self.kp_xi, self.kd_xi, self.u_t)
        if peer is None:
            self.u_c[:] = 0.0
        else:
            laws.cooperative_term(
                peer.xi, peer.xi_dot, self.xi, self.xi_dot, self.offset, -1.0, self.alpha, self.beta, self.u_c
            )

    def _follower_terms(self, peer: PeerPacket | None) -> None:
        """Vehicle 2: LSO (38), guidance law (34)-(37), tracking (44), cooperation (47)."""
        if peer is None:
            if not self.holding:
                self.holding = True
                self.hold_xi[:] = self.xi
                log.warning("vehicle 2: no packet from vehicle 1, holding position %s", self.hold_xi[1:])
            self.xi_d[:] = self.hold_xi
            self.xi_d_dot[:] = 0.0
            laws.tracking_term(
                self._zero4, self.hold_xi, self._zero4, self.xi, self.xi_dot, self.kp_xi, self.kd_xi, self.u_t
            )
            self.u_c[:] = 0.0
            return
        if self.holding:
            self.holding = False
            log.warning("vehicle 2: vehicle 1 is back, resuming the formation")
        psi1 = peer.xi[0]
        u1_psi = peer.u_t[0]
        if not self.lso_ready:
            self.lso[0], self.lso[1] = psi1, peer.xi_dot[0]
            self.lso_ready = True
        # keep the estimate unwrapped next to psi_1 so the innovation is the wrapped error
        self.lso[0] = psi1 - laws.wrap_pi(psi1 - self.lso[0])
        z0, z1 = self.lso[0], self.lso[1]
        self.lso[0] = (
            self.lso_ad[0, 0] * z0 + self.lso_ad[0, 1] * z1 + self.lso_bd[0, 0] * psi1 + self.lso_bd[0, 1] * u1_psi
        )
        self.lso[1] = (
            self.lso_ad[1, 0] * z0 + self.lso_ad[1, 1] * z1 + self.lso_bd[1, 0] * psi1 + self.lso_bd[1, 1] * u1_psi
        )
        self.formation_size[:] = peer.formation_size
        L = peer.formation_size
        # (35)-(37): psi_1 stands in for delta_d, the LSO for psi_1', u_1t^psi for psi_1''
        laws.formation_offset(L[0], L[1], L[2], psi1, self.lso[1], u1_psi, self.offset)
        # (34) local reference, kept for telemetry; (44) u_2t = xi_2d*'' = u_1t + Delta_2''
        np.add(peer.xi, self.offset[0], out=self.xi_d)
        np.add(peer.xi_dot, self.offset[1], out=self.xi_d_dot)
        np.add(peer.u_t, self.offset[2], out=self.u_t)
        laws.cooperative_term(
            peer.xi, peer.xi_dot, self.xi, self.xi_dot, self.offset, 1.0, self.alpha, self.beta, self.u_c
        )

    def _attitude_tick(self) -> None:
        """(43)/(45) with Remark 3's filtered derivatives, UDE (40), tau = J u (26), mixer."""
        flags = laws.attitude_step(
            self.cmd_filter, self.conv[1:], self.filt_ad, self.filt_bd, self.filt_w2, self.filt_2zw,
            self._eta, self._eta_dot, self.kp_eta, self.kd_eta,
            self.ude_enabled, self.ude_eta_rate0, self.ude_eta_int, self.t_eta, self.dt_att_s,
            self.conv[0], self.u_xi[0], self.inertia, self.alloc_inv, self.rotor_thrust_max, self.ideal,
            self.eta_ref, self.u_t_eta, self.f_hat_eta, self.u_eta, self.wrench, self.motors,
        )  # fmt: skip
        if flags & laws.MIX_REFUSED:
            self.nan_rejects += 1
            log.error("vehicle %d: non-finite wrench %s, motor commands held", self.vehicle_id, self.wrench)
        else:
            self.limits.count_mix(flags)

    def _publish(self, k: int, t_s: float) -> None:
        p = self.packet
        p.seq = k
        p.t_s = t_s
        p.xi[:] = self.xi
        p.xi_dot[:] = self.xi_dot
        p.u_t[:] = self.u_t
        p.formation_size[:] = self.formation_size
        self.peer.publish(p)
