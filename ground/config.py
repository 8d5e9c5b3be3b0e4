"""Typed parameters loaded from the TOML files in ``configs/`` and validated on load.

Every error names the file and the dotted key, so a user can fix a config without reading code.
The dataclasses are pure data: the plant, the flight stacks and the harnesses all take them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from ground.config_file import CONFIG_DIR, ConfigError, Table, read_toml

XI_CHANNELS = ("psi", "x", "y", "z")  # order of the xi vector in (28)
ETA_CHANNELS = ("phi", "theta")
ROTOR_MODELS = ("first_order", "ideal")


# ----------------------------------------------------------------------------------------------
# vehicle.toml


@dataclass(frozen=True)
class RotorParams:
    """Quad-X rotor model: thrust k_f w^2, drag torque k_m w^2, w = w_max * command."""

    model: str = "first_order"
    arm_length_m: float = 0.17
    thrust_coeff: float = 6.125e-6
    torque_coeff: float = 9.8e-8
    max_speed_rad_s: float = 1000.0
    time_constant_s: float = 0.02

    @property
    def ideal(self) -> bool:
        return self.model == "ideal"

    @property
    def max_rotor_thrust_n(self) -> float:
        return self.thrust_coeff * self.max_speed_rad_s**2


@dataclass(frozen=True)
class VehicleParams:
    """Table 2 plus the rotor model: the physical description shared by plant and flight stack."""

    mass_kg: float = 1.0
    inertia_kg_m2: tuple[float, float, float] = (0.01, 0.01, 0.01)
    rotor_inertia_kg_m2: float = 3.789e-6
    drag_coeff_kg_m: float = 0.04
    payload_mass_kg: float = 0.05
    lower_cable_m: float = 0.5
    upper_cable_m: float = 0.707
    payload_drag_coeff_kg_m: float = 0.04
    gravity_m_s2: float = 9.8
    rotor: RotorParams = field(default_factory=RotorParams)
    radius_m: float = 0.2  # the disc around a vehicle's rotors and propellers
    max_cable_angle_deg: float = 70.0  # the most an upper cable may lean from the vertical in formation

    @property
    def max_thrust_n(self) -> float:
        return 4.0 * self.rotor.max_rotor_thrust_n

    @property
    def formation_size_bounds_m(self) -> tuple[float, float]:
        """The formation sizes L the flight stacks accept: [2 radius, 2 l_q sin(max cable angle)] [m].

        Below 2 radius the vehicles' discs overlap. Above, the upper cables lean further than the cable
        angle allows: the knot nears the line between the vehicles, where (15) is singular at L = 2 l_q,
        and each upper cable's tension m_p g / (2 cos(angle)) grows without bound (docs/model.md).
        """
        return 2.0 * self.radius_m, 2.0 * self.upper_cable_m * math.sin(math.radians(self.max_cable_angle_deg))


def load_vehicle(path: str | Path | None = None) -> VehicleParams:
    path = Path(path) if path else CONFIG_DIR / "vehicle.toml"
    root = Table(read_toml(path), path)
    q = root.table("quadrotor")
    p = root.table("payload")
    e = root.table("environment")
    r = root.table("rotor")
    inertia = q.vector("inertia_kg_m2", 3)
    for i, v in enumerate(inertia):
        if v <= 0:
            raise q.error("inertia_kg_m2", f"component {i} must be > 0, got {v:g}")
    vp = VehicleParams(
        mass_kg=q.number("mass_kg", gt=0),
        inertia_kg_m2=inertia,  # type: ignore[arg-type]
        rotor_inertia_kg_m2=q.number("rotor_inertia_kg_m2", ge=0),
        drag_coeff_kg_m=q.number("drag_coeff_kg_m", ge=0),
        payload_mass_kg=p.number("mass_kg", gt=0),
        lower_cable_m=p.number("lower_cable_m", gt=0),
        upper_cable_m=p.number("upper_cable_m", gt=0),
        payload_drag_coeff_kg_m=p.number("drag_coeff_kg_m", ge=0),
        gravity_m_s2=e.number("gravity_m_s2", gt=0),
        rotor=RotorParams(
            model=r.string("model", choices=ROTOR_MODELS),
            arm_length_m=r.number("arm_length_m", gt=0),
            thrust_coeff=r.number("thrust_coeff", gt=0),
            torque_coeff=r.number("torque_coeff", ge=0),
            max_speed_rad_s=r.number("max_speed_rad_s", gt=0),
            time_constant_s=r.number("time_constant_s", gt=0),
        ),
        radius_m=q.number("radius_m", gt=0),
        max_cable_angle_deg=p.number("max_cable_angle_deg", gt=0, lt=90),
    )
    for t in (root, q, p, e, r):
        t.done()
    lo, hi = vp.formation_size_bounds_m
    if not lo < hi:
        reach = f"the upper cables reach only {hi:g} m at payload.max_cable_angle_deg {vp.max_cable_angle_deg:g}"
        raise q.error("radius_m", f"two vehicles of radius {vp.radius_m:g} m need L >= {lo:g} m, but {reach}")
    hover = (vp.mass_kg + 0.5 * vp.payload_mass_kg) * vp.gravity_m_s2
    if vp.max_thrust_n <= hover:
        raise r.error("thrust_coeff", f"max thrust {vp.max_thrust_n:.2f} N cannot lift {hover:.2f} N")
    return vp


# ----------------------------------------------------------------------------------------------
# gains.toml


@dataclass(frozen=True)
class ChannelGains:
    """Gains of one channel; alpha/beta are unused (0) in the eta channels."""

    kp: float
    kd: float
    t_star_s: float
    alpha: float = 0.0
    beta: float = 0.0


@dataclass(frozen=True)
class Gains:
    """Table 3 plus the flight stack's rates, command filter and limits."""

    channels: dict[str, ChannelGains]
    epsilon: float = 1.0
    observer_l1: float = 100.0
    observer_l2: float = 100.0
    att_ref_freq_rad_s: float = 40.0
    att_ref_damping: float = 1.0
    attitude_hz: float = 250.0
    position_hz: float = 250.0
    max_tilt_rad: float = math.radians(35.0)
    min_thrust_ratio: float = 0.05
    max_thrust_ratio: float = 0.95

    def ude_time_constant(self, channel: str) -> float:
        """T = epsilon * T*, (59)."""
        return self.epsilon * self.channels[channel].t_star_s

    def with_epsilon(self, epsilon: float) -> Gains:
        if not epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {epsilon}")
        return replace(self, epsilon=float(epsilon))


