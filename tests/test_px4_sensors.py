"""Tests of :mod:`sim_plant.px4_sensors`: the ISA barometer, the WMM field, the magnetometer geometry, the IMU and
GPS error models (their statistics, determinism and the formation-wide common error) and the sensor rates."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ground.geodesy import ned_from_geodetic
from ground.kinematics import rot_body_to_ned
from ground.px4_sim_config import ImuNoise, Px4SimConfig, load_px4_sim
from sim_plant.px4_sensors import Px4Sensors, isa_altitude_m, isa_pressure_pa, wmm_field_ned_gauss

DT_S = 0.004  # the HIL exchange period at configs/gains.toml attitude_hz = 250
HOME = (47.397742, 8.545594, 488.0)  # PX4's default SITL home (Zurich)
R_AIR = 287.053  # J/(kg K), specific gas constant of dry air (ISA)
G0 = 9.80665  # m/s^2, standard gravity


def quiet_inertial(noise: ImuNoise) -> ImuNoise:
    """The same white noise without bias: no random walk, no turn-on bias."""
    return replace(noise, random_walk=0.0, turn_on_bias=0.0)


def sample_run(sensors: Px4Sensors, steps: int) -> list[np.ndarray]:
    """Every output of ``steps`` exchange steps (IMU, mag, baro, GPS each step), copied out of the reused buffers."""
    rot = np.zeros((3, 3))
    rot_body_to_ned(0.1, -0.2, 0.3, rot)
    out: list[np.ndarray] = []
    for k in range(steps):
        acc, gyr = sensors.imu(np.array([0.0, 0.0, -9.8]), np.array([0.01, 0.02, 0.03 * k]))
        out += [acc.copy(), gyr.copy(), sensors.mag(rot).copy()]
        b = sensors.baro(-1.0)
        out.append(np.array([b.abs_pressure_hpa, b.pressure_alt_m, b.temperature_c]))
        g = sensors.gps(np.array([1.0, 2.0, -3.0]), np.array([0.5, 0.0, 0.0]))
        out.append(np.array([g.lat_deg, g.lon_deg, g.alt_m, *g.vel_ned_m_s]))
    return out


# -- ISA ---------------------------------------------------------------------------------------------------------


def test_isa_sea_level_pressure() -> None:
    """The ISA's defining sea-level pressure is 101325 Pa; the barometer's reference must be exactly that."""
    assert isa_pressure_pa(0.0) == pytest.approx(101325.0, abs=1e-9)
    assert isa_altitude_m(101325.0) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(("alt_m", "p_pa"), [(1000.0, 89874.57), (2000.0, 79495.22), (3000.0, 70108.55)])
def test_isa_pressure_matches_published_table(alt_m: float, p_pa: float) -> None:
    """Published ISA (ICAO standard atmosphere) pressures: catches a wrong lapse rate, base temperature or exponent."""
    assert isa_pressure_pa(alt_m) == pytest.approx(p_pa, rel=2e-6)


def test_isa_round_trip_to_a_millimetre() -> None:
    """isa_altitude_m inverts isa_pressure_pa to 1 mm from -100 m to 3000 m, so the pressure altitude PX4 gets
    is the true altitude when the pressure is noiseless."""
    for alt in np.linspace(-100.0, 3000.0, 311):
        assert isa_altitude_m(isa_pressure_pa(float(alt))) == pytest.approx(float(alt), abs=1e-3)


def test_isa_pressure_gradient_is_hydrostatic() -> None:
    """Near 500 m the pressure falls by rho g, about 11.5 Pa per metre (the ideal gas at the ISA temperature),
    which is what makes a 1 Pa baro noise a ~9 cm altitude noise."""
    alt, h = 500.0, 0.5
    slope = (isa_pressure_pa(alt + h) - isa_pressure_pa(alt - h)) / (2.0 * h)
    temp_k = 288.15 - 0.0065 * alt
    rho = isa_pressure_pa(alt) / (R_AIR * temp_k)
    assert slope == pytest.approx(-rho * G0, rel=1e-3)
    assert -12.5 < slope < -11.0


def test_baro_sample_noiseless() -> None:
    """A noiseless barometer at 12 m above the home reads the ISA pressure (hPa) at home altitude + 12 m, that
    altitude as pressure altitude, and the ISA temperature lapse from the configured sea-level temperature."""
    cfg = Px4SimConfig().noiseless()
    s = Px4Sensors(cfg, 0, DT_S)
    b = s.baro(-12.0)
    alt = HOME[2] + 12.0
    assert b.abs_pressure_hpa == pytest.approx(isa_pressure_pa(alt) / 100.0, rel=1e-12)
    assert b.pressure_alt_m == pytest.approx(alt, abs=1e-6)
    assert b.temperature_c == pytest.approx(15.0 - 6.5e-3 * alt, abs=1e-9)


# -- magnetic field ------------------------------------------------------------------------------------------------


def test_wmm_field_at_zurich_matches_published_values() -> None:
    """The WMM at PX4's default home (Zurich, 2027): total intensity ~0.48 gauss, inclination ~63.5 deg down,
    declination ~3.7 deg east (NOAA's published values); a units or axis-order error would fall outside."""
    f = wmm_field_ned_gauss(*HOME, 2026.97)
    total = float(np.linalg.norm(f))
    inclination = math.degrees(math.atan2(f[2], math.hypot(f[0], f[1])))
    declination = math.degrees(math.atan2(f[1], f[0]))
    assert 0.45 < total < 0.51
    assert 60.0 < inclination < 67.0
    assert 1.0 < declination < 6.0


def test_mag_in_an_east_facing_body() -> None:
    """Yawed 90 deg, the body's x axis points east and its y axis south: the magnetometer reads the field's east
    component on x, minus its north component on y, the down component on z (NED-to-body rotation, not body-to-NED)."""
    s = Px4Sensors(Px4SimConfig().noiseless(), 0, DT_S)
    rot = np.zeros((3, 3))
    rot_body_to_ned(0.0, 0.0, math.pi / 2.0, rot)
    n, e, d = s.field_ned_gauss
    m = s.mag(rot)
    assert m[0] == pytest.approx(e, abs=1e-12)
    assert m[1] == pytest.approx(-n, abs=1e-12)
    assert m[2] == pytest.approx(d, abs=1e-12)
    assert abs(n) > 0.1  # the north component is large enough that a sign error shows


# -- IMU -----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["accel", "gyro"])
def test_imu_white_noise_std(which: str) -> None:
    """Without bias, the IMU sample's std per axis is noise_density * sqrt(1 / dt) (a density in units per
    sqrt(Hz) sampled at 1/dt), within 3 % over 20000 steps (the sampling error is ~0.3 %)."""
    base = Px4SimConfig()
    cfg = replace(base, accel=quiet_inertial(base.accel), gyro=quiet_inertial(base.gyro))
    s = Px4Sensors(cfg, 0, DT_S)
    steps = 20000
    samples = np.empty((steps, 3))
    truth_a, truth_g = np.array([0.3, -0.2, -9.8]), np.array([0.1, 0.2, -0.3])
    for k in range(steps):
        acc, gyr = s.imu(truth_a, truth_g)
        samples[k] = acc - truth_a if which == "accel" else gyr - truth_g
    density = getattr(cfg, which).noise_density
    expected = density * math.sqrt(1.0 / DT_S)
    std = samples.std(axis=0, ddof=1)
    np.testing.assert_allclose(std, expected, rtol=0.03)
    np.testing.assert_allclose(samples.mean(axis=0), 0.0, atol=5.0 * expected / math.sqrt(steps))


@pytest.mark.parametrize("which", ["accel", "gyro"])
def test_imu_turn_on_bias_std_across_seeds(which: str) -> None:
    """The turn-on bias is drawn once per run with std turn_on_bias per axis: across 300 seeds (900 draws) its
    std is within 15 % of the configured value (the sampling error is ~2.4 %). Gazebo Classic's IMU has none, so
    the defaults are 0: a non-zero one is set here."""
    base = Px4SimConfig()
    base = replace(base, **{which: replace(getattr(base, which), turn_on_bias=0.2 if which == "accel" else 0.01)})
    biases = np.array([getattr(Px4Sensors(replace(base, seed=seed), 0, DT_S), which).bias for seed in range(300)])
    expected = getattr(base, which).turn_on_bias
    assert float(biases.std(ddof=1)) == pytest.approx(expected, rel=0.15)


# -- determinism ------------------------------------------------------------------------------------------------


def test_same_seed_same_samples_bit_for_bit() -> None:
    """Two sensor sets from equal configs and the same vehicle give bit-identical IMU, mag, baro and GPS
    sequences: a rerun of a scenario must reproduce PX4's input exactly."""
    a = sample_run(Px4Sensors(Px4SimConfig(), 1, DT_S), 50)
    b = sample_run(Px4Sensors(Px4SimConfig(), 1, DT_S), 50)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)


