"""Tests of the HIL messages the plant sends PX4 (:mod:`mavlink_bridge.hil`): HIL_SENSOR's fields_updated bits and
values, HIL_GPS's wire units and course over ground, HIL_STATE_QUATERNION's position about a given home; each
checked on the bytes, after a MAVLink v2 pack and parse."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from ground.geodesy import geodetic_from_ned
from mavlink_bridge.hil import hil_gps, hil_sensor_full, hil_state_quaternion

ACCEL_GYRO_BITS = sum(1 << b for b in range(6))  # xacc..zgyro
MAG_BITS = sum(1 << b for b in (6, 7, 8))  # xmag, ymag, zmag
BARO_BITS = sum(1 << b for b in (9, 11, 12))  # abs_pressure, pressure_alt, temperature (not diff_pressure, bit 10)


def wire(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """The message as PX4 receives it: packed to MAVLink v2 bytes and parsed back."""
    buf = msg.pack(mavlink.MAVLink(None, srcSystem=1, srcComponent=1))
    parsed = mavlink.MAVLink(None).parse_buffer(buf)
    assert parsed is not None and len(parsed) == 1
    out = parsed[0]
    assert out.get_type() == msg.get_type()
    return out


def f32(v: float) -> float:
    """A value as a MAVLink float field carries it."""
    return float(np.float32(v))


# -- HIL_SENSOR ----------------------------------------------------------------------------------------------------

ACCEL = np.array([0.123456789, -0.5, -9.80665])
GYRO = np.array([0.01, -0.0234567, 1.5])
MAG = np.array([0.0137983, -0.2152629, 0.4333615])
BARO = (954.321987, 488.123, 11.828)


def test_sensor_imu_only_fields() -> None:
    """With neither magnetometer nor barometer sample, only the six IMU bits are set: PX4 must not take the zeros
    in the mag and baro fields as a measurement."""
    m = wire(hil_sensor_full(1000, ACCEL, GYRO, None, None))
    assert m.fields_updated == 0b111111 == ACCEL_GYRO_BITS
    assert (m.xmag, m.ymag, m.zmag, m.abs_pressure, m.pressure_alt, m.temperature) == (0.0,) * 6


def test_sensor_mag_bits() -> None:
    """A magnetometer sample adds bits 6-8 and nothing else."""
    m = wire(hil_sensor_full(1000, ACCEL, GYRO, MAG, None))
    assert m.fields_updated == ACCEL_GYRO_BITS | MAG_BITS


def test_sensor_baro_bits() -> None:
    """A barometer sample adds bits 9 (abs pressure), 11 (pressure altitude) and 12 (temperature); bit 10
    (differential pressure, an airspeed sensor) stays clear."""
    m = wire(hil_sensor_full(1000, ACCEL, GYRO, None, BARO))
    assert m.fields_updated == ACCEL_GYRO_BITS | BARO_BITS
    assert not m.fields_updated & (1 << 10)


def test_sensor_values_round_trip() -> None:
    """Every value lands in its own field (no axis or field swapped) to float32 precision, with the time stamp,
    sensor id 0 (the one PX4's lockstep follows) and all bits set when both samples are given."""
    t_us = 123_456_789_012
    m = wire(hil_sensor_full(t_us, ACCEL, GYRO, MAG, BARO))
    assert m.time_usec == t_us and m.id == 0
    assert m.fields_updated == ACCEL_GYRO_BITS | MAG_BITS | BARO_BITS
    got = [m.xacc, m.yacc, m.zacc, m.xgyro, m.ygyro, m.zgyro, m.xmag, m.ymag, m.zmag]
    assert got == [f32(v) for v in (*ACCEL, *GYRO, *MAG)]
    assert (m.abs_pressure, m.pressure_alt, m.temperature) == tuple(f32(v) for v in BARO)
    assert m.diff_pressure == 0.0


# -- HIL_GPS -------------------------------------------------------------------------------------------------------


def gps_msg(
    vel: tuple[float, float, float], lat: float = 47.3977421, lon: float = 8.5455938, alt: float = 489.5
) -> mavlink.MAVLink_message:
    """HIL_GPS of a 3D fix with 16 satellites, eph 0.4 m, epv 0.6 m, as parsed off the wire."""
    return wire(hil_gps(5_000_000, lat, lon, alt, np.array(vel), 0.4, 0.6, 3, 16))


def test_gps_wire_units() -> None:
    """HIL_GPS units on the wire: lat/lon 1e-7 deg, alt mm, eph/epv cm, velocities cm/s, ground speed cm/s."""
    m = gps_msg((1.234, -0.5, 0.25))
    assert (m.lat, m.lon, m.alt) == (473977421, 85455938, 489500)
    assert (m.eph, m.epv) == (40, 60)
    assert (m.vn, m.ve, m.vd) == (123, -50, 25)
    assert m.vel == round(math.hypot(1.234, -0.5) * 100.0) == 133
    assert (m.fix_type, m.satellites_visible, m.time_usec) == (3, 16, 5_000_000)


def test_gps_negative_coordinates() -> None:
    """A south-west home gives negative lat/lon on the wire (signed int32), rounded to the nearest 1e-7 deg."""
    m = gps_msg((0.0, 0.0, 0.0), lat=-33.85678946, lon=-70.64827351, alt=-12.3456)
    assert (m.lat, m.lon, m.alt) == (-338567895, -706482735, -12346)


def test_gps_cog_unknown_at_rest() -> None:
    """Hardly moving (below 0.1 m/s horizontally), the course over ground is unknown (65535), also when climbing."""
    assert gps_msg((0.0, 0.0, 0.0)).cog == 65535
    assert gps_msg((0.05, -0.05, -2.0)).cog == 65535


@pytest.mark.parametrize(
    ("vn", "ve", "cog"), [(0.0, 1.0, 9000), (1.0, 0.0, 0), (0.0, -1.0, 27000), (-1.0, 0.0, 18000), (1.0, 1.0, 4500)]
)
def test_gps_cog_direction(vn: float, ve: float, cog: int) -> None:
    """The course over ground is the heading of the horizontal velocity, cdeg clockwise from north in [0, 36000)."""
    assert gps_msg((vn, ve, 0.3)).cog == cog


# -- HIL_STATE_QUATERNION -------------------------------------------------------------------------------------------


def test_state_quaternion_about_a_given_home() -> None:
    """With a home given, the ground-truth position is the WGS-84 point of the NED offset about it: 100 m north
    of a home lands within 1e-7 deg (the wire's resolution) of geodetic_from_ned, not on PX4's default home."""
    home = (-33.8688, 151.2093, 58.0)
    pos = np.array([100.0, 0.0, -2.0])
    zero = np.zeros(3)
    m = wire(hil_state_quaternion(42, pos, zero, zero, zero, zero, home=home))
    lat, lon, alt = geodetic_from_ned(100.0, 0.0, -2.0, *home)
    assert abs(m.lat * 1e-7 - lat) <= 1e-7
    assert abs(m.lon * 1e-7 - lon) <= 1e-7
    assert m.alt == round(alt * 1000.0) == 60000
    assert lat > home[0]  # north is towards higher latitude, also in the southern hemisphere


def test_state_quaternion_home_differs_from_spherical_default() -> None:
    """At PX4's default home itself, the WGS-84 mapping of 100 m north differs from the spherical default (the
    meridian radius at 47 deg is ~11 km shorter than the equatorial one): the home argument is not ignored."""
    home = (47.397742, 8.545594, 488.0)
    pos, zero = np.array([100.0, 0.0, 0.0]), np.zeros(3)
    exact = wire(hil_state_quaternion(0, pos, zero, zero, zero, zero, home=home))
    lat, _, _ = geodetic_from_ned(100.0, 0.0, 0.0, *home)
    assert abs(exact.lat * 1e-7 - lat) <= 1e-7
    spherical = wire(hil_state_quaternion(0, pos, zero, zero, zero, zero))
    assert abs(spherical.lat - exact.lat) >= 10  # ~1.6e-6 deg apart
