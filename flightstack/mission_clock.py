"""Vehicle 1's reference in an offboard flight: the scenario's trajectory, anchored and started live.

On a real vehicle the mission cannot assume where the vehicle is or when the formation is ready, so
``ycable offboard`` flies the scenario's reference (29)-(31) relative to vehicle 1's position when it
takes control (x, y, z are shifted by that position minus the reference's start; yaw, L_d and all
rates stay as the scenario has them) and holds the reference's start until both vehicles are in
OFFBOARD, then runs the mission clock. In SITL the vehicles start at the scenario's initial
positions, so the shift is the few millimetres the autopilot's hold drifted.
"""

from __future__ import annotations

import math

import numpy as np

from flightstack.trajectory import Trajectory
from ground.reference import CH_X, CH_Z


class MissionClock:
    """A ``sample(t)`` source for vehicle 1's FlightStack (like Trajectory and Commander)."""

    def __init__(self, trajectory: Trajectory, duration_s: float) -> None:
        self.trajectory = trajectory
        self.duration_s = duration_s
        self.t0_s: float | None = None
        self.offset_ned_m = np.zeros(3)
        self.out = np.zeros((5, 3))

    @property
    def started(self) -> bool:
        return self.t0_s is not None

    def anchor(self, pos_ned_m: np.ndarray) -> None:
        """Shift the reference so that its start is ``pos_ned_m`` (only before the mission runs)."""
        if self.started:
            return
        start = self.trajectory.sample(0.0)
        self.offset_ned_m[:] = np.asarray(pos_ned_m, dtype=float) - start[CH_X : CH_Z + 1, 0]

    def start(self, t_s: float) -> None:
        if not self.started and math.isfinite(t_s):
            self.t0_s = float(t_s)

    def mission_time(self, t_s: float) -> float:
        """Seconds into the mission (0 until it starts)."""
        return 0.0 if self.t0_s is None else max(0.0, t_s - self.t0_s)

    def finished(self, t_s: float) -> bool:
        return self.started and self.mission_time(t_s) >= self.duration_s

    def sample(self, t_s: float) -> np.ndarray:
        """The (5, 3) reference at controller time ``t_s`` (reused buffer)."""
        self.out[:] = self.trajectory.sample(self.mission_time(t_s))
        self.out[CH_X : CH_Z + 1, 0] += self.offset_ned_m
        return self.out
