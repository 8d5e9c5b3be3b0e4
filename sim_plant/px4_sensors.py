"""The sensors PX4 sees when the plant is its simulator: IMU, magnetometer, barometer, GPS, with their errors.

One :class:`Px4Sensors` per vehicle turns the plant's truth into what PX4's simulated drivers take in
(configs/px4_sim.toml, docs/px4-plant.md):

* IMU (every exchange step): specific force and body rates in FRD, plus white noise of the configured
  density (sigma = density * sqrt(rate)) and a bias that starts at a turn-on value and random-walks
  with a correlation time (the discrete form of PX4's Gazebo Classic IMU model:
  b <- b - b dt / tau + rw sqrt(dt) n);
* magnetometer: the World Magnetic Model's field at the home (pygeomag, nT -> gauss; constant over the
  few metres flown) rotated into the body, plus white noise;
* barometer: the ISA troposphere's pressure and temperature at the true altitude AMSL, plus white noise
  on the pressure; the pressure altitude is the ISA inverse of the noisy pressure;
* GPS: latitude, longitude and altitude of the true position about the home (WGS-84, exact), with two
  first-order Gauss-Markov errors per axis (stationary sigma, correlation time): one common to the
  formation (drawn from a generator seeded by the seed alone, so both vehicles compute the same one)
  and one the vehicle's own; NED velocity with white noise; fix type, satellites, reported accuracies.

Every other error comes from one generator seeded by (seed, vehicle index) and is drawn in a fixed order
per step, so the same run gives the same sensors bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ground.geodesy import geodetic_from_ned
from ground.px4_sim_config import ImuNoise, Px4SimConfig

ISA_P0_PA = 101325.0
ISA_T0_K = 288.15
ISA_LAPSE_K_M = 0.0065
ISA_EXP = 5.25588  # g M / (R L)
NT_PER_GAUSS = 1e5
COMMON_STREAM = 1_000_003  # the generator key of the formation-wide GPS error (never a vehicle index)


def isa_pressure_pa(alt_amsl_m: float) -> float:
    """ISA troposphere: static pressure at a geopotential altitude (m AMSL)."""
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt_amsl_m / ISA_T0_K) ** ISA_EXP


def isa_altitude_m(pressure_pa: float) -> float:
    """The inverse of :func:`isa_pressure_pa`: pressure altitude."""
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (pressure_pa / ISA_P0_PA) ** (1.0 / ISA_EXP))


def wmm_field_ned_gauss(lat_deg: float, lon_deg: float, alt_m: float, decimal_year: float) -> np.ndarray:
    """The World Magnetic Model's main field (north, east, down) in gauss."""
    from pygeomag import GeoMag  # imported here: only the PX4 simulator needs it

    r = GeoMag().calculate(glat=lat_deg, glon=lon_deg, alt=alt_m / 1000.0, time=decimal_year)
    return np.array([r.x, r.y, r.z]) / NT_PER_GAUSS


def steps_per_sample(rate_hz: float, dt_s: float) -> int:
    """Exchange steps between two samples of a sensor at ``rate_hz``; ValueError unless the rate divides the
    exchange rate (a sensor sent at another rate than configured would carry the wrong noise)."""
    ratio = 1.0 / (rate_hz * dt_s)
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
        raise ValueError(f"a sensor rate of {rate_hz:g} Hz does not divide the exchange rate {1.0 / dt_s:g} Hz")
    return int(round(ratio))


@dataclass
class BaroSample:
    abs_pressure_hpa: float
    pressure_alt_m: float
    temperature_c: float


@dataclass
class GpsSample:
    lat_deg: float
    lon_deg: float
    alt_m: float
    vel_ned_m_s: np.ndarray


class _Inertial:
    """One three-axis inertial sensor's errors (:class:`ImuNoise`) at a fixed sample period."""

    def __init__(self, noise: ImuNoise, dt_s: float, rng: np.random.Generator) -> None:
        self._rng = rng
        self._white = noise.noise_density / math.sqrt(dt_s)
        self._walk = noise.random_walk * math.sqrt(dt_s)
        self._decay = dt_s / noise.bias_corr_s
        self.bias = noise.turn_on_bias * rng.standard_normal(3)
        self._out = np.zeros(3)

    def measure(self, truth: np.ndarray) -> np.ndarray:
        n = self._rng.standard_normal(6)
        self.bias += self._walk * n[3:] - self._decay * self.bias
        self._out[:] = truth
        self._out += self.bias
        self._out += self._white * n[:3]
        return self._out


