"""Typed settings of the simulated vehicles' state estimate, from ``configs/sim_estimate.toml`` (validated)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from ground.config_file import CONFIG_DIR, Table, read_toml

ESTIMATE_SOURCES = ("mocap", "gps")


@dataclass(frozen=True)
class SimEstimateConfig:
    """What ``sim_plant.sim_estimate.EstimateModel`` needs (see configs/sim_estimate.toml for each key)."""

    source: str = "mocap"
    seed: int = 1
    plant_origin: tuple[float, float, float] = (47.397742, 8.545594, 489.4)  # lat deg, lon deg, alt m
    mocap_noise_m: float = 0.0
    mocap_accuracy_m: float = 0.003
    mocap_estimator_sigma_h_m: float = 0.0  # the EKF's own error on motion capture (a correlated process)
    mocap_estimator_sigma_v_m: float = 0.0
    mocap_estimator_corr_s: float = 0.45
    mocap_estimator_step_s: float = 0.01
    mocap_estimator_delay_s: float = 0.0  # the estimate shows the vehicle this much later
    gps_sigma_h_m: float = 0.35
    gps_sigma_v_m: float = 0.6
    gps_tau_s: float = 100.0
    gps_step_s: float = 0.1
    gps_fix_type: int = 3
    gps_satellites: int = 14
    source_file: str = field(default="", compare=False)

    def exact(self) -> SimEstimateConfig:
        """The same frames without any error or lag: the vehicles report their true state in their frames."""
        return replace(self, mocap_noise_m=0.0, mocap_estimator_sigma_h_m=0.0, mocap_estimator_sigma_v_m=0.0,
                       mocap_estimator_delay_s=0.0, gps_sigma_h_m=0.0, gps_sigma_v_m=0.0)  # fmt: skip


def load_sim_estimate(path: str | Path | None = None) -> SimEstimateConfig:
    path = Path(path) if path else CONFIG_DIR / "sim_estimate.toml"
    root = Table(read_toml(path), path)
    mocap, gps = root.table("mocap"), root.table("gps")
    lat, lon, alt = root.vector("plant_origin", 3)
    if not (-89.0 < lat < 89.0 and -180.0 <= lon <= 180.0 and -1000.0 <= alt <= 10000.0):
        raise root.error(
            "plant_origin", f"must be [lat deg (-89, 89), lon deg [-180, 180], alt m], got {[lat, lon, alt]}"
        )
    cfg = SimEstimateConfig(
        source=root.string("source", choices=ESTIMATE_SOURCES),
        seed=root.integer("seed", 0, 2**31 - 1),
        plant_origin=(lat, lon, alt),
        mocap_noise_m=mocap.number("noise_m", ge=0, le=1),
        mocap_accuracy_m=mocap.number("accuracy_m", gt=0, le=10),
        mocap_estimator_sigma_h_m=mocap.number("estimator_sigma_h_m", ge=0, le=1),
        mocap_estimator_sigma_v_m=mocap.number("estimator_sigma_v_m", ge=0, le=1),
        mocap_estimator_corr_s=mocap.number("estimator_corr_s", gt=0, le=100),
        mocap_estimator_step_s=mocap.number("estimator_step_s", gt=0, le=1),
        mocap_estimator_delay_s=mocap.number("estimator_delay_s", ge=0, le=1),
        gps_sigma_h_m=gps.number("sigma_h_m", ge=0, le=100),
        gps_sigma_v_m=gps.number("sigma_v_m", ge=0, le=100),
        gps_tau_s=gps.number("tau_s", gt=0),
        gps_step_s=gps.number("step_s", gt=0, le=10),
        gps_fix_type=gps.integer("fix_type", 0, 8),
        gps_satellites=gps.integer("satellites", 0, 255),
        source_file=str(path),
    )
    for t in (root, mocap, gps):
        t.done()
    return cfg
