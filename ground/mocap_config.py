"""Typed settings of ``ycable mocap-relay`` from ``configs/mocap.toml``, validated on load.

The motion-capture setup gives every vehicle one shared lab frame: a relay turns each PX4 SIH
instance's ground truth into external-vision ODOMETRY in NED about one lab origin, and each PX4 runs
EKF2 on that vision alone (the ``[px4]`` parameter set). See docs/px4.md, "Motion-capture setup".
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from ground.config_file import CONFIG_DIR, ConfigError, Table, read_toml

PX4_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")  # PX4 parameter names: at most 16 characters
MAX_QUALITY = 100  # ODOMETRY.quality: 1 worst .. 100 best (0 unknown, -1 failed)


@dataclass(frozen=True)
class LabOrigin:
    """The one geodetic point every vehicle's external-vision NED is measured from (WGS-84)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class Imperfections:
    """What a real mocap adds, all off by default; deterministic for a given ``seed``."""

    seed: int = 0
    position_sigma_m: float = 0.0  # white Gaussian noise on each position axis
    latency_s: float = 0.0  # extra delay between the truth's arrival and the ODOMETRY's send
    rate_hz: float = 0.0  # 0: forward every truth sample; else at most this rate

    @property
    def any(self) -> bool:
        return self.position_sigma_m > 0.0 or self.latency_s > 0.0 or self.rate_hz > 0.0


@dataclass(frozen=True)
class MocapConfig:
    origin: LabOrigin
    truth_rate_hz: float = 100.0  # HIL_STATE_QUATERNION asked of PX4 (SET_MESSAGE_INTERVAL) on the SIH link
    min_rate_fraction: float = 0.6  # truth below this fraction of truth_rate_hz: ask again (PX4 restarted?)
    stale_timeout_s: float = 0.1  # a truth sample older than this when due to be sent is dropped
    position_std_m: float = 0.005  # the accuracy declared in the covariance (per axis)
    attitude_std_rad: float = 0.01
    velocity_std_m_s: float = 0.02
    send_velocity: bool = True  # false: velocity NaN (a mocap that gives pose only)
    quality: int = MAX_QUALITY
    set_global_origin: bool = True  # SET_GPS_GLOBAL_ORIGIN = the lab origin (PX4's Hold/Takeoff/RTL need one)
    imperfections: Imperfections = field(default_factory=Imperfections)
    px4_params: tuple[tuple[str, float], ...] = ()  # what each PX4 sets for the setup, in file order


def _origin(t: Table) -> LabOrigin:
    origin = LabOrigin(t.number("lat_deg", gt=-90, lt=90), t.number("lon_deg", ge=-180, le=180), t.number("alt_m"))
    t.done()
    return origin


def _imperfections(t: Table) -> Imperfections:
    imp = Imperfections(
        seed=t.integer("seed", 0, 2**31 - 1, 0),
        position_sigma_m=t.number("position_sigma_m", 0.0, ge=0, le=1),
        latency_s=t.number("latency_s", 0.0, ge=0, le=1),
        rate_hz=t.number("rate_hz", 0.0, ge=0, le=1000),
    )
    t.done()
    return imp


def _px4_params(t: Table) -> tuple[tuple[str, float], ...]:
    out = []
    for name in t.data:
        if not PX4_PARAM_NAME.match(name):
            raise t.error(name, "is not a PX4 parameter name (upper case, at most 16 characters)")
        out.append((name, t.number(name)))
    t.done()
    return tuple(out)


def load_mocap(path: str | Path | None = None) -> MocapConfig:
    """Read ``configs/mocap.toml`` (or ``path``); a bad value raises ConfigError naming file and key."""
    path = Path(path) if path else CONFIG_DIR / "mocap.toml"
    root = Table(read_toml(path), path)
    relay = root.table("relay")
    cfg = MocapConfig(
        origin=_origin(root.table("lab_origin")),
        truth_rate_hz=relay.number("truth_rate_hz", gt=0, le=1000),
        min_rate_fraction=relay.number("min_rate_fraction", gt=0, le=1),
        stale_timeout_s=relay.number("stale_timeout_s", gt=0, le=10),
        position_std_m=relay.number("position_std_m", gt=0, le=10),
        attitude_std_rad=relay.number("attitude_std_rad", gt=0, le=math.pi),
        velocity_std_m_s=relay.number("velocity_std_m_s", gt=0, le=10),
        send_velocity=relay.boolean("send_velocity"),
        quality=relay.integer("quality", 1, MAX_QUALITY),
        set_global_origin=relay.boolean("set_global_origin"),
        imperfections=_imperfections(root.table("imperfections", required=False)),
        px4_params=_px4_params(root.table("px4")),
    )
    relay.done()
    root.done()
    imp = cfg.imperfections
    if imp.latency_s >= cfg.stale_timeout_s:
        raise ConfigError(path, "imperfections.latency_s", f"{imp.latency_s:g} s must be below relay.stale_timeout_s")
    return cfg
