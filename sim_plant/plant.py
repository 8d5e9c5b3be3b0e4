"""The physics of both vehicles, the Y cable and the payload behind a small stepping API.

The plant owns the state; harnesses feed it normalized motor commands (PX4 quad-X order) and read
measurements and ground truth back. Rotor speed = w_max * command (clipped to [0, 1] unless the
rotor model is ``ideal``), thrust k_f w^2.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from numba import njit

from ground.config import VehicleParams
from ground.kernel_cache import invalidate_on_change
from ground.kinematics import rot_body_to_ned
from ground.log_rows import TRUTH_SIZE
from sim_plant import dynamics as dyn
from sim_plant.wind import WindField

log = logging.getLogger("sim_plant")

FAULT_REASONS = {
    dyn.STATUS_NON_FINITE: "the state became non-finite",
    dyn.STATUS_CABLE_LIMIT: "the vehicles reached 2 l_q apart: the Y-cable geometry is singular there",
    dyn.STATUS_COINCIDENT: "the vehicles reached one point: the line between them, and the cable frame, is undefined",
    dyn.STATUS_STACKED: "one vehicle is straight above the other: the cable plane's heading delta is undefined",
    dyn.STATUS_PAYLOAD_AT_KNOT: "the payload reached the line between the vehicles (r = c + l cos beta = 0): "
    "the swing angle alpha is undefined",
}


FIX_BOTH = 3  # dynamics.P_FIX_QUADS is a bit mask: bit i holds vehicle i still


class PlantFault(RuntimeError):
    """The physics left the model's domain; the run cannot continue meaningfully."""

    def __init__(self, reason: str, t_s: float) -> None:
        self.reason = reason
        self.t_s = t_s
        super().__init__(f"plant fault at t = {t_s:.3f} s: {reason}")


def param_vector(vp: VehicleParams, fix_quads: bool = False, vp2: VehicleParams | None = None) -> np.ndarray:
    """Pack the typed parameters into the flat vector the compiled kernels read.

    ``vp2``: vehicle 2's own mass, inertia, drag and rotor constants (default: ``vp``'s); the payload, the
    cables, gravity and the rest of the rotor model are ``vp``'s."""
    prm = np.zeros(dyn.PARAM_SIZE)
    prm[dyn.P_MQ] = vp.mass_kg
    prm[dyn.P_MP] = vp.payload_mass_kg
    prm[dyn.P_L] = vp.lower_cable_m
    prm[dyn.P_LQ] = vp.upper_cable_m
    prm[dyn.P_JX], prm[dyn.P_JY], prm[dyn.P_JZ] = vp.inertia_kg_m2
    prm[dyn.P_JR] = vp.rotor_inertia_kg_m2
    prm[dyn.P_KDRAG] = vp.drag_coeff_kg_m
    prm[dyn.P_KDRAG_P] = vp.payload_drag_coeff_kg_m
    prm[dyn.P_G] = vp.gravity_m_s2
    r = vp.rotor
    prm[dyn.P_ARM] = r.arm_length_m
    prm[dyn.P_KF] = r.thrust_coeff
    prm[dyn.P_KM] = r.torque_coeff
    prm[dyn.P_WMAX] = r.max_speed_rad_s
    prm[dyn.P_TAU_M] = r.time_constant_s
    prm[dyn.P_IDEAL] = 1.0 if r.ideal else 0.0
    prm[dyn.P_FIX_QUADS] = float(FIX_BOTH) if fix_quads else 0.0
    v2 = vp if vp2 is None else vp2
    own = (v2.mass_kg, *v2.inertia_kg_m2, v2.drag_coeff_kg_m, v2.rotor.thrust_coeff, v2.rotor.torque_coeff)
    for (_, off), value in zip(dyn.VEHICLE_PARAMS, own, strict=True):
        prm[dyn.P_V2 + off] = value
    return prm


# Plant.clock and Plant.accum: the stepping state advance() keeps (Plant's properties read them)
C_TICKS, C_STEPS, C_SLACK_EVENTS = 0, 1, 2  # step() calls, physics steps, slack events
A_T, A_MIN_TENSION, A_SLACK_TIME, A_SLACK = 0, 1, 2, 3  # time [s], min T_p [N], slack time [s], slack now (1/0)


