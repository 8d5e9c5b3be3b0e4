"""Vehicle 1's reference source: the onboard mission, or a commanded hold / take-off / land, or an
offboard stream, plus the formation commands (size L_d and formation yaw), all kept C2-smooth.

Pure logic, like PX4's commander and flight-task split: it decides what the global reference (29)-(31)
is; the FlightStack only samples it (``sample(t) -> (5, 3)``, the Trajectory interface). Every change
starts a quintic from the current value, rate and acceleration to the target at rest, timed so that
the configured rate and acceleration limits hold, so xi_1d'', L_d'' and delta_d'' never jump.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np

from flightstack.external_reference import ExternalReference
from flightstack.trajectory import Trajectory
from ground.config import VehicleParams
from ground.reference import CH_L, CH_X, CH_Y, CH_YAW, CH_Z

PEAK_RATE = 1.875  # a quintic rest-to-rest move of size d over T peaks at 1.875 d/T ...
PEAK_ACC = 5.7735  # ... and at 5.7735 d/T^2 in acceleration
_DEFAULT_FORMATION_M = VehicleParams().formation_size_bounds_m


class Mode(Enum):
    MISSION = "mission"  # the scenario's onboard reference
    HOLD = "hold"
    TAKEOFF = "takeoff"
    LAND = "land"
    OFFBOARD = "offboard"


@dataclass(frozen=True)
class CommandLimits:
    """Rate and acceleration limits of commanded changes (parameters FORM_* and MPC_*), and the formation
    sizes a command may ask for: the vehicle's bounds (``for_vehicle``; the defaults are those of the
    default ``VehicleParams``)."""

    size_rate_m_s: float = 0.05
    size_acc_m_s2: float = 0.05
    yaw_rate_rad_s: float = 0.2
    yaw_acc_rad_s2: float = 0.2
    climb_rate_m_s: float = 0.5
    climb_acc_m_s2: float = 0.5
    min_formation_m: float = _DEFAULT_FORMATION_M[0]
    max_formation_m: float = _DEFAULT_FORMATION_M[1]
    ground_z_m: float = 0.0

    @classmethod
    def for_vehicle(cls, vehicle: VehicleParams) -> CommandLimits:
        """The default rates with the formation bounds of ``vehicle`` (vehicle.toml)."""
        lo, hi = vehicle.formation_size_bounds_m
        return replace(cls(), min_formation_m=lo, max_formation_m=hi)


class Quintic:
    """p(t) on [t0, t0 + T] from (p0, v0, a0) to (p1, 0, 0); constant p1 afterwards."""

    def __init__(self, t0: float, p0: float, v0: float, a0: float, p1: float, duration: float) -> None:
        self.t0, self.T, self.p1 = t0, max(duration, 1e-6), p1
        T = self.T
        d = p1 - p0
        # standard quintic coefficients with zero final rate and acceleration
        self.c = (
            p0,
            v0,
            0.5 * a0,
            (20 * d - (12 * v0) * T - (3 * a0) * T * T) / (2 * T**3),
            (-30 * d + (16 * v0) * T + (3 * a0) * T * T) / (2 * T**4),
            (12 * d - (6 * v0) * T - a0 * T * T) / (2 * T**5),
        )

    def eval(self, t: float) -> tuple[float, float, float]:
        s = t - self.t0
        if s >= self.T:
            return self.p1, 0.0, 0.0
        s = max(s, 0.0)
        c0, c1, c2, c3, c4, c5 = self.c
        p = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
        v = c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))
        a = 2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))
        return p, v, a


def move_duration(distance: float, v0: float, rate: float, acc: float) -> float:
    """A quintic duration that respects the rate and acceleration limits for a rest-like start."""
    d = abs(distance) + abs(v0) * 1.0
    return max(PEAK_RATE * d / rate, math.sqrt(PEAK_ACC * d / acc), 0.5)


class Commander:
    """Vehicle 1's reference with command overrides; ``sample`` is called once per position tick."""

    def __init__(self, mission: Trajectory, limits: CommandLimits | None = None, offboard_timeout_s: float = 0.5):
        self.mission = mission
        self.spec = mission.spec
        self.limits = limits or CommandLimits()
        self.offboard = ExternalReference(mission, offboard_timeout_s)
        self.mode = Mode.MISSION
        self.out = np.zeros((5, 3))
        self._moves: dict[int, Quintic] = {}  # channel -> active override
        self._size: Quintic | None = None
        self._yaw_offset: Quintic | None = None
        self._last = np.zeros((5, 3))
        self._t = 0.0

    # -- commands (each returns (accepted, reason)) -----------------------------------------------
    def hold(self, t: float) -> tuple[bool, str]:
        """Freeze x, y, z, yaw where the reference is now (smoothly, from its current rates)."""
        self._override(t, {ch: self._last[ch, 0] + self._stop_distance(ch) for ch in (CH_X, CH_Y, CH_Z, CH_YAW)})
        self.mode = Mode.HOLD
        return True, "holding"

    def takeoff(self, t: float, altitude_m: float) -> tuple[bool, str]:
        if not (math.isfinite(altitude_m) and altitude_m > 0):
            return False, f"take-off altitude must be > 0 m, got {altitude_m}"
        self.hold(t)
        self._move(t, CH_Z, -altitude_m, self.limits.climb_rate_m_s, self.limits.climb_acc_m_s2)
        self.mode = Mode.TAKEOFF
        return True, f"taking off to {altitude_m:g} m"

    def land(self, t: float) -> tuple[bool, str]:
        self.hold(t)
        self._move(t, CH_Z, self.limits.ground_z_m, self.limits.climb_rate_m_s, self.limits.climb_acc_m_s2)
        self.mode = Mode.LAND
        return True, "landing"

    def set_formation_size(self, t: float, size_m: float) -> tuple[bool, str]:
        lim = self.limits
        if not (math.isfinite(size_m) and lim.min_formation_m <= size_m <= lim.max_formation_m):
            return False, (f"formation size must be in [{lim.min_formation_m:.4g}, {lim.max_formation_m:.4g}] m "
                           f"(vehicle.toml), got {size_m}")  # fmt: skip
        p, v, a = self._last[CH_L]
        T = move_duration(size_m - p, v, lim.size_rate_m_s, lim.size_acc_m_s2)
        self._size = Quintic(t, p, v, a, size_m, T)
        return True, f"formation size -> {size_m:g} m over {T:.1f} s"

    def set_formation_yaw(self, t: float, yaw_rad: float) -> tuple[bool, str]:
        if not math.isfinite(yaw_rad):
            return False, "formation yaw must be finite"
        if self.mode == Mode.OFFBOARD:
            return False, "the offboard stream owns the yaw"
        if self.mode == Mode.MISSION:
            self.hold(t)
        p, v, _ = self._last[CH_YAW]
        target = p + math.remainder(yaw_rad - p, 2 * math.pi)
        self._move(t, CH_YAW, target, self.limits.yaw_rate_rad_s, self.limits.yaw_acc_rad_s2)
        return True, f"formation yaw -> {math.degrees(yaw_rad):.1f} deg"

    def offboard_setpoint(self, t: float, *args: object) -> bool:
        """A SET_POSITION_TARGET_LOCAL_NED setpoint (see ExternalReference.update); switches to OFFBOARD."""
        ok = self.offboard.update(t, *args)  # type: ignore[arg-type]
        if ok:
            self.mode = Mode.OFFBOARD
        return ok

    # -- the reference ------------------------------------------------------------------------------
    def sample(self, t: float) -> np.ndarray:
        base = self.offboard.sample(t) if self.mode == Mode.OFFBOARD else self.mission.sample(t)
        out = self.out
        out[:] = base
        if self.mode in (Mode.HOLD, Mode.TAKEOFF, Mode.LAND):
            for ch, q in self._moves.items():
                out[ch] = q.eval(t)
        if self._size is not None:
            out[CH_L] = self._size.eval(t)
        self._last[:] = out
        self._t = t
        return out

    def _stop_distance(self, ch: int) -> float:
        """Where a channel coasting at its current rate would come to rest smoothly (half a second)."""
        return 0.25 * self._last[ch, 1]

    def _override(self, t: float, targets: dict[int, float]) -> None:
        self._moves = {}
        for ch, target in targets.items():
            p, v, a = self._last[ch]
            self._moves[ch] = Quintic(t, p, v, a, target, 0.5)

    def _move(self, t: float, ch: int, target: float, rate: float, acc: float) -> None:
        p, v, a = self._last[ch]
        self._moves[ch] = Quintic(t, p, v, a, target, move_duration(target - p, v, rate, acc))
