"""Typed settings of the plant as PX4's simulator, from ``configs/px4_sim.toml`` (validated, file and key in errors)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from ground.config_file import CONFIG_DIR, Table, read_toml


@dataclass(frozen=True)
class ImuNoise:
    """One inertial sensor's errors: white noise density, bias random walk, its correlation time, turn-on bias."""

    noise_density: float
    random_walk: float
    bias_corr_s: float
    turn_on_bias: float


@dataclass(frozen=True)
class Px4SimConfig:
    """What :mod:`sim_plant.px4_sensors` and :mod:`sim_plant.px4_server` need (configs/px4_sim.toml for each key)."""

    seed: int = 1
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)  # lat deg, lon deg, alt m AMSL
    utc_start_s: float = 1797724800.0
    accel: ImuNoise = ImuNoise(0.00637, 0.0, 300.0, 0.0)
    gyro: ImuNoise = ImuNoise(0.0008726646, 0.0, 1000.0, 0.0)
    mag_rate_hz: float = 125.0
    mag_noise_density: float = 0.0004
    mag_decimal_year: float = 2026.97
    baro_rate_hz: float = 50.0
    baro_noise_pa: float = 1.0
    baro_temperature_c: float = 15.0
    gps_rate_hz: float = 10.0
    gps_sigma_h_m: float = 0.3
    gps_sigma_v_m: float = 0.5
    gps_own_sigma_h_m: float = 0.02
    gps_own_sigma_v_m: float = 0.03
    gps_tau_s: float = 60.0
    gps_vel_noise_m_s: float = 0.05
    gps_fix_type: int = 3
    gps_satellites: int = 16
    gps_eph_m: float = 0.4
    gps_epv_m: float = 0.6
    truth_rate_hz: float = 50.0
    mocap_rate_hz: float = 125.0
    gripper_channel: int = 4
    source_file: str = field(default="", compare=False)

    def noiseless(self) -> Px4SimConfig:
        """The same sensors without noise or bias (for checks of the geometry and the protocol)."""
        zero = ImuNoise(0.0, 0.0, 1.0, 0.0)
        gps = {"gps_sigma_h_m": 0.0, "gps_sigma_v_m": 0.0, "gps_own_sigma_h_m": 0.0, "gps_own_sigma_v_m": 0.0}
        return replace(self, accel=zero, gyro=zero, mag_noise_density=0.0, baro_noise_pa=0.0, gps_vel_noise_m_s=0.0,
                       **gps)  # fmt: skip


def _imu(t: Table, prefix: str) -> ImuNoise:
    return ImuNoise(
        noise_density=t.number(f"{prefix}_noise_density", ge=0, le=10),
        random_walk=t.number(f"{prefix}_random_walk", ge=0, le=10),
        bias_corr_s=t.number(f"{prefix}_bias_corr_s", gt=0),
        turn_on_bias=t.number(f"{prefix}_turn_on_bias", ge=0, le=10),
    )


def load_px4_sim(path: str | Path | None = None) -> Px4SimConfig:
    path = Path(path) if path else CONFIG_DIR / "px4_sim.toml"
    root = Table(read_toml(path), path)
    imu, mag, baro, gps, truth, mocap, grip = (
        root.table(n) for n in ("imu", "mag", "baro", "gps", "truth", "mocap", "gripper")
    )
    lat, lon, alt = root.vector("home", 3)
    if not (-89.0 < lat < 89.0 and -180.0 <= lon <= 180.0 and -400.0 <= alt <= 9000.0):
        raise root.error("home", f"must be [lat deg (-89, 89), lon deg [-180, 180], alt m [-400, 9000]], got "
                                 f"{[lat, lon, alt]}")  # fmt: skip
    cfg = Px4SimConfig(
        seed=root.integer("seed", 0, 2**31 - 1),
        home=(lat, lon, alt),
        utc_start_s=root.number("utc_start_s", ge=0, le=4e9),
        accel=_imu(imu, "accel"),
        gyro=_imu(imu, "gyro"),
        mag_rate_hz=mag.number("rate_hz", gt=0, le=1000),
        mag_noise_density=mag.number("noise_density", ge=0, le=1),
        mag_decimal_year=mag.number("decimal_year", ge=2025.0, le=2030.0),
        baro_rate_hz=baro.number("rate_hz", gt=0, le=1000),
        baro_noise_pa=baro.number("noise_pa", ge=0, le=1000),
        baro_temperature_c=baro.number("temperature_c", ge=-60, le=60),
        gps_rate_hz=gps.number("rate_hz", gt=0, le=50),
        gps_sigma_h_m=gps.number("sigma_h_m", ge=0, le=100),
        gps_sigma_v_m=gps.number("sigma_v_m", ge=0, le=100),
        gps_own_sigma_h_m=gps.number("own_sigma_h_m", ge=0, le=100),
        gps_own_sigma_v_m=gps.number("own_sigma_v_m", ge=0, le=100),
        gps_tau_s=gps.number("tau_s", gt=0),
        gps_vel_noise_m_s=gps.number("vel_noise_m_s", ge=0, le=10),
        gps_fix_type=gps.integer("fix_type", 0, 8),
        gps_satellites=gps.integer("satellites", 0, 255),
        gps_eph_m=gps.number("eph_m", gt=0, le=600),
        gps_epv_m=gps.number("epv_m", gt=0, le=600),
        truth_rate_hz=truth.number("rate_hz", gt=0, le=1000),
        mocap_rate_hz=mocap.number("rate_hz", gt=0, le=1000),
        gripper_channel=grip.integer("channel", 0, 15),
        source_file=str(path),
    )
    for t in (root, imu, mag, baro, gps, truth, mocap, grip):
        t.done()
    return cfg
