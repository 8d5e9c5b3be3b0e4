"""Typed settings of the plant as ArduPilot SITL's JSON physics, from ``configs/ardupilot_sim.toml`` (validated)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ground.config_file import CONFIG_DIR, Table, read_toml


@dataclass(frozen=True)
class ArduPilotSimConfig:
    """What :mod:`sim_plant.ardupilot_server` needs (configs/ardupilot_sim.toml for each key)."""

    base_port: int = 9002
    rate_hz: float = 1000.0
    pwm_min: int = 1000
    pwm_max: int = 2000
    gripper_channel: int = 9  # 1-based SERVOn
    grab_pwm: int = 1900
    release_pwm: int = 1100
    source_file: str = field(default="", compare=False)

    def port(self, instance: int) -> int:
        """Instance N's physics port (ArduPilot: 9002 + 10 N)."""
        return self.base_port + 10 * instance


def load_ardupilot_sim(path: str | Path | None = None) -> ArduPilotSimConfig:
    path = Path(path) if path else CONFIG_DIR / "ardupilot_sim.toml"
    root = Table(read_toml(path), path)
    motors, grip = root.table("motors"), root.table("gripper")
    cfg = ArduPilotSimConfig(
        base_port=root.integer("base_port", 1024, 65000),
        rate_hz=root.number("rate_hz", ge=50, le=10000),
        pwm_min=motors.integer("pwm_min", 500, 2500),
        pwm_max=motors.integer("pwm_max", 500, 2500),
        gripper_channel=grip.integer("channel", 1, 16),
        grab_pwm=grip.integer("grab_pwm", 500, 2500),
        release_pwm=grip.integer("release_pwm", 500, 2500),
        source_file=str(path),
    )
    if cfg.pwm_max <= cfg.pwm_min:
        raise motors.error("pwm_max", f"must be above pwm_min ({cfg.pwm_min}), got {cfg.pwm_max}")
    if cfg.grab_pwm == cfg.release_pwm:
        raise grip.error("release_pwm", "must differ from grab_pwm")
    for t in (root, motors, grip):
        t.done()
    return cfg