@njit(cache=True)
def advance(
    y: np.ndarray,
    w_cmd: np.ndarray,
    prm: np.ndarray,
    dt: float,
    n: int,
    diag: np.ndarray,
    cmd_ring: np.ndarray,
    w_applied: np.ndarray,
    wind: np.ndarray,
    has_wind: bool,
    clock: np.ndarray,
    accum: np.ndarray,
) -> int:
    """One ``Plant.step`` (a tick) in one compiled call: the tick's wind sample held, the commands through the
    actuation delay ring, n RK4 steps, the clock and the cable's slack accounting. Returns the dynamics
    status (STATUS_OK, or why the step left the model's domain: the state stays at the last good step).

    The in-process harness's compiled loop (ycable.harness.sim_loop) steps the plant with this same call."""
    if has_wind:
        for j in range(3):
            prm[dyn.P_WIND + j] = wind[j]
    w = w_cmd
    depth = cmd_ring.shape[0]
    if depth > 1:  # the delayed commands: this tick's in, the oldest out
        k = clock[C_TICKS]
        cmd_ring[k % depth, :] = w_cmd
        w_applied[:] = cmd_ring[(k + 1) % depth]
        w = w_applied
    clock[C_TICKS] += 1
    min_tp, status = dyn.rk4_steps(y, w, prm, dt, n, diag)
    if status != dyn.STATUS_OK:
        accum[A_T] = clock[C_STEPS] * dt
        return status
    clock[C_STEPS] += n
    accum[A_T] = clock[C_STEPS] * dt
    if not prm[dyn.P_RELEASED] > 0.5:
        if min_tp < accum[A_MIN_TENSION]:
            accum[A_MIN_TENSION] = min_tp
        slack = min_tp <= 0.0
        if slack and accum[A_SLACK] == 0.0:
            clock[C_SLACK_EVENTS] += 1
        if slack:
            accum[A_SLACK_TIME] += n * dt
        accum[A_SLACK] = 1.0 if slack else 0.0
    return status


@njit(cache=True)
def plant_log_row(y: np.ndarray, diag: np.ndarray, prm: np.ndarray, accum: np.ndarray, out: np.ndarray) -> None:
    """Plant.log_row compiled: time, ground truth (dynamics.truth_row), slack flag."""
    out[0] = accum[A_T]
    dyn.truth_row(y, diag, prm, out[1 : 1 + TRUTH_SIZE])
    out[1 + TRUTH_SIZE] = accum[A_SLACK]


