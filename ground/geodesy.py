"""Geodetic (WGS-84 latitude, longitude, altitude) <-> local NED about a reference point (pure).

Why: each autopilot's EKF reports LOCAL_POSITION_NED about its own origin (GPS_GLOBAL_ORIGIN). Two
such frames are reconciled by the NED offset between their origins, which these functions compute.

Horizontal: the exact local tangent plane of the WGS-84 ellipsoid at the reference (ECEF difference
turned into north/east), so a point hundreds of metres away is placed to well below a millimetre
(the arc-vs-chord difference over 1 km is d^3 / (6 R^2) ~ 4 um). Vertical: the altitude difference
(down = ref_alt - alt), as PX4's EKF2 and ArduPilot's EKF3 define their local z, not the tangent-plane
down, which would add the earth's curvature drop d^2 / (2 R) (8 mm at 320 m). PX4's ``map_projection``
uses a sphere of 6371 km (0.06 % off WGS-84's meridian radius at 47 deg: 6 cm over 100 m); this module
is the accurate counterpart for the origin offsets. Angles in degrees, lengths in metres.
"""

from __future__ import annotations

import math

WGS84_A_M = 6378137.0  # semi-major axis
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
INVERSE_ITERATIONS = 4  # Newton steps of geodetic_from_ned: each gains ~6 orders of magnitude


def _check(lat_deg: float, lon_deg: float, alt_m: float, what: str) -> None:
    if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m)):
        raise ValueError(f"{what}: non-finite latitude/longitude/altitude ({lat_deg}, {lon_deg}, {alt_m})")
    if not (-90.0 < lat_deg < 90.0 and -180.0 <= lon_deg <= 360.0):
        raise ValueError(f"{what}: latitude {lat_deg} or longitude {lon_deg} out of range (poles excluded)")


def ecef_from_geodetic(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """Earth-centred, earth-fixed x, y, z [m] of a WGS-84 point (altitude above the ellipsoid)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)  # prime vertical radius of curvature
    return ((n + alt_m) * c * math.cos(lon), (n + alt_m) * c * math.sin(lon), (n * (1.0 - WGS84_E2) + alt_m) * s)


def ned_from_geodetic(
    lat_deg: float, lon_deg: float, alt_m: float, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float
) -> tuple[float, float, float]:
    """North, east [m] on the tangent plane at the reference and down = ref_alt - alt [m] (module docstring).

    Raises ValueError for non-finite input or a latitude at a pole.
    """
    _check(lat_deg, lon_deg, alt_m, "point")
    _check(ref_lat_deg, ref_lon_deg, ref_alt_m, "reference")
    # both points at the reference altitude: the horizontal offset must not depend on the height difference
    x, y, z = ecef_from_geodetic(lat_deg, lon_deg, ref_alt_m)
    x0, y0, z0 = ecef_from_geodetic(ref_lat_deg, ref_lon_deg, ref_alt_m)
    dx, dy, dz = x - x0, y - y0, z - z0
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    north = -sl * co * dx - sl * so * dy + cl * dz
    east = -so * dx + co * dy
    return north, east, ref_alt_m - alt_m


def geodetic_from_ned(
    north_m: float, east_m: float, down_m: float, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float
) -> tuple[float, float, float]:
    """The inverse of :func:`ned_from_geodetic`: latitude, longitude [deg], altitude [m].

    Newton's method from the first-order guess (meridian and prime-vertical radii at the reference);
    after ``INVERSE_ITERATIONS`` steps the round trip is exact to far below a micrometre at 10 km.
    """
    _check(ref_lat_deg, ref_lon_deg, ref_alt_m, "reference")
    if not (math.isfinite(north_m) and math.isfinite(east_m) and math.isfinite(down_m)):
        raise ValueError(f"non-finite NED offset ({north_m}, {east_m}, {down_m})")
    lat0 = math.radians(ref_lat_deg)
    s = math.sin(lat0)
    w = math.sqrt(1.0 - WGS84_E2 * s * s)
    m = WGS84_A_M * (1.0 - WGS84_E2) / w**3 + ref_alt_m  # meridian radius of curvature
    n = WGS84_A_M / w + ref_alt_m
    dlat_per_m, dlon_per_m = math.degrees(1.0 / m), math.degrees(1.0 / (n * math.cos(lat0)))
    lat, lon = ref_lat_deg + north_m * dlat_per_m, ref_lon_deg + east_m * dlon_per_m
    for _ in range(INVERSE_ITERATIONS):
        got_n, got_e, _d = ned_from_geodetic(lat, lon, ref_alt_m, ref_lat_deg, ref_lon_deg, ref_alt_m)
        lat += (north_m - got_n) * dlat_per_m
        lon += (east_m - got_e) * dlon_per_m
    return lat, lon, ref_alt_m - down_m
