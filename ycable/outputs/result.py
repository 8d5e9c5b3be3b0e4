"""A run's table and figures, whichever harness flew it: ``RunResult``, ``RunInfo`` and the summary.

The in-process, SITL and offboard harnesses all hand their plant and flight-stack rows
(:mod:`ground.log_rows`) and a :class:`RunInfo` to :func:`build_result`, which assembles the
``COLUMNS`` table and computes the summary figures (``summary.json``), so every harness reports the
same figures the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ground.config import Gains, VehicleParams
from ground.log_rows import BASE_COLUMNS, COLUMNS, TRUTH_SIZE
from ground.scenario import Scenario


@dataclass
class RunResult:
    columns: list[str]
    data: np.ndarray  # (samples, columns)
    summary: dict[str, object] = field(default_factory=dict)

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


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
    limit_ticks: dict[str, int] = field(default_factory=dict)  # flightstack.vehicle.LimitCounts, both vehicles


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
    e1, e2 = position_errors(res)
    yaw_err = [np.abs(np.angle(np.exp(1j * (res.col(f"q{i}_yaw_rad") - res.col("ref_yaw_rad"))))) for i in (1, 2)]
    # a column NaN throughout is a quantity this harness does not have (a baseline without a law has no UDE
    # estimates): absent, listed, not a divergence; every other value must be finite
    absent = [c for j, c in enumerate(res.columns) if res.data.shape[0] and np.isnan(res.data[:, j]).all()]
    present = [j for j, c in enumerate(res.columns) if c not in absent]
    finite = bool(np.isfinite(res.data[:, present]).all())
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
        "limit_ticks": dict(info.limit_ticks),
        "all_finite": finite,
        "absent_columns": absent,
        "sim_time_s": float(t[-1]),
        "sim_wall_s": float(info.wall_s),
        "real_time_factor": float(t[-1] / info.wall_s) if info.wall_s > 0 else math.inf,
    }
    if info.scenario.walls:
        summary["corridor_clearance_min_m"] = corridor_clearance(res, info.scenario)
    summary.update(info.extra)
    return summary


def position_errors(res: RunResult) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's position minus its global reference, NED [m] (samples x 3): vehicle 1's is the logged
    reference, vehicle 2's that plus the formation offset (30)."""
    e1 = np.stack([res.col(f"q1_{a}_m") - res.col(f"ref_{a}_m") for a in "xyz"], axis=1)
    e2 = np.stack([res.col(f"q2_{a}_m") for a in "xyz"], axis=1) - _vehicle2_global_reference(res)
    return e1, e2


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
        d = d[np.isfinite(d)]  # after a release the payload's position can be undefined (NaN)
        if d.size:
            gaps.append(float(np.min(d)))
    return min(gaps)