def test_different_seed_different_samples() -> None:
    """A different seed gives different sensor errors in every stream (IMU, mag, baro, GPS)."""
    a = sample_run(Px4Sensors(Px4SimConfig(seed=1), 0, DT_S), 5)
    b = sample_run(Px4Sensors(Px4SimConfig(seed=2), 0, DT_S), 5)
    for x, y in zip(a, b, strict=True):
        assert not np.array_equal(x, y)


# -- GPS -----------------------------------------------------------------------------------------------------------


def test_two_vehicles_share_the_common_gps_error_only() -> None:
    """Vehicles 0 and 1 draw the same formation-wide GPS error (bit for bit, every fix) but their own errors differ:
    the formation sees only the own error in their relative position."""
    cfg = Px4SimConfig()
    s0, s1 = Px4Sensors(cfg, 0, DT_S), Px4Sensors(cfg, 1, DT_S)
    pos, vel = np.zeros(3), np.zeros(3)
    for _ in range(20):
        assert np.array_equal(s0.gps_common_error_ned_m, s1.gps_common_error_ned_m)
        assert not np.any(s0.gps_own_error_ned_m == s1.gps_own_error_ned_m)
        s0.gps(pos, vel)
        s1.gps(pos, vel)
    assert np.any(s0.gps_common_error_ned_m != 0.0)


