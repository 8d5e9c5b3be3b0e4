"""Everything one run needs, loaded together: scenario, vehicle, gains (the paper's and the offboard
path's), SITL settings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ground.config import Gains, VehicleParams, load_gains, load_vehicle
from ground.config_file import CONFIG_DIR
from ground.disturbances import parse_override
from ground.offboard_gains import OffboardGains, load_offboard_gains
from ground.scenario import Scenario, load_scenario
from ground.sitl_config import SitlConfig, load_sitl


@dataclass(frozen=True)
class RunConfigs:
    scenario: Scenario
    vehicle: VehicleParams
    gains: Gains
    sitl: SitlConfig
    offboard_gains: OffboardGains  # the x, y, z gains when an autopilot's attitude loop flies the setpoints


def load_run_configs(
    scenario: str,
    config_dir: Path | None = None,
    duration_s: float | None = None,
    epsilon: float | None = None,
    disturb: dict[str, Any] | None = None,
) -> RunConfigs:
    """Load the config files (from ``config_dir`` or the repo's configs/) with CLI overrides.

    sitl.toml and offboard_gains.toml fall back to the repo's when ``config_dir`` has none."""
    base = Path(config_dir) if config_dir else CONFIG_DIR
    name = scenario
    candidate = base / "scenarios" / f"{scenario}.toml"
    if config_dir and candidate.is_file():
        name = str(candidate)
    sc = load_scenario(name, disturb)
    if duration_s is not None:
        sc = sc.with_duration(duration_s)
    gains = load_gains(base / "gains.toml")
    if epsilon is not None:
        gains = gains.with_epsilon(epsilon)
    sitl_path = base / "sitl.toml"
    sitl = load_sitl(sitl_path if sitl_path.is_file() else None)
    og_path = base / "offboard_gains.toml"
    og = load_offboard_gains(og_path if og_path.is_file() else None)
    return RunConfigs(sc, load_vehicle(base / "vehicle.toml"), gains, sitl, og)


DISTURB_HELP = (
    "set a key of the scenario's [disturbances] (TOML value; repeatable), e.g. wind.mean_ned_m_s=[3,0,0], "
    'wind.turbulence="light", mismatch.payload_mass=1.2, measurement.pos_noise_m=0.005, link.loss=0.1, seed=7 '
    "(docs/robustness.md)"
)


def disturb_overrides(texts: list[str] | None) -> dict[str, Any]:
    """``--disturb KEY=VALUE`` options as dotted overrides of the scenario's [disturbances]."""
    return dict(parse_override(t) for t in texts or [])


PORTS_HELP = (
    "all ports of the run, comma-separated: HIL0,HIL1,ZENOH1,ZENOH2,GCS,API_REMOTE0,API_REMOTE1,API_LOCAL0,"
    "API_LOCAL1 (default: configs/sitl.toml)"
)


def parse_ports(text: str, count: int) -> list[int]:
    """'4560,4561,...' -> [4560, 4561, ...], exactly ``count`` valid ports, with a clear error."""
    try:
        ports = [int(p) for p in text.split(",")]
    except ValueError:
        raise ValueError(f"--ports: expected {count} comma-separated integers, got {text!r}") from None
    if len(ports) != count:
        raise ValueError(f"--ports: expected {count} ports, got {len(ports)}")
    for p in ports:
        if not 1 <= p <= 65535:
            raise ValueError(f"--ports: port out of range: {p}")
    return ports
