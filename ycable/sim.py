"""The in-process harness: one plant, two flight stacks and an in-process peer bus in one loop.

Per attitude tick: measurements out of the plant -> each flight stack -> motor commands into the
plant -> the plant sub-steps to the next tick. The SITL harness drives the same classes over
MAVLink and Zenoh; nothing here is law or physics.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from flightstack.peer import InProcessPeerBus
from flightstack.trajectory import Trajectory
from flightstack.vehicle import FlightStack, Measurements
from sim_plant.dynamics import TRUTH_SIZE
from sim_plant.plant import Plant, PlantFault
from ycable.config import ETA_CHANNELS, XI_CHANNELS, Gains, VehicleParams
from ycable.scenario import Scenario

# timeseries columns: the README documents each with its unit
BASE_COLUMNS = [
    "t_s",
    "q1_x_m", "q1_y_m", "q1_z_m",
    "q2_x_m", "q2_y_m", "q2_z_m",
    "q1_roll_rad", "q1_pitch_rad", "q1_yaw_rad",
    "q2_roll_rad", "q2_pitch_rad", "q2_yaw_rad",
    "q1_vx_m_s", "q1_vy_m_s", "q1_vz_m_s",
    "q2_vx_m_s", "q2_vy_m_s", "q2_vz_m_s",
    "alpha_rad", "beta_rad", "tension_n", "slack",
    "payload_x_m", "payload_y_m", "payload_z_m",
    "L_m", "L_d_m",
    "ref_x_m", "ref_y_m", "ref_z_m", "ref_yaw_rad",
    "q1_thrust_n", "q2_thrust_n",
]  # fmt: skip
UDE_CHANNELS = XI_CHANNELS + ETA_CHANNELS
UDE_UNITS = {"psi": "rad_s2", "x": "m_s2", "y": "m_s2", "z": "m_s2", "phi": "rad_s2", "theta": "rad_s2"}
FHAT_COLUMNS = [f"q{i}_fhat_{c}_{UDE_UNITS[c]}" for i in (1, 2) for c in UDE_CHANNELS]
FTRUE_COLUMNS = [f"q{i}_ftrue_{c}_m_s2" for i in (1, 2) for c in ("x", "y", "z")]
COLUMNS = BASE_COLUMNS + FHAT_COLUMNS + FTRUE_COLUMNS


@dataclass
class RunResult:
    columns: list[str]
    data: np.ndarray  # (samples, columns)
    summary: dict[str, object] = field(default_factory=dict)

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


def _ticks_ratio(fast: float, slow: float, what: str) -> int:
    r = fast / slow
    if abs(r - round(r)) > 1e-9 or round(r) < 1:
        raise ValueError(f"{what}: {fast:g} Hz is not a multiple of {slow:g} Hz")
    return int(round(r))


class Simulation:
    """Scenario + vehicle + gains -> a deterministic in-process run."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams,
        gains: Gains,
        ude_enabled: bool = True,
        rate_scale: float = 1.0,
    ) -> None:
        if scenario.reference.formation_size_m >= 2 * vehicle.upper_cable_m:
            raise ValueError("formation size must be below twice the upper cable length")
        self.scenario = scenario
        self.vehicle = vehicle
        if rate_scale != 1.0:  # the discretisation check: every rate times rate_scale
            gains = Gains(
                **{
                    **gains.__dict__,
                    "attitude_hz": gains.attitude_hz * rate_scale,
                    "position_hz": gains.position_hz * rate_scale,
                }
            )
        self.gains = gains
        plant_hz = scenario.plant_rate_hz * rate_scale
        self.substeps = _ticks_ratio(plant_hz, gains.attitude_hz, "plant rate vs attitude rate")
        self.log_every = _ticks_ratio(gains.attitude_hz, scenario.log_rate_hz, "attitude rate vs log rate")
        self.plant = Plant(vehicle, scenario.pos1_ned_m, scenario.pos2_ned_m, plant_hz)
        self.bus = InProcessPeerBus()
        self.trajectory = Trajectory(scenario.reference)
        self.stacks = [
            FlightStack(1, vehicle, gains, self.bus.link(1), self.trajectory, ude_enabled),
            FlightStack(2, vehicle, gains, self.bus.link(2), None, ude_enabled),
        ]
        self.meas = [Measurements(), Measurements()]

    def measure(self, i: int) -> Measurements:
        """Perfect state measurement of vehicle i (index 0/1), like a mocap/odometry feed."""
        m = self.meas[i]
        m.t_s = self.plant.t_s
        self.plant.read_vehicle(i, m.pos_ned_m, m.vel_ned_m_s, m.euler_rad, m.omega_b_rad_s)
        return m

    def run(self, progress: Callable[[float], None] | None = None) -> RunResult:
        sc = self.scenario
        n_ticks = int(round(sc.duration_s * self.gains.attitude_hz))
        n_log = n_ticks // self.log_every + 1
        plant_rows = np.full((n_log, PLANT_ROW), np.nan)
        stack_rows = [np.full((n_log, STACK_ROW), np.nan) for _ in self.stacks]
        for i, fs in enumerate(self.stacks):
            fs.reset(self.measure(i))
        row = 0
        fault: str | None = None
        release_tick = None if sc.release_s is None else int(round(sc.release_s * self.gains.attitude_hz))
        wall0 = time.perf_counter()
        progress_every = max(1, n_ticks // 100)
        for tick in range(n_ticks + 1):
            for i, fs in enumerate(self.stacks):
                motors = fs.step(self.measure(i))
                self.plant.set_motor_commands(i, motors)
            if tick % self.log_every == 0 and row < n_log:
                plant_row(self.plant, plant_rows[row])
                for fs, rows in zip(self.stacks, stack_rows, strict=True):
                    stack_row(fs, rows[row])
                row += 1
            if tick == n_ticks:
                break
            if release_tick is not None and tick == release_tick:
                self.plant.release_payload()
            try:
                self.plant.step(self.substeps)
            except PlantFault as exc:
                fault = str(exc)
                break
            if progress is not None and tick % progress_every == 0:
                progress(tick / n_ticks)
        wall = time.perf_counter() - wall0
        p = self.plant
        info = RunInfo(
            scenario=sc,
            vehicle=self.vehicle,
            gains=self.gains,
            ude_enabled=self.stacks[0].ude_enabled,
            plant_hz=1.0 / p.dt_s,
            tension_min_n=p.min_tension_n,
            slack_events=p.slack_events,
            slack_time_s=p.slack_time_s,
            peer_packets_missing=sum(fs.peer_missing for fs in self.stacks),
            nan_rejects=sum(fs.nan_rejects for fs in self.stacks),
            wall_s=wall,
            extra={"plant_fault": fault},
        )
        return build_result(plant_rows[:row], [r[:row] for r in stack_rows], info)


# --- log rows: the same for the in-process and the SITL harness -----------------------------------
PLANT_ROW = 2 + TRUTH_SIZE  # t_s, ground truth (sim_plant.dynamics.truth_row), slack flag
STACK_ROW = 12  # thrust command, f_hat of psi, x, y, z, phi, theta, the reference xi_d used, L_d


def plant_row(plant: Plant, out: np.ndarray) -> None:
    """One plant log row: time, ground truth, slack flag."""
    out[0] = plant.t_s
    plant.truth_row(out[1 : 1 + TRUTH_SIZE])
    out[1 + TRUTH_SIZE] = 1.0 if plant.slack else 0.0


def stack_row(fs: FlightStack, out: np.ndarray) -> None:
    """One flight-stack log row: thrust command and the six UDE estimates."""
    out[0] = fs.conv[0]
    out[1:5] = fs.f_hat_xi
    out[5:7] = fs.f_hat_eta
    out[7:11] = fs.xi_d  # vehicle 1: its global reference (psi = delta_d, x, y, z)
    out[11] = fs.formation_size[0]


@dataclass
class RunInfo:
    """What a harness knows about a run besides its log rows."""

    scenario: Scenario
    vehicle: VehicleParams
    gains: Gains
    ude_enabled: bool
    plant_hz: float
    tension_min_n: float
    slack_events: int
    slack_time_s: float
    peer_packets_missing: int
    nan_rejects: int
    wall_s: float
    extra: dict[str, object] = field(default_factory=dict)


def build_result(plant_rows: np.ndarray, stack_rows: list[np.ndarray], info: RunInfo) -> RunResult:
    """Assemble the COLUMNS table from plant and flight-stack rows plus the (deterministic) reference."""
    n = plant_rows.shape[0]
    data = np.empty((n, len(COLUMNS)))
    t = plant_rows[:, 0]
    tr = plant_rows[:, 1 : 1 + TRUTH_SIZE]
    data[:, 0] = t
    data[:, 1:19] = tr[:, 0:18]  # positions, Euler angles, NED velocities
    data[:, 19:22] = tr[:, 18:21]  # alpha, beta, T_p
    data[:, 22] = plant_rows[:, 1 + TRUTH_SIZE]
    data[:, 23:27] = tr[:, 21:25]  # payload position, L
    lead = stack_rows[0]  # the reference vehicle 1 actually flew (onboard mission or offboard stream)
    data[:, 27] = lead[:, 11]
    data[:, 28:31] = lead[:, 8:11]
    data[:, 31] = lead[:, 7]
    data[:, 32] = stack_rows[0][:, 0]
    data[:, 33] = stack_rows[1][:, 0]
    k = len(BASE_COLUMNS)
    for rows in stack_rows:
        data[:, k : k + 6] = rows[:, 1:7]
        k += 6
    data[:, k : k + 6] = tr[:, 27:33]
    result = RunResult(list(COLUMNS), data)
    result.summary = summarize(result, info)
    return result


def summarize(res: RunResult, info: RunInfo) -> dict[str, object]:
    """The run's figures: formation-size error, tracking errors, swing, slack, timing."""
    t = res.col("t_s")
    L_err = res.col("L_m") - res.col("L_d_m")
    tail = t >= t[-1] - min(5.0, 0.1 * t[-1])
    e1 = np.stack([res.col(f"q1_{a}_m") - res.col(f"ref_{a}_m") for a in "xyz"], axis=1)
    ref2 = _vehicle2_global_reference(res)
    e2 = np.stack([res.col(f"q2_{a}_m") for a in "xyz"], axis=1) - ref2
    yaw_err = [np.abs(np.angle(np.exp(1j * (res.col(f"q{i}_yaw_rad") - res.col("ref_yaw_rad"))))) for i in (1, 2)]
    finite = bool(np.isfinite(res.data).all())
    summary: dict[str, object] = {
        "scenario": info.scenario.name,
        "epsilon": info.gains.epsilon if info.ude_enabled else None,
        "ude": info.ude_enabled,
        "rotor_model": info.vehicle.rotor.model,
        "attitude_hz": info.gains.attitude_hz,
        "position_hz": info.gains.position_hz,
        "plant_hz": info.plant_hz,
        "formation_size_error_max_m": float(np.max(np.abs(L_err))),
        "formation_size_error_final_m": float(L_err[-1]),
        "formation_size_error_steady_m": float(np.mean(L_err[tail])),
        "formation_size_error_rms_m": float(np.sqrt(np.mean(L_err**2))),
        "q1_position_error_max_m": float(np.max(np.linalg.norm(e1, axis=1))),
        "q1_position_error_final_m": float(np.linalg.norm(e1[-1])),
        "q2_position_error_max_m": float(np.max(np.linalg.norm(e2, axis=1))),
        "q2_position_error_final_m": float(np.linalg.norm(e2[-1])),
        "yaw_error_max_rad": float(max(np.max(y) for y in yaw_err)),
        "alpha_max_rad": float(np.max(np.abs(res.col("alpha_rad")))),
        "beta_max_rad": float(np.max(np.abs(res.col("beta_rad")))),
        "tension_min_n": float(info.tension_min_n),
        "slack_events": int(info.slack_events),
        "slack_time_s": float(info.slack_time_s),
        "peer_packets_missing": int(info.peer_packets_missing),
        "nan_rejects": int(info.nan_rejects),
        "all_finite": finite,
        "sim_time_s": float(t[-1]),
        "sim_wall_s": float(info.wall_s),
        "real_time_factor": float(t[-1] / info.wall_s) if info.wall_s > 0 else math.inf,
    }
    if info.scenario.walls:
        summary["corridor_clearance_min_m"] = corridor_clearance(res, info.scenario)
    summary.update(info.extra)
    return summary


def _vehicle2_global_reference(res: RunResult) -> np.ndarray:
    """(30): xi_2d = xi_1d + Delta_d with the logged reference."""
    L = res.col("L_d_m")
    d = res.col("ref_yaw_rad")
    return np.stack(
        [res.col("ref_x_m") + L * np.sin(d), res.col("ref_y_m") - L * np.cos(d), res.col("ref_z_m")], axis=1
    )


def _dist_point_polyline(px: np.ndarray, py: np.ndarray, pts: tuple[tuple[float, float], ...]) -> np.ndarray:
    best = np.full(px.shape, np.inf)
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:], strict=False):
        dx, dy = x1 - x0, y1 - y0
        s = np.clip(((px - x0) * dx + (py - y0) * dy) / (dx * dx + dy * dy), 0.0, 1.0)
        best = np.minimum(best, np.hypot(px - (x0 + s * dx), py - (y0 + s * dy)))
    return best


def corridor_clearance(res: RunResult, sc: Scenario) -> float:
    """Smallest gap [m] between a vehicle's disc (radius vehicle_radius_m) or the payload and a wall."""
    gaps = []
    for wall in sc.walls:
        for i in (1, 2):
            d = _dist_point_polyline(res.col(f"q{i}_x_m"), res.col(f"q{i}_y_m"), wall.points)
            gaps.append(float(np.min(d)) - sc.vehicle_radius_m)
        d = _dist_point_polyline(res.col("payload_x_m"), res.col("payload_y_m"), wall.points)
        gaps.append(float(np.min(d)))
    return min(gaps)