class Px4Sensors:
    """Vehicle ``index``'s sensors at an exchange period ``dt_s`` (module docstring)."""

    def __init__(self, cfg: Px4SimConfig, index: int, dt_s: float) -> None:
        self.cfg = cfg
        self.dt_s = dt_s
        self._rng = np.random.default_rng([cfg.seed, index])
        self.accel = _Inertial(cfg.accel, dt_s, self._rng)
        self.gyro = _Inertial(cfg.gyro, dt_s, self._rng)
        self.field_ned_gauss = wmm_field_ned_gauss(*cfg.home, cfg.mag_decimal_year)
        self._mag_white = cfg.mag_noise_density * math.sqrt(cfg.mag_rate_hz)
        self.mag_every = self._every(cfg.mag_rate_hz)
        self.baro_every = self._every(cfg.baro_rate_hz)
        self.gps_every = self._every(cfg.gps_rate_hz)
        gps_dt = self.gps_every * dt_s
        self._gps_a = math.exp(-gps_dt / cfg.gps_tau_s)
        self._common_rng = np.random.default_rng([cfg.seed, COMMON_STREAM])
        self._gps_sigma = np.array([cfg.gps_own_sigma_h_m, cfg.gps_own_sigma_h_m, cfg.gps_own_sigma_v_m])
        self._common_sigma = np.array([cfg.gps_sigma_h_m, cfg.gps_sigma_h_m, cfg.gps_sigma_v_m])
        self.gps_own_error_ned_m = self._gps_sigma * self._rng.standard_normal(3)  # stationary from the start
        self.gps_common_error_ned_m = self._common_sigma * self._common_rng.standard_normal(3)
        self._mag = np.zeros(3)

    def _every(self, rate_hz: float) -> int:
        return steps_per_sample(rate_hz, self.dt_s)

    def imu(self, accel_b: np.ndarray, gyro_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """This step's accelerometer (m/s^2) and gyro (rad/s) samples, body FRD (reused buffers)."""
        return self.accel.measure(accel_b), self.gyro.measure(gyro_b)

    def mag(self, rot_body_to_ned: np.ndarray) -> np.ndarray:
        """Magnetometer sample (gauss, body FRD): the WMM field seen by the body, plus noise."""
        np.dot(rot_body_to_ned.T, self.field_ned_gauss, out=self._mag)
        self._mag += self._mag_white * self._rng.standard_normal(3)
        return self._mag

    def baro(self, pos_d_m: float) -> BaroSample:
        """Barometer sample at plant-frame down position ``pos_d_m`` (the home is at altitude home[2])."""
        alt = self.cfg.home[2] - pos_d_m
        p = isa_pressure_pa(alt) + self.cfg.baro_noise_pa * float(self._rng.standard_normal())
        temp = self.cfg.baro_temperature_c - ISA_LAPSE_K_M * alt
        return BaroSample(p / 100.0, isa_altitude_m(p), temp)

    def gps(self, pos_ned_m: np.ndarray, vel_ned_m_s: np.ndarray) -> GpsSample:
        """GPS fix of the true position (plant NED about the home) and velocity, with the receiver's errors."""
        n = self._rng.standard_normal(6)
        a = self._gps_a
        b = math.sqrt(1.0 - a * a)
        self.gps_own_error_ned_m[:] = a * self.gps_own_error_ned_m + self._gps_sigma * b * n[:3]
        common = self._common_rng.standard_normal(3)
        self.gps_common_error_ned_m[:] = a * self.gps_common_error_ned_m + self._common_sigma * b * common
        p = pos_ned_m + self.gps_own_error_ned_m + self.gps_common_error_ned_m
        lat, lon, alt = geodetic_from_ned(float(p[0]), float(p[1]), float(p[2]), *self.cfg.home)
        return GpsSample(lat, lon, alt, vel_ned_m_s + self.cfg.gps_vel_noise_m_s * n[3:])