class Plant:
    """Two quadrotors and the Y-cable payload, integrated with fixed-step RK4 at ``rate_hz``."""

    def __init__(
        self,
        vehicle: VehicleParams,
        pos1_ned_m: tuple[float, float, float],
        pos2_ned_m: tuple[float, float, float],
        rate_hz: float = 1000.0,
        fix_quads: bool = False,
        wind: WindField | None = None,
        actuation_delay_ticks: int = 0,
        vehicle2: VehicleParams | None = None,
    ) -> None:
        """``wind``: the air's velocity, one sample per ``step`` call (a tick); ``actuation_delay_ticks``: the
        motor commands of a tick reach the rotors that many ``step`` calls later (the first ticks: hover);
        ``vehicle2``: vehicle 2's own mass, inertia, drag and rotor constants (default: ``vehicle``'s)."""
        self.vehicle = vehicle
        self.vehicles = (vehicle, vehicle if vehicle2 is None else vehicle2)
        self.wind = wind
        self.clock = np.zeros(3, dtype=np.int64)  # C_*: ticks (step() calls), physics steps, slack events
        self.accum = np.array([0.0, math.inf, 0.0, 0.0])  # A_*: time, min tension, slack time, slack now
        self._no_wind = np.zeros(3)
        self.dt_s = 1.0 / rate_hz
        self.prm = param_vector(vehicle, fix_quads, vehicle2)
        self.y = np.zeros(dyn.STATE_SIZE)
        self.diag = np.zeros(dyn.DIAG_SIZE)
        self.w_cmd = np.zeros(8)
        self._w_max = vehicle.rotor.max_speed_rad_s
        self._ideal = vehicle.rotor.ideal
        self.stand_left_s: list[float | None] = [None, None]  # when each vehicle left its launch stand
        self.y[0:3] = pos1_ned_m
        self.y[dyn.QUAD_STRIDE : dyn.QUAD_STRIDE + 3] = pos2_ned_m
        for i, v in enumerate(self.vehicles):
            hover_w = math.sqrt(
                (v.mass_kg + 0.5 * vehicle.payload_mass_kg) * vehicle.gravity_m_s2 / (4 * v.rotor.thrust_coeff)
            )
            o = dyn.QUAD_STRIDE * i + dyn.ROTOR
            self.y[o : o + 4] = hover_w
            self.w_cmd[4 * i : 4 * i + 4] = hover_w
            if i == 0:
                self.hover_command = hover_w / vehicle.rotor.max_speed_rad_s  # vehicle 1's
        self._cmd_ring = np.tile(self.w_cmd, (actuation_delay_ticks + 1, 1))  # rotor-speed commands of the last ticks
        self._w_applied = self.w_cmd.copy()
        self._scratch = np.zeros((3, 3))
        self._rot = np.zeros((3, 3))
        status = self._refresh()
        if status != dyn.STATUS_OK:
            raise ValueError(f"the initial positions {pos1_ned_m}, {pos2_ned_m} are outside the model's domain: "
                             f"{FAULT_REASONS[status]}")  # fmt: skip

    # -- inputs ---------------------------------------------------------------------------------
    def set_motor_commands(self, vehicle_index: int, commands: np.ndarray) -> None:
        """Normalized commands [0, 1] of vehicle 0 or 1; non-finite values are replaced by 0."""
        dyn.commands_to_speeds(commands, self.w_cmd, vehicle_index, self._w_max, self._ideal)

    def release_payload(self) -> None:
        """Open the release hook: the payload drops and the cables go limp."""
        self.prm[dyn.P_RELEASED] = 1.0
        self._refresh()

    def held(self, i: int) -> bool:
        """Whether vehicle i is held still (on a launch stand; the payload still swings below)."""
        return (int(self.prm[dyn.P_FIX_QUADS] + 0.5) >> i) & 1 == 1

    @property
    def on_stand(self) -> bool:
        """Whether any vehicle is still held."""
        return int(self.prm[dyn.P_FIX_QUADS] + 0.5) != 0

    def enter_stand(self) -> None:
        """Hold both vehicles still where they are (their velocities must be zero, as at the start)."""
        self.prm[dyn.P_FIX_QUADS] = float(FIX_BOTH)
        self._refresh()

    def leave_stand(self, i: int) -> None:
        """Let vehicle i fly: from the next step on it moves under its forces."""
        bits = int(self.prm[dyn.P_FIX_QUADS] + 0.5) & ~(1 << i)
        self.prm[dyn.P_FIX_QUADS] = float(bits)
        self._refresh()

    def release_stands(self, may_leave: tuple[bool, bool] = (True, True)) -> None:
        """Each held vehicle that ``may_leave`` (e.g. armed) and whose thrust lifts it leaves its stand now; the
        time is kept in ``stand_left_s`` and logged."""
        for i in (0, 1):
            if may_leave[i] and self.held(i) and self.lifts_off(i):
                self.leave_stand(i)
                self.stand_left_s[i] = self.t_s
                log.info("vehicle %d lifts off its stand at t = %.3f s", i + 1, self.t_s)

    def lifts_off(self, i: int) -> bool:
        """Whether held vehicle i's stand would let it go now: the upward part of its rotor thrust exceeds its
        weight plus the cable's pull down on it (a stand pushes and never pulls, as the ground would)."""
        rot_body_to_ned(*self.euler(i), self._rot)
        up = self.rotor_thrust_n(i) * self._rot[2, 2]  # the thrust is along -z_B: its upward part
        return up > self.vehicles[i].mass_kg * self.vehicle.gravity_m_s2 + float(self.cable_force_ned(i)[2])

    def rotor_thrust_n(self, i: int) -> float:
        """Vehicle i's total rotor thrust now [N] (k_f w^2 summed over its rotors)."""
        o = dyn.QUAD_STRIDE * i + dyn.ROTOR
        w = self.y[o : o + 4]
        return float(self.vehicles[i].rotor.thrust_coeff * np.dot(w, w))

    def run_stats(self) -> dict[str, object]:
        """The cable's and the physics' figures every plant server reports (JSON-ready)."""
        return {
            "sim_time_s": self.t_s,
            "tension_min_n": self.min_tension_n if math.isfinite(self.min_tension_n) else None,  # None: never flew
            "slack_events": self.slack_events,
            "slack_time_s": self.slack_time_s,
            "plant_hz": 1.0 / self.dt_s,
        }

    @property
    def released(self) -> bool:
        return self.prm[dyn.P_RELEASED] > 0.5

    def step(self, n: int = 1) -> None:
        """Advance n physics steps with the commands held (zero-order hold).

        Raises PlantFault (state kept at the last good step) if the model's domain is left.
        """
        wind = self._no_wind if self.wind is None else self.wind.sample(self.ticks)
        status = advance(self.y, self.w_cmd, self.prm, self.dt_s, n, self.diag, self._cmd_ring, self._w_applied, wind,
                         self.wind is not None, self.clock, self.accum)  # fmt: skip
        if status != dyn.STATUS_OK:
            raise PlantFault(FAULT_REASONS[status], self.t_s)

    # -- the stepping state (advance() keeps it in clock and accum) -----------------------------
    @property
    def ticks(self) -> int:
        """step() calls: the tick the wind and the actuation delay count in."""
        return int(self.clock[C_TICKS])

    @property
    def steps(self) -> int:
        return int(self.clock[C_STEPS])

    @property
    def t_s(self) -> float:
        return float(self.accum[A_T])

    @property
    def slack_events(self) -> int:
        return int(self.clock[C_SLACK_EVENTS])

    @property
    def slack_time_s(self) -> float:
        return float(self.accum[A_SLACK_TIME])

    @property
    def min_tension_n(self) -> float:
        return float(self.accum[A_MIN_TENSION])

    def _refresh(self) -> int:
        """Recompute the diagnostics of the current state; its domain status (dynamics.STATUS_*)."""
        return dyn.rk4_steps(self.y, self.w_cmd, self.prm, self.dt_s, 0, self.diag)[1]

    # -- outputs --------------------------------------------------------------------------------
    @property
    def slack(self) -> bool:
        return bool(self.accum[A_SLACK])

    def quad_state(self, i: int) -> np.ndarray:
        o = dyn.QUAD_STRIDE * i
        return self.y[o : o + dyn.QUAD_STRIDE]

    def pos_ned(self, i: int) -> np.ndarray:
        o = dyn.QUAD_STRIDE * i
        return self.y[o : o + 3]

    def euler(self, i: int) -> np.ndarray:
        o = dyn.QUAD_STRIDE * i + dyn.EUL
        return self.y[o : o + 3]

    def omega_b(self, i: int) -> np.ndarray:
        o = dyn.QUAD_STRIDE * i + dyn.OMEGA_B
        return self.y[o : o + 3]

    def read_vehicle(self, i: int, pos: np.ndarray, vel_ned: np.ndarray, euler: np.ndarray, omega: np.ndarray) -> None:
        """Vehicle i's true position, NED velocity, Euler angles and body rates into the given arrays."""
        dyn.read_vehicle(self.y, i, pos, vel_ned, euler, omega)

    def vel_ned(self, i: int, out: np.ndarray) -> np.ndarray:
        dyn.read_vehicle(self.y, i, self._scratch[0], out, self._scratch[1], self._scratch[2])
        return out

    def truth_row(self, out: np.ndarray) -> None:
        """Fill ``out`` (TRUTH_SIZE) with the logged ground truth (see dynamics.truth_row)."""
        dyn.truth_row(self.y, self.diag, self.prm, out)

    def log_row(self, out: np.ndarray) -> None:
        """One plant row of :mod:`ground.log_rows`: time, ground truth, slack flag."""
        plant_log_row(self.y, self.diag, self.prm, self.accum, out)

    @property
    def alpha(self) -> float:
        return float(self.y[dyn.PAYLOAD])

    @property
    def beta(self) -> float:
        return float(self.y[dyn.PAYLOAD + 1])

    @property
    def tension_n(self) -> float:
        return float(self.diag[dyn.D_TENSION])

    @property
    def formation_size_m(self) -> float:
        return float(np.linalg.norm(self.pos_ned(0) - self.pos_ned(1)))

    def cable_force_ned(self, i: int) -> np.ndarray:
        o = dyn.D_CABLE1 if i == 0 else dyn.D_CABLE2
        return self.diag[o : o + 3]

    def accel_ned(self, i: int) -> np.ndarray:
        o = dyn.D_ACC1 if i == 0 else dyn.D_ACC2
        return self.diag[o : o + 3]

    @property
    def payload_pos_ned(self) -> np.ndarray:
        return self.diag[dyn.D_PAYLOAD_POS : dyn.D_PAYLOAD_POS + 3]

    @property
    def payload_vel_ned(self) -> np.ndarray:
        return self.diag[dyn.D_PAYLOAD_VEL : dyn.D_PAYLOAD_VEL + 3]


invalidate_on_change(__name__)  # the njit functions above compile in other modules: see ground.kernel_cache
