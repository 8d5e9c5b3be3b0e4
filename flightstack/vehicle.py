"""One vehicle's flight stack: a fixed-rate scheduler around the laws of :mod:`flightstack.laws`.

``FlightStack.step(meas)`` is called at the attitude-loop rate and returns normalized motor
commands; every ``attitude_hz / position_hz``-th call also runs the position loop (guidance, UDE,
command conversion) and exchanges a packet with the peer. No sockets, files or clocks: the
in-process harness, the SITL process and the offboard process all drive this same class.

A tick is one compiled call (:mod:`flightstack.stack_tick`) over three flat buffers that hold all of a
stack's state, gains and counters; the arrays the telemetry and the logs read are views into them. The
in-process harness's compiled loop (:mod:`ycable.harness.sim_loop`) calls the same tick functions.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from flightstack import stack_tick
from flightstack.autopilot_response import AutopilotResponse
from flightstack.loop_gains import Airframe, loop_gains, zoh
from flightstack.peer import PeerLink
from flightstack.trajectory import Trajectory
from ground.config import Gains, VehicleParams
from ground.log_rows import STACK_ROW
from ground.peer_packet import PeerPacket
from ground.reference import CH_L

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
    the law the paper analyses; these counts say how much (reported in every run's summary). The compiled
    tick counts them in the stack's counter buffer (flightstack.stack_tick.N_LIM_*); ``FlightStack.limits``
    is a snapshot."""

    thrust: int = 0
    tilt: int = 0
    collective: int = 0
    roll_pitch: int = 0
    yaw: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def add(self, other: LimitCounts) -> LimitCounts:
        """The sum of two vehicles' counts."""
        return LimitCounts(**{k: v + getattr(other, k) for k, v in asdict(self).items()})