def test_noiseless_gps_fix_converts_back() -> None:
    """Without errors, the fix of a point 12 m north, 7 m east, 3 m up of the home maps back (WGS-84 tangent plane)
    to that point within 1 mm, and the velocity is passed through."""
    s = Px4Sensors(Px4SimConfig().noiseless(), 0, DT_S)
    vel = np.array([1.5, -0.5, 0.25])
    g = s.gps(np.array([12.0, 7.0, -3.0]), vel)
    n, e, d = ned_from_geodetic(g.lat_deg, g.lon_deg, g.alt_m, *HOME)
    assert (n, e, d) == (pytest.approx(12.0, abs=1e-3), pytest.approx(7.0, abs=1e-3), pytest.approx(-3.0, abs=1e-3))
    assert g.alt_m == pytest.approx(HOME[2] + 3.0, abs=1e-3)
    np.testing.assert_array_equal(g.vel_ned_m_s, vel)


def test_gps_own_error_initial_std_across_seeds() -> None:
    """The own GPS error starts from its stationary distribution: across 400 seeds its horizontal std is within
    15 % of own_sigma_h_m and its vertical std within 15 % of own_sigma_v_m."""
    base = Px4SimConfig()
    errs = np.array([Px4Sensors(replace(base, seed=seed), 0, DT_S).gps_own_error_ned_m for seed in range(400)])
    assert float(errs[:, :2].std(ddof=1)) == pytest.approx(base.gps_own_sigma_h_m, rel=0.15)
    assert float(errs[:, 2].std(ddof=1)) == pytest.approx(base.gps_own_sigma_v_m, rel=0.15)


def test_gps_own_error_stays_stationary() -> None:
    """The Gauss-Markov recursion keeps the own error's variance: with a correlation time of one fix period
    (so 20000 fixes are nearly independent draws) the std is within 15 % of own_sigma_h_m / own_sigma_v_m."""
    base = Px4SimConfig()
    cfg = replace(base, gps_tau_s=1.0 / base.gps_rate_hz)
    s = Px4Sensors(cfg, 0, DT_S)
    pos, vel = np.zeros(3), np.zeros(3)
    errs = np.empty((20000, 3))
    for k in range(len(errs)):
        s.gps(pos, vel)
        errs[k] = s.gps_own_error_ned_m
    assert float(errs[:, :2].std(ddof=1)) == pytest.approx(cfg.gps_own_sigma_h_m, rel=0.15)
    assert float(errs[:, 2].std(ddof=1)) == pytest.approx(cfg.gps_own_sigma_v_m, rel=0.15)
    # and the recursion does correlate successive fixes by exp(-dt / tau) = exp(-1)
    lag1 = float(np.corrcoef(errs[:-1, 0], errs[1:, 0])[0, 1])
    assert lag1 == pytest.approx(math.exp(-1.0), abs=0.05)


# -- rates ---------------------------------------------------------------------------------------------------------


def test_sensor_rates_at_250_hz() -> None:
    """At the 250 Hz exchange, with configs/px4_sim.toml's rates, the magnetometer, barometer and GPS come every
    250 / rate steps exactly (each configured rate is a whole divisor of the exchange rate)."""
    cfg = load_px4_sim()
    s = Px4Sensors(cfg, 0, DT_S)
    for every, rate in (
        (s.mag_every, cfg.mag_rate_hz),
        (s.baro_every, cfg.baro_rate_hz),
        (s.gps_every, cfg.gps_rate_hz),
    ):
        assert every == 250.0 / rate, rate
        assert 1.0 / (every * DT_S) == pytest.approx(rate, rel=1e-12)


def test_dataclass_baro_and_gps_rates_at_250_hz() -> None:
    """The dataclass defaults (50 Hz barometer, 10 Hz GPS) at 250 Hz: every 5 and every 25 steps."""
    cfg = Px4SimConfig()
    s = Px4Sensors(cfg, 0, DT_S)
    assert s.baro_every == 250 / cfg.baro_rate_hz == 5
    assert s.gps_every == 250 / cfg.gps_rate_hz == 25


def test_non_dividing_mag_rate_is_not_silently_changed() -> None:
    """A 100 Hz magnetometer at the 250 Hz exchange (2.5 steps) cannot be honoured by a whole-step divider: the
    sensors refuse it, naming the rate (as gains.toml refuses a position_hz that does not divide attitude_hz),
    instead of sending it at another rate with noise scaled for this one."""
    cfg = replace(Px4SimConfig(), mag_rate_hz=100.0)
    with pytest.raises(ValueError, match="100 Hz does not divide the exchange rate 250 Hz"):
        Px4Sensors(cfg, 0, DT_S)
