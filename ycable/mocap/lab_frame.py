"""PX4 SIH ground truth (HIL_STATE_QUATERNION) -> one sample in the lab frame (pure).

What PX4 v1.16 sends (src/modules/mavlink/streams/HIL_STATE_QUATERNION.hpp): ``lat``/``lon`` in
1e-7 deg and ``alt`` in mm, each a double/float *truncated* to an integer; ``vx``/``vy``/``vz`` in cm/s
(truncated, NED at the vehicle); ``attitude_quaternion`` body FRD -> local NED (w, x, y, z);
``time_usec`` is left 0. Truncation biases each value by half a step towards zero (1.1 cm north,
0.75 cm east at 47 deg), so the decoder adds half a step back: the mean error is then zero and the
worst case half a step. The lab frame is NED about one origin: north/east on the WGS-84 tangent plane
there, down = origin altitude - altitude (ground/geodesy.py). The attitude and velocity are those of
the NED frame at the vehicle; between two points 1 km apart the tangent planes turn by 0.16 mrad, far
below a mocap's angle noise, so they are used as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from ground.geodesy import ned_from_geodetic
from ground.mocap_config import LabOrigin

QUAT_NORM_TOLERANCE = 1e-3  # |q| this far from 1 is no attitude (PX4 sends float32, normalised)
E7 = 1e-7  # deg per unit of lat/lon
MM = 1e-3  # m per unit of alt
CM_S = 1e-2  # m/s per unit of vx/vy/vz


class BadTruth(ValueError):
    """A truth sample that must not be forwarded (non-finite, out of range, no attitude)."""


@dataclass(frozen=True)
class Truth:
    """The fields of one HIL_STATE_QUATERNION, in its units."""

    lat_e7: int
    lon_e7: int
    alt_mm: int
    q_wxyz: tuple[float, float, float, float]
    vel_cm_s: tuple[int, int, int]
    rates_rad_s: tuple[float, float, float]

    @classmethod
    def from_message(cls, m: Any) -> Truth:
        """From a pymavlink HIL_STATE_QUATERNION (any object with its field names)."""
        q = tuple(float(x) for x in m.attitude_quaternion)
        if len(q) != 4:
            raise BadTruth(f"attitude_quaternion has {len(q)} elements")
        return cls(int(m.lat), int(m.lon), int(m.alt), q, (int(m.vx), int(m.vy), int(m.vz)),  # type: ignore[arg-type]
                   (float(m.rollspeed), float(m.pitchspeed), float(m.yawspeed)))  # fmt: skip


@dataclass(frozen=True)
class LabSample:
    """One vehicle's pose and velocity in the lab frame (NED about the lab origin)."""

    pos_ned_m: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]  # body FRD -> lab NED
    vel_ned_m_s: tuple[float, float, float]
    rates_rad_s: tuple[float, float, float]  # body FRD


def untruncate(value: int, step: float) -> float:
    """The unbiased value of a C cast that truncated towards zero: half a step back outwards.

    A 0 came from anywhere in (-step, step) and stays 0.
    """
    if value == 0:
        return 0.0
    return (value + math.copysign(0.5, value)) * step


def lab_sample(truth: Truth, origin: LabOrigin) -> LabSample:
    """The truth in the lab frame; raises :class:`BadTruth` for anything that must not reach an EKF."""
    values = (*truth.q_wxyz, *truth.rates_rad_s)
    if not all(math.isfinite(v) for v in values):
        raise BadTruth(f"non-finite attitude or rates {values}")
    norm = math.sqrt(sum(c * c for c in truth.q_wxyz))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise BadTruth(f"quaternion norm {norm:.6f} is not 1 (no attitude yet?)")
    lat, lon, alt = untruncate(truth.lat_e7, E7), untruncate(truth.lon_e7, E7), untruncate(truth.alt_mm, MM)
    if truth.lat_e7 == 0 and truth.lon_e7 == 0:
        raise BadTruth("latitude and longitude both 0: no global ground truth yet")
    try:
        pos = ned_from_geodetic(lat, lon, alt, origin.lat_deg, origin.lon_deg, origin.alt_m)
    except ValueError as exc:
        raise BadTruth(str(exc)) from exc
    q = tuple(c / norm for c in truth.q_wxyz)
    vel = tuple(untruncate(v, CM_S) for v in truth.vel_cm_s)
    return LabSample(pos, q, vel, truth.rates_rad_s)  # type: ignore[arg-type]