def check_stability_condition(gains: Gains, file: str | Path = "<gains>") -> None:
    """Stability Condition 1: k_p, k_d > 0 everywhere; alpha_1+alpha_2, beta_1+beta_2 > 0 in xi.

    Both vehicles use the same per-channel gains, so the sums reduce to alpha > 0 and beta > 0.
    """
    for name, ch in gains.channels.items():
        key = f"channel.{name}"
        if not ch.kp > 0:
            raise ConfigError(file, f"{key}.kp", f"must be > 0 (Stability Condition 1), got {ch.kp:g}")
        if not ch.kd > 0:
            raise ConfigError(file, f"{key}.kd", f"must be > 0 (Stability Condition 1), got {ch.kd:g}")
        if name in XI_CHANNELS:
            if not 2 * ch.alpha > 0:
                raise ConfigError(file, f"{key}.alpha", f"alpha_1 + alpha_2 must be > 0, got {2 * ch.alpha:g}")
            if not 2 * ch.beta > 0:
                raise ConfigError(file, f"{key}.beta", f"beta_1 + beta_2 must be > 0, got {2 * ch.beta:g}")


def load_gains(path: str | Path | None = None) -> Gains:
    path = Path(path) if path else CONFIG_DIR / "gains.toml"
    root = Table(read_toml(path), path)
    ch_root = root.table("channel")
    channels: dict[str, ChannelGains] = {}
    for name in XI_CHANNELS + ETA_CHANNELS:
        t = ch_root.table(name)
        # sign checks are Stability Condition 1's, done below with its wording
        kw: dict[str, float] = {"kp": t.number("kp"), "kd": t.number("kd"), "t_star_s": t.number("t_star_s", gt=0)}
        if name in XI_CHANNELS:
            kw["alpha"] = t.number("alpha")
            kw["beta"] = t.number("beta")
        channels[name] = ChannelGains(**kw)
        t.done()
    ch_root.done()
    obs = root.table("observer")
    aref = root.table("attitude_reference")
    rates = root.table("rates")
    lim = root.table("limits")
    gains = Gains(
        channels=channels,
        epsilon=root.number("epsilon", gt=0),
        observer_l1=obs.number("l1", gt=0),
        observer_l2=obs.number("l2", gt=0),
        att_ref_freq_rad_s=aref.number("natural_freq_rad_s", gt=0),
        att_ref_damping=aref.number("damping", gt=0),
        attitude_hz=rates.number("attitude_hz", gt=0, le=10000),
        position_hz=rates.number("position_hz", gt=0, le=10000),
        max_tilt_rad=math.radians(lim.number("max_tilt_deg", gt=0, lt=90)),
        min_thrust_ratio=lim.number("min_thrust_ratio", ge=0, lt=1),
        max_thrust_ratio=lim.number("max_thrust_ratio", gt=0, le=1),
    )
    for t in (root, obs, aref, rates, lim):
        t.done()
    check_stability_condition(gains, path)
    ratio = gains.attitude_hz / gains.position_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise rates.error("position_hz", f"must divide attitude_hz ({gains.attitude_hz:g}), got {gains.position_hz:g}")
    if gains.min_thrust_ratio >= gains.max_thrust_ratio:
        raise lim.error("min_thrust_ratio", "must be below max_thrust_ratio")
    return gains
