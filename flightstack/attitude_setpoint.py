"""The cooperative position loop's output as an autopilot attitude setpoint (pure, no I/O).

``ycable offboard`` runs the guidance law, the UDE position channels and command conversion
(55)-(58) of :class:`~flightstack.vehicle.FlightStack`; the autopilot's attitude loop replaces
(43)/(45). This module turns (F, phi_d, theta_d) and the yaw reference into SET_ATTITUDE_TARGET's
quaternion and normalized thrust, inside the safety limits (PX4's MPC_TILTMAX_AIR, MPC_THR_MIN/MAX):

* tilt: the thrust axis of (phi_d, theta_d) is tilted back onto the MPC_TILTMAX_AIR cone, keeping
  its direction (PX4 limits the tilt the same way), so the yaw-frame acceleration keeps its heading;
* thrust (PX4, ArduPilot with GUID_OPTIONS bit 3): ``hover_thrust * F / (m_q g)``, i.e. a thrust
  curve linear in force through the hover point, clamped to [MPC_THR_MIN, MPC_THR_MAX];
* ArduPilot's default meaning: thrust is a climb-rate demand, 0.5 = hold altitude, 1 = climb at
  ``climb_up``, 0 = descend at ``climb_down``. The vertical demand is then the reference climb rate
  plus kp/kd times the altitude error (the z channel of (42) as a first-order loop); the UDE z
  channel has nothing to act on in that meaning, since the autopilot closes the vertical loop.

Any non-finite input gives the fallback: level attitude at the last finite yaw, hover thrust
(or 0.5 = hold altitude), flagged, so a NaN never reaches the autopilot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flightstack.laws import limit_tilt
from ground.config import VehicleParams
from ground.kinematics import quat_from_euler
from ground.offboard_config import OffboardConfig

THRUST_PX4 = "thrust"  # normalized collective thrust (PX4; ArduPilot with GUID_OPTIONS bit 3)
THRUST_CLIMB_RATE = "climb_rate"  # ArduPilot's default: 0.5 = no climb
CLIMB_RATE_HOLD = 0.5


@dataclass(frozen=True)
class SetpointLimits:
    """Safety limits and the thrust mapping of one vehicle."""

    tilt_max_rad: float
    thrust_min: float
    thrust_max: float
    hover_thrust: float
    meaning: str = THRUST_PX4
    climb_up_m_s: float = 2.5
    climb_down_m_s: float = 1.5

    def __post_init__(self) -> None:
        if not 0 < self.tilt_max_rad < math.pi / 2:
            raise ValueError(f"tilt_max_rad must be in (0, pi/2), got {self.tilt_max_rad}")
        if not 0 <= self.thrust_min < self.hover_thrust < self.thrust_max <= 1:
            raise ValueError("need 0 <= thrust_min < hover_thrust < thrust_max <= 1")
        if self.meaning not in (THRUST_PX4, THRUST_CLIMB_RATE):
            raise ValueError(f"unknown thrust meaning {self.meaning!r}")
        if not (self.climb_up_m_s > 0 and self.climb_down_m_s > 0):
            raise ValueError("climb rates must be > 0")

    @classmethod
    def from_config(cls, ocfg: OffboardConfig, vehicle: VehicleParams, meaning: str) -> SetpointLimits:
        """The limits ``configs/offboard.toml`` sets for ``vehicle`` under the thrust ``meaning``."""
        return cls(ocfg.tilt_max_rad, ocfg.thrust_min, ocfg.thrust_max, ocfg.hover_thrust_for(vehicle), meaning,
                   ocfg.climb_rate_up_m_s, ocfg.climb_rate_down_m_s)  # fmt: skip


@dataclass
class AttitudeSetpoint:
    """What goes into SET_ATTITUDE_TARGET (q = w, x, y, z), plus what was done to it."""

    q: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    thrust: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    tilt_limited: bool = False
    thrust_limited: bool = False
    fallback: bool = False


def collective_thrust(force_n: float, mass_kg: float, g: float, lim: SetpointLimits) -> tuple[float, bool]:
    """Normalized thrust for ``force_n`` through the hover point, clamped; (thrust, was_limited)."""
    raw = lim.hover_thrust * force_n / (mass_kg * g)
    out = min(max(raw, lim.thrust_min), lim.thrust_max)
    return out, out != raw


def climb_rate_thrust(climb_rate_up_m_s: float, lim: SetpointLimits) -> tuple[float, bool]:
    """ArduPilot's climb-rate meaning: 0.5 + 0.5 * rate / (max up or max down), clamped to 0..1."""
    if climb_rate_up_m_s >= 0:
        raw = CLIMB_RATE_HOLD + CLIMB_RATE_HOLD * climb_rate_up_m_s / lim.climb_up_m_s
    else:
        raw = CLIMB_RATE_HOLD + CLIMB_RATE_HOLD * climb_rate_up_m_s / lim.climb_down_m_s
    out = min(max(raw, 0.0), 1.0)
    return out, out != raw


def attitude_setpoint(
    force_n: float,
    phi_d: float,
    theta_d: float,
    psi_d: float,
    climb_rate_up_m_s: float,
    mass_kg: float,
    g: float,
    lim: SetpointLimits,
    out: AttitudeSetpoint,
) -> AttitudeSetpoint:
    """Fill ``out`` from (55)-(58)'s F, phi_d, theta_d, the yaw reference and the climb demand."""
    values = (force_n, phi_d, theta_d, psi_d) + ((climb_rate_up_m_s,) if lim.meaning == THRUST_CLIMB_RATE else ())
    if not all(math.isfinite(v) for v in values):
        yaw = psi_d if math.isfinite(psi_d) else out.yaw_rad
        yaw = math.atan2(math.sin(yaw), math.cos(yaw)) if math.isfinite(yaw) else 0.0
        out.roll_rad, out.pitch_rad, out.yaw_rad = 0.0, 0.0, yaw
        out.thrust = lim.hover_thrust if lim.meaning == THRUST_PX4 else CLIMB_RATE_HOLD
        out.q[:] = quat_from_euler(0.0, 0.0, yaw)
        out.fallback, out.tilt_limited, out.thrust_limited = True, False, False
        return out
    phi, theta, out.tilt_limited = limit_tilt(phi_d, theta_d, lim.tilt_max_rad)
    if lim.meaning == THRUST_PX4:
        out.thrust, out.thrust_limited = collective_thrust(force_n, mass_kg, g, lim)
    else:
        out.thrust, out.thrust_limited = climb_rate_thrust(climb_rate_up_m_s, lim)
    yaw = math.atan2(math.sin(psi_d), math.cos(psi_d))
    out.roll_rad, out.pitch_rad, out.yaw_rad = phi, theta, yaw
    out.q[:] = quat_from_euler(phi, theta, yaw)
    out.fallback = False
    return out