# the gain arrays FlightStack keeps as views into its gain buffer, and where they start in it
_GAIN_VIEWS = {
    "kp_xi": stack_tick.P_KP_XI,
    "kd_xi": stack_tick.P_KD_XI,
    "alpha": stack_tick.P_ALPHA,
    "beta": stack_tick.P_BETA,
    "kp_eta": stack_tick.P_KP_ETA,
    "kd_eta": stack_tick.P_KD_ETA,
    "t_xi": stack_tick.P_T_XI,
    "t_eta": stack_tick.P_T_ETA,
    "filt_ad": stack_tick.P_FILT_AD,
    "filt_bd": stack_tick.P_FILT_BD,
    "lso_ad": stack_tick.P_LSO_AD,
    "lso_bd": stack_tick.P_LSO_BD,
}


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
        self.ratio = int(round(gains.attitude_hz / gains.position_hz))
        self.rates_hz = (gains.attitude_hz, gains.position_hz)  # fixed for the stack's life (apply_gains)
        self.dt_att_s = 1.0 / gains.attitude_hz
        self.dt_pos_s = 1.0 / gains.position_hz
        af = Airframe.of(vehicle)
        self.mass, self.g, self.inertia, self.alloc_inv = af.mass_kg, af.gravity_m_s2, af.inertia, af.alloc_inv
        self.rotor_thrust_max, self.ideal = af.rotor_thrust_max_n, af.ideal
        # every value a tick reads or writes lives in three flat buffers (flightstack.stack_tick), so one compiled
        # call runs the tick; the array attributes below are views into them (the telemetry reads these)
        self._s = np.zeros(stack_tick.S_SIZE)
        self._p = np.zeros(stack_tick.P_SIZE)
        self._n = np.zeros(stack_tick.N_SIZE, dtype=np.int64)
        s, p, n = self._s, self._p, self._n
        n[stack_tick.N_RATIO], n[stack_tick.N_VEHICLE], n[stack_tick.N_IDEAL] = self.ratio, vehicle_id, af.ideal
        p[stack_tick.P_MASS], p[stack_tick.P_G] = af.mass_kg, af.gravity_m_s2
        p[stack_tick.P_ROTOR_THRUST_MAX] = af.rotor_thrust_max_n
        p[stack_tick.P_DT_ATT], p[stack_tick.P_DT_POS] = self.dt_att_s, self.dt_pos_s
        p[stack_tick.P_INERTIA : stack_tick.P_INERTIA + 3] = af.inertia
        p[stack_tick.P_ALLOC_INV : stack_tick.P_ALLOC_INV + 16] = af.alloc_inv.ravel()
        self.ude_enabled = ude_enabled
        self.apply_gains(gains)

        # --- state (all of it) ---
        self.ude_xi_int = s[stack_tick.S_UDE_XI_INT : stack_tick.S_UDE_XI_INT + 4]
        self.ude_xi_rate0 = s[stack_tick.S_UDE_XI_RATE0 : stack_tick.S_UDE_XI_RATE0 + 4]
        self.ude_eta_int = s[stack_tick.S_UDE_ETA_INT : stack_tick.S_UDE_ETA_INT + 2]
        self.ude_eta_rate0 = s[stack_tick.S_UDE_ETA_RATE0 : stack_tick.S_UDE_ETA_RATE0 + 2]
        self.cmd_filter = s[stack_tick.S_CMD_FILTER : stack_tick.S_CMD_FILTER + 4].reshape(2, 2)
        self.lso = s[stack_tick.S_LSO : stack_tick.S_LSO + 2]  # psi_1 estimate, psi_1' estimate (38)
        self.hold_xi = s[stack_tick.S_HOLD_XI : stack_tick.S_HOLD_XI + 4]
        # 0 for a channel whose loop the autopilot closes (no UDE there)
        self.ude_xi_mask = s[stack_tick.S_UDE_XI_MASK : stack_tick.S_UDE_XI_MASK + 4]
        self.ude_xi_mask[:] = 1.0
        self.response: AutopilotResponse | None = None  # the lag-aware UDE's autopilot model (offboard path)
        self._delivered = np.zeros(4)
        # --- per-tick values, kept for telemetry ---
        self.xi = s[stack_tick.S_XI : stack_tick.S_XI + 4]
        self.xi_dot = s[stack_tick.S_XI_DOT : stack_tick.S_XI_DOT + 4]
        self._vel_ned = self.xi_dot[1:]  # x', y', z': a view, the velocity the response's drag term reads
        self.euler_dot = s[stack_tick.S_EULER_DOT : stack_tick.S_EULER_DOT + 3]
        self.xi_d = s[stack_tick.S_XI_D : stack_tick.S_XI_D + 4]
        self.xi_d_dot = s[stack_tick.S_XI_D_DOT : stack_tick.S_XI_D_DOT + 4]
        self.u_d = s[stack_tick.S_U_D : stack_tick.S_U_D + 4]
        self.offset = s[stack_tick.S_OFFSET : stack_tick.S_OFFSET + 12].reshape(3, 4)
        self.u_t = s[stack_tick.S_U_T : stack_tick.S_U_T + 4]
        self.u_c = s[stack_tick.S_U_C : stack_tick.S_U_C + 4]
        self.f_hat_xi = s[stack_tick.S_F_HAT_XI : stack_tick.S_F_HAT_XI + 4]
        self.u_xi = s[stack_tick.S_U_XI : stack_tick.S_U_XI + 4]
        self.conv = s[stack_tick.S_CONV : stack_tick.S_CONV + 3]  # F, phi_d, theta_d
        # filtered eta_d, eta_d', eta_d''
        self.eta_ref = s[stack_tick.S_ETA_REF : stack_tick.S_ETA_REF + 6].reshape(3, 2)
        self.u_t_eta = s[stack_tick.S_U_T_ETA : stack_tick.S_U_T_ETA + 2]
        self.f_hat_eta = s[stack_tick.S_F_HAT_ETA : stack_tick.S_F_HAT_ETA + 2]
        self.u_eta = s[stack_tick.S_U_ETA : stack_tick.S_U_ETA + 2]
        self.wrench = s[stack_tick.S_WRENCH : stack_tick.S_WRENCH + 4]
        self.motors = s[stack_tick.S_MOTORS : stack_tick.S_MOTORS + 4]
        self.formation_size = s[stack_tick.S_FORMATION_SIZE : stack_tick.S_FORMATION_SIZE + 3]
        self.packet = PeerPacket(vehicle_id=vehicle_id)
        self._eta = s[stack_tick.S_ETA : stack_tick.S_ETA + 2]
        self._eta_dot = s[stack_tick.S_ETA_DOT : stack_tick.S_ETA_DOT + 2]
        self._euler = s[stack_tick.S_EULER : stack_tick.S_EULER + 3]
        # what a position tick hands the kernel when there is no reference (vehicle 2) or no valid packet
        self._no_ref = np.zeros((5, 3))
        self._no_peer = PeerPacket()

    # --- counters and flags: properties over the counter buffer the compiled tick updates ---
    @property
    def tick(self) -> int:
        """Attitude ticks run (position ticks for ``position_step``); a position tick's k is tick // ratio."""
        return int(self._n[stack_tick.N_TICK])

    @tick.setter
    def tick(self, value: int) -> None:
        self._n[stack_tick.N_TICK] = value

    @property
    def ude_enabled(self) -> bool:
        return bool(self._n[stack_tick.N_UDE_ON])

    @ude_enabled.setter
    def ude_enabled(self, value: bool) -> None:
        self._n[stack_tick.N_UDE_ON] = bool(value)

    @property
    def holding(self) -> bool:
        """Vehicle 2 holds hold_xi because vehicle 1's packet is missing."""
        return bool(self._n[stack_tick.N_HOLDING])

    @holding.setter
    def holding(self, value: bool) -> None:
        self._n[stack_tick.N_HOLDING] = bool(value)

    @property
    def lso_ready(self) -> bool:
        return bool(self._n[stack_tick.N_LSO_READY])

    @lso_ready.setter
    def lso_ready(self, value: bool) -> None:
        self._n[stack_tick.N_LSO_READY] = bool(value)

    @property
    def peer_missing(self) -> int:
        """Position ticks without a valid peer packet."""
        return int(self._n[stack_tick.N_PEER_MISSING])

    @property
    def nan_rejects(self) -> int:
        """Non-finite measurements refused plus non-finite wrenches not flown."""
        return int(self._n[stack_tick.N_NAN_REJECTS])

    @property
    def conv_flags(self) -> int:
        """The last position tick's command_conversion flags (laws.CONV_*)."""
        return int(self._n[stack_tick.N_CONV_FLAGS])

    @property
    def limits(self) -> LimitCounts:
        """How many ticks each limit shaped the command so far (a snapshot)."""
        n = self._n
        return LimitCounts(*(int(v) for v in n[stack_tick.N_LIM_THRUST : stack_tick.N_LIM_YAW + 1]))

    # ------------------------------------------------------------------------------------------
    def apply_gains(self, gains: Gains) -> None:
        """Load gains (at construction, or live: UDE integrals are rescaled so f_hat does not jump)."""
        if (gains.attitude_hz, gains.position_hz) != self.rates_hz:  # the rates themselves: 1 / (1 / hz) is not hz
            raise ValueError("loop rates cannot change while the flight stack runs")
        self.gains = gains
        lg = loop_gains(gains, self.vehicle, self.dt_att_s)
        if hasattr(self, "t_xi"):
            # bumpless: shift the integrals so that T f_hat = rate - rate0 - int continues from T_new f_hat
            self.ude_xi_int += (self.t_xi - lg.t_xi) * self.f_hat_xi
            self.ude_eta_int += (self.t_eta - lg.t_eta) * self.f_hat_eta
        l1, l2 = gains.observer_l1, gains.observer_l2
        lso_ad, lso_bd = zoh(np.array([[-l1, 1.0], [-l2, 0.0]]), np.array([[l1, 0.0], [l2, 1.0]]), self.dt_pos_s)
        p = self._p
        values = {name: getattr(lg, name) for name in _GAIN_VIEWS if hasattr(lg, name)}
        values["lso_ad"], values["lso_bd"] = lso_ad, lso_bd
        for name, at in _GAIN_VIEWS.items():
            view = p[at : at + values[name].size].reshape(values[name].shape)  # a view into the gain buffer
            view[...] = values[name]
            setattr(self, name, view)
        self.thrust_min, self.thrust_max, self.max_tilt = lg.thrust_min_n, lg.thrust_max_n, lg.max_tilt_rad
        self.filt_w2, self.filt_2zw = lg.filt_w2, lg.filt_2zw
        p[stack_tick.P_THRUST_MIN], p[stack_tick.P_THRUST_MAX], p[stack_tick.P_MAX_TILT] = (
            self.thrust_min,
            self.thrust_max,
            self.max_tilt,
        )
        p[stack_tick.P_FILT_W2], p[stack_tick.P_FILT_2ZW] = self.filt_w2, self.filt_2zw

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
        The tick is one compiled call (:func:`flightstack.stack_tick.tick_body`), the one the in-process
        harness's compiled loop makes; only the peer link, the reference and the log stay out here.
        """
        if not (math.isfinite(meas.t_s) and self._read(meas)):
            self._reject(meas.t_s)
            self.tick += 1
            return self.motors
        n = self._n
        if n[stack_tick.N_TICK] % self.ratio != 0:  # an attitude tick alone
            self._log_events(stack_tick.tick_body(self._s, self._p, n, self._no_ref, False, *self._peer_arrays(None)))
            return self.motors
        k = int(n[stack_tick.N_TICK]) // self.ratio
        if self.response is not None:  # the lag-aware UDE: its autopilot model is Python (offboard path)
            self._position_tick(k, meas.t_s)
            self._log_events(stack_tick.attitude_tick(self._s, self._p, n))
            self.tick += 1
            return self.motors
        ref = self._reference(meas.t_s)
        peer = self._receive(k)
        self._log_events(stack_tick.tick_body(self._s, self._p, n, ref, peer is not None, *self._peer_arrays(peer)))
        self._publish(k, meas.t_s)
        return self.motors

    def compile_kernels(self) -> None:
        """Compile the tick's kernels now, or load them from numba's cache, on copies of the state (nothing
        of this stack changes): a lockstep harness calls it before its first tick, so that compiling is
        start-up and not the first step of a run the plant times and bounds with its lockstep timeout."""
        s, n = self._s.copy(), self._n.copy()
        hover = np.zeros(3)
        stack_tick.ingest(s, hover, hover, hover, hover)
        for with_peer in (False, True):
            stack_tick.tick_body(s, self._p, n, self._no_ref, with_peer, *self._peer_arrays(None))
        stack_tick.log_row(s, np.zeros(STACK_ROW))

    def log_row(self, out: np.ndarray) -> None:
        """One stack row of :mod:`ground.log_rows`: thrust command, the six UDE estimates, xi_d, L_d
        (vehicle 1's xi_d: its global reference, psi = delta_d, x, y, z)."""
        stack_tick.log_row(self._s, out)

    def use_autopilot_response(self, response: AutopilotResponse) -> None:
        """Make the xi UDE lag-aware: compare the measured rate with what ``response`` says the autopilot
        delivered of the commands (:mod:`flightstack.autopilot_response`), for the offboard path."""
        self.response = response
        response.reset()

    def close_by_autopilot(self, channel: int) -> None:
        """No UDE on xi channel ``channel`` (0 psi .. 3 z): the autopilot closes that loop itself (e.g.
        ArduPilot's climb-rate thrust), so an estimate of what our command did not do would only wind up."""
        self.ude_xi_mask[channel] = 0.0
        self._n[stack_tick.N_UDE_MASKED] = 1

    def position_step(self, meas: Measurements) -> bool:
        """One position tick without the attitude loop, for an autopilot that flies attitude itself.

        ``ycable offboard`` calls this at ``position_hz``: guidance, UDE and command conversion
        (55)-(58) leave the attitude setpoint in ``conv`` (F [N], phi_d, theta_d) and the yaw
        reference in ``xi_d[0]``. Returns False (state untouched) for a non-finite measurement.
        """
        if not (math.isfinite(meas.t_s) and self._read(meas)):
            self._reject(meas.t_s)
            return False
        self._position_tick(self.tick, meas.t_s)
        self.tick += 1
        return True

    # ------------------------------------------------------------------------------------------
    def _read(self, meas: Measurements) -> bool:
        return stack_tick.ingest(self._s, meas.pos_ned_m, meas.vel_ned_m_s, meas.euler_rad, meas.omega_b_rad_s)

    def _reject(self, t_s: float) -> None:
        """A non-finite measurement: counted and logged; the state is untouched."""
        self._n[stack_tick.N_NAN_REJECTS] += 1
        log.error("vehicle %d: non-finite measurement rejected at t=%.3f s", self.vehicle_id, t_s)

    def _log_events(self, flags: int, t_s: float = math.nan) -> None:
        """Log what a compiled tick reports (flightstack.stack_tick.EV_*); the counts are already in the buffer."""
        if flags & stack_tick.EV_HOLD_STARTED:
            log.warning("vehicle 2: no packet from vehicle 1, holding position %s", self.hold_xi[1:])
        if flags & stack_tick.EV_HOLD_ENDED:
            log.warning("vehicle 2: vehicle 1 is back, resuming the formation")
        if flags & stack_tick.EV_MEAS_REJECTED:
            log.error("vehicle %d: non-finite measurement rejected at t=%.3f s", self.vehicle_id, t_s)
        if flags & stack_tick.EV_MIX_REFUSED:
            log.error("vehicle %d: non-finite wrench %s, motor commands held", self.vehicle_id, self.wrench)

    def _reference(self, t_s: float) -> np.ndarray:
        """Vehicle 1's reference sample (5, 3) at t_s; vehicle 2 has none (the kernel ignores the zeros)."""
        if self.trajectory is None:
            return self._no_ref
        return self.trajectory.sample(t_s)

    def _receive(self, k: int) -> PeerPacket | None:
        """The peer's packet of position tick k - 1, if it arrived and is valid (never used otherwise)."""
        peer = self.peer.receive(k - 1)
        if peer is not None and not peer.is_valid():
            return None
        return peer

    def _peer_arrays(self, peer: PeerPacket | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        p = self._no_peer if peer is None else peer
        return p.xi, p.xi_dot, p.u_t, p.formation_size

    def _position_tick(self, k: int, t_s: float) -> None:
        """A position tick in its compiled parts, with the lag-aware UDE's autopilot model between them."""
        peer = self._receive(k)
        flags = stack_tick.position_terms(
            self._s, self._p, self._n, self._reference(t_s), peer is not None, *self._peer_arrays(peer)
        )
        if self.response is not None and all(math.isfinite(v) for v in self.u_xi):
            # lag-aware UDE: integrate what the autopilot delivers of u (plus f_hat), not u itself:
            # robust_input added (u + f_hat) dt, so add (delivered - u) dt (in place: a tick allocates nothing)
            self.response.step(self.u_xi, self._vel_ned, self._delivered)
            self._delivered -= self.u_xi
            self._delivered *= self.dt_pos_s
            self.ude_xi_int += self._delivered
        stack_tick.position_convert(self._s, self._p, self._n)
        self._log_events(flags)
        self._publish(k, t_s)

    def _publish(self, k: int, t_s: float) -> None:
        p = self.packet
        p.seq = k
        p.t_s = t_s
        p.xi[:] = self.xi
        p.xi_dot[:] = self.xi_dot
        p.u_t[:] = self.u_t
        p.formation_size[:] = self.formation_size
        self.peer.publish(p)
