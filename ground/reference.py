"""Vehicle 1's global reference as data: the channels, segment kinds and the spec a scenario file holds.

The flight stack's :class:`flightstack.trajectory.Trajectory` samples a :class:`ReferenceSpec`; the
scenario loader builds one. Both need the same vocabulary, so it lives here, below both.
"""

from __future__ import annotations

from dataclasses import dataclass

CHANNELS = ("x", "y", "z", "yaw", "formation_size")
CH_X, CH_Y, CH_Z, CH_YAW, CH_L = range(5)
KIND_STEP, KIND_RAMP = 0, 1
KINDS = ("step", "ramp")


@dataclass(frozen=True)
class Segment:
    channel: str
    kind: str
    start_s: float
    duration_s: float
    change: float


@dataclass(frozen=True)
class ReferenceSpec:
    """Vehicle 1's global reference as data (from the scenario file)."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    formation_size_m: float
    orbit_radius_m: float = 0.0
    segments: tuple[Segment, ...] = ()
