"""Gains of the offboard position loop and the autopilot models they were derived on (configs/offboard_gains.toml).

gains.toml's Table 3 gains assume the project's own fast attitude loop; under an autopilot's slower
attitude loop the offboard path flies the x, y, z channels with these instead
(:meth:`OffboardGains.apply`). The models and requirements are what
``python -m ycable.tools.linear_analysis --offboard`` checks the gains against.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from ground.config import ChannelGains, Gains
from ground.config_file import CONFIG_DIR, Table, read_toml

OFFBOARD_CHANNELS = ("x", "y", "z")  # the channels the offboard path closes (the autopilot flies yaw)
MODEL_NAMES = ("px4", "px4_plant", "ardupilot")  # px4_plant: PX4 flying our airframe in the plant (--px4)


@dataclass(frozen=True)
class AutopilotModel:
    """How an autopilot follows SET_ATTITUDE_TARGET: attitude delay + 2nd order, thrust delay + 1st order;
    the vehicle's linear air drag (acceleration per unit velocity), which slows it whatever is commanded;
    and how late its position and velocity estimate shows what the vehicle did."""

    source: str
    attitude_delay_s: float
    attitude_natural_freq_rad_s: float
    attitude_damping: float
    thrust_delay_s: float
    thrust_time_constant_s: float
    drag_per_s: float = 0.0
    estimate_delay_s: float = 0.0  # how far the position/velocity estimate (LOCAL_POSITION_NED) lags the vehicle


@dataclass(frozen=True)
class Requirements:
    """The margins every offboard loop must have, over a range of epsilon."""

    phase_margin_deg: float
    gain_margin_db: float
    delay_margin_s: float
    peer_delay_s: float
    epsilons: tuple[float, ...]
    robust_delay_s: float  # the model errors the loops must survive with the weaker margins below
    robust_freq_fraction: float
    robust_damping: float
    robust_phase_margin_deg: float
    robust_gain_margin_db: float
    robust_delay_margin_s: float


@dataclass(frozen=True)
class OffboardGains:
    channels: dict[str, ChannelGains]
    models: dict[str, AutopilotModel]
    requirements: Requirements
    lag_aware: bool = True  # the UDE compares with the autopilot model's delivered acceleration
    source: str = ""

    def apply(self, gains: Gains) -> Gains:
        """``gains`` with the x, y, z channels replaced by the offboard ones (epsilon and the rest kept)."""
        channels = dict(gains.channels)
        channels.update(self.channels)
        return replace(gains, channels=channels)


def _channel(t: Table) -> ChannelGains:
    # Stability Condition 1's signs, and more: each must be > 0 for the loops of the analysis to exist
    return ChannelGains(kp=t.number("kp", gt=0), kd=t.number("kd", gt=0), t_star_s=t.number("t_star_s", gt=0),
                        alpha=t.number("alpha", gt=0), beta=t.number("beta", gt=0))  # fmt: skip


def _model(t: Table) -> AutopilotModel:
    return AutopilotModel(
        source=t.string("source"),
        attitude_delay_s=t.number("attitude_delay_s", ge=0, le=1),
        attitude_natural_freq_rad_s=t.number("attitude_natural_freq_rad_s", gt=0, le=1000),
        attitude_damping=t.number("attitude_damping", gt=0, le=10),
        thrust_delay_s=t.number("thrust_delay_s", ge=0, le=1),
        thrust_time_constant_s=t.number("thrust_time_constant_s", ge=0, le=10),
        drag_per_s=t.number("drag_per_s", ge=0, le=10),
        estimate_delay_s=t.number("estimate_delay_s", ge=0, le=1),
    )


def load_offboard_gains(path: str | Path | None = None) -> OffboardGains:
    path = Path(path) if path else CONFIG_DIR / "offboard_gains.toml"
    root = Table(read_toml(path), path)
    tables: list[Table] = [root]
    ch_root, model_root, req = root.table("channel"), root.table("model"), root.table("requirements")
    ude = root.table("ude")
    tables += [ch_root, model_root, req, ude]
    channels: dict[str, ChannelGains] = {}
    for name in OFFBOARD_CHANNELS:
        t = ch_root.table(name)
        channels[name] = _channel(t)
        tables.append(t)
    models: dict[str, AutopilotModel] = {}
    for name in MODEL_NAMES:
        t = model_root.table(name)
        models[name] = _model(t)
        tables.append(t)
    epsilons = req.numbers("epsilons")
    if any(not e > 0 for e in epsilons):
        raise req.error("epsilons", f"must all be > 0, got {epsilons!r}")
    requirements = Requirements(
        phase_margin_deg=req.number("phase_margin_deg", gt=0, lt=90),
        gain_margin_db=req.number("gain_margin_db", gt=0),
        delay_margin_s=req.number("delay_margin_s", gt=0),
        peer_delay_s=req.number("peer_delay_s", ge=0, le=1),
        epsilons=epsilons,
        robust_delay_s=req.number("robust_delay_s", ge=0, le=1),
        robust_freq_fraction=req.number("robust_freq_fraction", ge=0, lt=1),
        robust_damping=req.number("robust_damping", ge=0, le=1),
        robust_phase_margin_deg=req.number("robust_phase_margin_deg", gt=0, lt=90),
        robust_gain_margin_db=req.number("robust_gain_margin_db", gt=0),
        robust_delay_margin_s=req.number("robust_delay_margin_s", gt=0),
    )
    lag_aware = ude.boolean("lag_aware")
    for t in tables:
        t.done()
    return OffboardGains(channels, models, requirements, lag_aware, str(path))
