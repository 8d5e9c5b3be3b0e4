"""Vehicle 1's onboard global reference (29)-(31): smooth profiles of x, y, z, delta_d and L_d.

Each channel is an initial value plus a sum of segments, each C2-smooth so that the feedforward
u_1d = xi_1d'' of (29) and L_d'' stay bounded:

* ``step``: a minimum-jerk (quintic smoothstep) change by ``change`` over [start, start+duration];
* ``ramp``: the channel's *rate* changes by ``change`` over [start, start+duration] (minimum-jerk in
  velocity), then holds; two ramps make a constant-speed leg with smooth corners.

An orbit radius R couples the turn to the yaw profile: x, y move by R (sin d - sin d0, cos d0 - cos d),
i.e. the path is a circle of radius R flown along the formation's heading x_L1 (a coordinated turn).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground.config import VehicleParams
from ground.config_file import ConfigError
from ground.kernel_cache import invalidate_on_change
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CHANNELS, KIND_STEP, KINDS, ReferenceSpec
from ground.scenario import Scenario


@njit(cache=True)
def _smooth(s: float) -> tuple[float, float, float, float]:
    """Quintic smoothstep S(s) = 10s^3 - 15s^4 + 6s^5 on [0, 1], its integral and two derivatives."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if s >= 1.0:
        return s - 0.5, 1.0, 0.0, 0.0
    s2 = s * s
    s3 = s2 * s
    integ = 2.5 * s3 * s - 3.0 * s3 * s2 + s3 * s3
    val = 10.0 * s3 - 15.0 * s3 * s + 6.0 * s3 * s2
    d1 = 30.0 * s2 - 60.0 * s3 + 30.0 * s2 * s2
    d2 = 60.0 * s - 180.0 * s2 + 120.0 * s3
    return integ, val, d1, d2


@njit(cache=True)
def evaluate(t: float, initial: np.ndarray, table: np.ndarray, orbit_radius: float, out: np.ndarray) -> None:
    """Fill out[channel, order] (order 0..2: value, rate, acceleration) of every channel at time t.

    ``table`` rows are [channel, kind, start, duration, change].
    """
    for c in range(5):
        out[c, 0] = initial[c]
        out[c, 1] = 0.0
        out[c, 2] = 0.0
    for k in range(table.shape[0]):
        c = int(table[k, 0])
        t0 = table[k, 2]
        dur = table[k, 3]
        amount = table[k, 4]
        integ, val, d1, d2 = _smooth((t - t0) / dur)
        if int(table[k, 1]) == KIND_STEP:
            out[c, 0] += amount * val
            out[c, 1] += amount * d1 / dur
            out[c, 2] += amount * d2 / (dur * dur)
        else:
            out[c, 0] += amount * dur * integ
            out[c, 1] += amount * val
            out[c, 2] += amount * d1 / dur
    if orbit_radius != 0.0:
        d, dd, ddd = out[CH_YAW, 0], out[CH_YAW, 1], out[CH_YAW, 2]
        d0 = initial[CH_YAW]
        s, co = np.sin(d), np.cos(d)
        out[CH_X, 0] += orbit_radius * (s - np.sin(d0))
        out[CH_X, 1] += orbit_radius * co * dd
        out[CH_X, 2] += orbit_radius * (co * ddd - s * dd * dd)
        out[CH_Y, 0] += orbit_radius * (np.cos(d0) - co)
        out[CH_Y, 1] += orbit_radius * s * dd
        out[CH_Y, 2] += orbit_radius * (s * ddd + co * dd * dd)


class Trajectory:
    """Samples a :class:`ReferenceSpec`; one compiled call per position-loop tick, no allocation."""

    def __init__(self, spec: ReferenceSpec) -> None:
        self.spec = spec
        self._initial = np.array([spec.x_m, spec.y_m, spec.z_m, spec.yaw_rad, spec.formation_size_m])
        rows = [
            (CHANNELS.index(s.channel), KINDS.index(s.kind), s.start_s, s.duration_s, s.change) for s in spec.segments
        ]
        self._table = np.array(rows, dtype=np.float64).reshape(len(rows), 5)
        self.out = np.zeros((5, 3))

    def sample(self, t_s: float) -> np.ndarray:
        """Return the (5, 3) array [x, y, z, yaw, L] x [value, rate, acceleration] at t_s (reused buffer)."""
        evaluate(t_s, self._initial, self._table, self.spec.orbit_radius_m, self.out)
        return self.out


def formation_size_range(trajectory: Trajectory, duration_s: float, step_s: float = 0.05) -> tuple[float, float]:
    """Smallest and largest L_d of vehicle 1's reference over the mission (sampled every ``step_s``)."""
    n = max(1, int(math.ceil(duration_s / step_s)))
    sizes = [float(trajectory.sample(min(k * step_s, duration_s))[CH_L, 0]) for k in range(n + 1)]
    return min(sizes), max(sizes)


def mission_trajectory(scenario: Scenario, vehicle: VehicleParams) -> Trajectory:
    """Vehicle 1's mission reference, refused (ConfigError naming the scenario file) unless its formation
    size L_d and the initial distance between the vehicles stay within the vehicle's formation bounds
    (``VehicleParams.formation_size_bounds_m``) over the whole mission.

    Every harness builds the mission through this function (in-process, SITL, offboard), so a scenario
    that would take the cable to its singular geometry is refused before anything flies.
    """
    lo, hi = vehicle.formation_size_bounds_m
    source = scenario.source or scenario.name
    traj = Trajectory(scenario.reference)
    ld_min, ld_max = formation_size_range(traj, scenario.duration_s)
    if not (lo <= ld_min and ld_max <= hi):
        raise ConfigError(source, "reference", f"the formation size L_d spans [{ld_min:.4g}, {ld_max:.4g}] m over "
                          f"the mission; the vehicle allows [{lo:.4g}, {hi:.4g}] m (2 quadrotor.radius_m, 2 "
                          f"upper_cable_m sin(payload.max_cable_angle_deg) in vehicle.toml)")  # fmt: skip
    start_m = math.dist(scenario.pos1_ned_m, scenario.pos2_ned_m)
    if not lo <= start_m <= hi:
        raise ConfigError(source, "initial", f"the vehicles start {start_m:.4g} m apart; the vehicle allows "
                          f"[{lo:.4g}, {hi:.4g}] m")  # fmt: skip
    return traj


invalidate_on_change(__name__)  # the njit functions above compile in other modules: see ground.kernel_cache
