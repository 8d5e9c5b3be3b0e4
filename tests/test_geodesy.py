"""ground.geodesy against independent formulas: meridian arc length, parallel arc, round trips."""

from __future__ import annotations

import math

import pytest

from ground.geodesy import WGS84_A_M, WGS84_E2, geodetic_from_ned, ned_from_geodetic

LAT0, LON0, ALT0 = 47.397742, 8.545594, 489.4  # PX4 SIH's default location (Zurich)


def meridian_arc_m(lat1_deg: float, lat2_deg: float, alt_m: float, n: int = 2000) -> float:
    """Arc length along a meridian at altitude ``alt_m``, by Simpson's rule on the meridian radius M(phi) + h:
    independent of the module."""
    a, b = math.radians(lat1_deg), math.radians(lat2_deg)
    h = (b - a) / n

    def radius(phi: float) -> float:
        return WGS84_A_M * (1 - WGS84_E2) / (1 - WGS84_E2 * math.sin(phi) ** 2) ** 1.5 + alt_m

    total = radius(a) + radius(b) + sum((4 if k % 2 else 2) * radius(a + k * h) for k in range(1, n))
    return total * h / 3


def test_a_point_500_m_north_is_placed_to_a_millimetre() -> None:
    lat = LAT0 + 500.0 / 111_200.0  # about 500 m
    n, e, d = ned_from_geodetic(lat, LON0, ALT0, LAT0, LON0, ALT0)
    arc = meridian_arc_m(LAT0, lat, ALT0)  # at 489 m the arc is 38 mm longer than on the ellipsoid
    # chord on the tangent plane vs arc: the difference is ~ arc^3 / (6 R^2), far below a millimetre here
    assert abs(n - arc) < 1e-3 and abs(e) < 1e-6 and d == 0.0
    assert 490.0 < n < 510.0


def test_one_metre_east_is_one_metre_and_altitude_is_the_height_difference() -> None:
    s = math.sin(math.radians(LAT0))
    n_radius = WGS84_A_M / math.sqrt(1 - WGS84_E2 * s * s) + ALT0
    dlon = math.degrees(1.0 / (n_radius * math.cos(math.radians(LAT0))))
    n, e, d = ned_from_geodetic(LAT0, LON0 + dlon, ALT0 + 2.5, LAT0, LON0, ALT0)
    assert abs(e - 1.0) < 1e-6 and abs(n) < 1e-6  # a parallel's arc of 1 m curves away by 1e-7 m
    assert d == pytest.approx(-2.5, abs=1e-12)  # 2.5 m higher is 2.5 m up: no curvature term in z


def test_the_horizontal_offset_does_not_depend_on_either_altitude() -> None:
    a = ned_from_geodetic(LAT0 + 0.002, LON0 - 0.003, 0.0, LAT0, LON0, ALT0)
    b = ned_from_geodetic(LAT0 + 0.002, LON0 - 0.003, 2000.0, LAT0, LON0, ALT0)
    assert a[0] == pytest.approx(b[0], abs=1e-9) and a[1] == pytest.approx(b[1], abs=1e-9)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (-350.0, 720.0, -40.0), (9000.0, -7000.0, 30.0)])
def test_round_trip_to_a_micrometre(offset: tuple[float, float, float]) -> None:
    lat, lon, alt = geodetic_from_ned(*offset, LAT0, LON0, ALT0)
    back = ned_from_geodetic(lat, lon, alt, LAT0, LON0, ALT0)
    assert all(abs(a - b) < 1e-6 for a, b in zip(back, offset, strict=True)), back


def test_the_offset_between_two_origins_is_antisymmetric_up_to_meridian_convergence() -> None:
    lat2, lon2, alt2 = geodetic_from_ned(120.0, -80.0, 1.5, LAT0, LON0, ALT0)
    fwd = ned_from_geodetic(lat2, lon2, alt2, LAT0, LON0, ALT0)
    rev = ned_from_geodetic(LAT0, LON0, ALT0, lat2, lon2, alt2)
    # north at the second point is turned by dlon sin(lat) (meridian convergence): the back offset is the
    # same vector in axes turned by 14 urad, so it differs by about d^2 tan(lat) / R = 3.5 mm at 144 m
    d = math.hypot(120.0, 80.0)
    bound = d * d * math.tan(math.radians(LAT0)) / WGS84_A_M
    assert fwd[2] == -rev[2] == 1.5
    assert math.hypot(fwd[0] + rev[0], fwd[1] + rev[1]) < bound
    assert math.hypot(*fwd[:2]) == pytest.approx(math.hypot(*rev[:2]), abs=1e-4)


@pytest.mark.parametrize(
    "bad", [(math.nan, LON0, ALT0), (LAT0, math.inf, ALT0), (90.0, 0.0, 0.0), (LAT0, LON0, math.nan)]
)
def test_bad_coordinates_raise(bad: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError):
        ned_from_geodetic(*bad, LAT0, LON0, ALT0)
    with pytest.raises(ValueError):
        ned_from_geodetic(LAT0, LON0, ALT0, *bad)
