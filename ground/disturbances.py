"""A scenario's ``[disturbances]``: wind, model mismatch, measurement errors and the peer link's faults.

Every run used to be nominal. These typed settings say how the plant, the measurements and the peer
link differ from what the controllers assume; ``sim_plant`` applies them (docs/robustness.md, the
models' definitions in docs/model.md). All defaults are "none": a scenario without the table, or
with an empty one, is exactly the nominal run.

Overrides (``--disturb wind.mean_ned_m_s=[2,0,0]``, a campaign's drawn values) are dotted keys
below ``disturbances`` with TOML values; they are merged into the file's table before it is
validated, so a bad override is reported like a bad file entry.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from typing import Any

from ground.config_file import ConfigError, Table

FT_M = 0.3048
KNOT_M_S = 0.514444
# MIL-F-8785C / MIL-HDBK-1797 low-altitude intensities: the wind speed at 20 ft, W20, of light, moderate
# and severe turbulence (15, 30, 45 knots); sigma_w = 0.1 W20.
TURBULENCE_W20_M_S = {"none": 0.0, "light": 15 * KNOT_M_S, "moderate": 30 * KNOT_M_S, "severe": 45 * KNOT_M_S}
MIN_ALTITUDE_M = 10 * FT_M  # the low-altitude forms hold from 10 ft up; below, their values at 10 ft
MAX_ALTITUDE_M = 1000 * FT_M  # ... to 1000 ft (above that the medium/high-altitude model applies)


@dataclass(frozen=True)
class Gust:
    """A discrete 1-cosine gust (MIL-F-8785C's shape): rises over ``rise_s``, holds, falls over ``rise_s``."""

    start_s: float
    amplitude_ned_m_s: tuple[float, float, float]
    rise_s: float
    hold_s: float = 0.0


@dataclass(frozen=True)
class Wind:
    """The air's velocity at the formation: steady + Dryden turbulence + gusts (NED, the air's motion)."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    w20_m_s: float = 0.0  # turbulence intensity: the wind speed at 20 ft of the MIL low-altitude model
    altitude_m: float | None = None  # where the intensities and scale lengths are taken; None: the start altitude
    airspeed_m_s: float | None = None  # V of the Dryden forms (Taylor's frozen field); None: |mean wind|
    gusts: tuple[Gust, ...] = ()

    @property
    def turbulent(self) -> bool:
        return self.w20_m_s > 0.0

    @property
    def active(self) -> bool:
        return self.turbulent or any(self.mean_ned_m_s) or bool(self.gusts)


@dataclass(frozen=True)
class VehicleFactors:
    """One vehicle's own factors (``[disturbances.mismatch.vehicle1]``, ``.vehicle2``), on top of the common ones."""

    vehicle_mass: float = 1.0
    inertia: float = 1.0
    thrust_coeff: float = 1.0
    torque_coeff: float = 1.0
    drag: float = 1.0

    @property
    def active(self) -> bool:
        return any(v != 1.0 for v in self.__dict__.values())


PER_VEHICLE = tuple(VehicleFactors.__dataclass_fields__)


@dataclass(frozen=True)
class Mismatch:
    """The plant's true values as factors of vehicle.toml's (what the controllers are told).

    The vehicle factors apply to both vehicles; ``vehicle1`` / ``vehicle2`` multiply one vehicle's on top
    (two vehicles built alike but not the same)."""

    payload_mass: float = 1.0
    lower_cable: float = 1.0
    upper_cable: float = 1.0
    vehicle_mass: float = 1.0
    inertia: float = 1.0
    thrust_coeff: float = 1.0
    torque_coeff: float = 1.0
    drag: float = 1.0  # the vehicles' drag coefficient
    payload_drag: float = 1.0
    vehicle1: VehicleFactors = field(default_factory=VehicleFactors)
    vehicle2: VehicleFactors = field(default_factory=VehicleFactors)

    @property
    def active(self) -> bool:
        common = (v for k, v in self.__dict__.items() if k not in ("vehicle1", "vehicle2"))
        return any(v != 1.0 for v in common) or self.vehicle1.active or self.vehicle2.active


@dataclass(frozen=True)
class MeasurementErrors:
    """Errors of the state estimate the flight stacks get (per axis, 1 sigma; biases constant per run).

    ``corr_s`` 0 makes the noise white (a motion-capture feed); > 0 a first-order Gauss-Markov process
    with that correlation time and the same stationary sigma (an EKF's output wanders, it does not jump).
    ``*_bias_sigma`` draws a constant bias per vehicle and axis from N(0, sigma^2) with the run's seed,
    on top of the set ``*_bias`` both vehicles share.
    """

    pos_noise_m: float = 0.0
    vel_noise_m_s: float = 0.0
    att_noise_rad: float = 0.0
    rate_noise_rad_s: float = 0.0
    pos_bias_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_bias_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    att_bias_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rate_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pos_bias_sigma_m: float = 0.0
    att_bias_sigma_rad: float = 0.0
    corr_s: float = 0.0
    delay_s: float = 0.0  # the estimate shows the vehicle this long ago (whole attitude ticks)
    actuation_delay_s: float = 0.0  # motor commands reach the rotors this much later (whole attitude ticks)

    @property
    def noisy(self) -> bool:
        sig = (self.pos_noise_m, self.vel_noise_m_s, self.att_noise_rad, self.rate_noise_rad_s)
        bias = (*self.pos_bias_m, *self.vel_bias_m_s, *self.att_bias_rad, *self.rate_bias_rad_s)
        return any(sig) or any(bias) or self.pos_bias_sigma_m > 0 or self.att_bias_sigma_rad > 0

    @property
    def active(self) -> bool:
        return self.noisy or self.delay_s > 0 or self.actuation_delay_s > 0


@dataclass(frozen=True)
class LinkFaults:
    """The peer exchange's faults (in-process runs): each packet lost with ``loss``, late by ``delay_s``."""

    loss: float = 0.0
    delay_s: float = 0.0  # whole position ticks on top of the one-tick rule of flightstack.peer

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.delay_s > 0


@dataclass(frozen=True)
class Disturbances:
    seed: int = 0
    wind: Wind = field(default_factory=Wind)
    mismatch: Mismatch = field(default_factory=Mismatch)
    measurement: MeasurementErrors = field(default_factory=MeasurementErrors)
    link: LinkFaults = field(default_factory=LinkFaults)

    @property
    def active(self) -> bool:
        return self.wind.active or self.mismatch.active or self.measurement.active or self.link.active


NONE = Disturbances()


def check_applicable(d: Disturbances, harness: str, source: str = "scenario") -> None:
    """Refuse, naming the key, what a harness cannot apply (never ignore a disturbance silently).

    ``harness``: "sim" (everything), "sitl" (the lockstep SITL: the peer packets go over Zenoh, so no link
    faults), "autopilot" (simulated or real autopilots behind the plant: none yet)."""
    if harness == "autopilot" and d.active:
        raise ConfigError(source, "disturbances", "applies to ycable sim and the lockstep SITL; not yet with "
                          "--offboard, --px4 or --ardupilot (their plants do not apply it)")  # fmt: skip
    if harness in ("sitl", "autopilot") and d.link.active:
        raise ConfigError(source, "disturbances.link", "the peer link's faults are in-process only (ycable sim): "
                          "in SITL the packets go over Zenoh")  # fmt: skip


def parse_override(text: str) -> tuple[str, Any]:
    """``wind.mean_ned_m_s=[2,0,0]`` -> ("wind.mean_ned_m_s", [2, 0, 0]); the value is TOML."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part.isidentifier() for part in key.split(".")):
        raise ValueError(f"--disturb: expected KEY=VALUE with a dotted key below [disturbances], got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        raise ValueError(f"--disturb {key}: {value.strip()!r} is not a TOML value (strings need quotes)") from None
    return key, parsed


def format_override(key: str, value: Any) -> str:
    """The inverse of :func:`parse_override`: ``key=<TOML value>`` (numbers, booleans, strings, lists)."""
    return f"{key}={_toml_value(value)}"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"cannot write {v!r} as a TOML value")


def merge_overrides(table: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``table`` with each dotted key set (sub-tables created as needed)."""
    out = copy.deepcopy(table)
    for key, value in overrides.items():
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ValueError(f"disturbances.{key}: {p} is a value, not a table")
            node = nxt
        node[parts[-1]] = value
    return out


def whole_ticks(delay_s: float, hz: float, file: str, key: str) -> int:
    """A delay in ticks of ``hz``; it must be whole ticks (delays are exact in steps, never rounded silently).

    Checked when a run is built, since the tick rates are gains.toml's, not the scenario's."""
    n = delay_s * hz
    if abs(n - round(n)) > 1e-6:
        raise ConfigError(
            file, f"disturbances.{key}", f"must be a whole number of {1e3 / hz:g} ms ticks, got {delay_s:g} s"
        )
    return int(round(n))


def load_disturbances(root: Table, start_altitude_m: float) -> Disturbances:
    """The ``[disturbances]`` table of a scenario (absent: none). ``root`` has the overrides merged in."""
    if not root.has("disturbances"):
        return NONE
    d = root.table("disturbances")
    seed = d.integer("seed", 0, 2**63 - 1, 0)
    wind = _load_wind(d.table("wind", required=False), start_altitude_m)
    mismatch = _load_mismatch(d.table("mismatch", required=False))
    meas = _load_measurement(d.table("measurement", required=False))
    lk = d.table("link", required=False)
    link = LinkFaults(loss=lk.number("loss", 0.0, ge=0, le=1), delay_s=lk.number("delay_s", 0.0, ge=0, le=1))
    lk.done()
    d.done()
    return Disturbances(seed, wind, mismatch, meas, link)


def _load_wind(w: Table, start_altitude_m: float) -> Wind:
    if w.has("speed_m_s") or w.has("from_deg"):  # the meteorological way: so fast, from that direction
        if w.has("mean_ned_m_s"):
            raise w.error("speed_m_s", "give either mean_ned_m_s or speed_m_s and from_deg, not both")
        speed = w.number("speed_m_s", ge=0, le=50)
        frm = math.radians(w.number("from_deg", 0.0))
        mean = (-speed * math.cos(frm), -speed * math.sin(frm), 0.0)  # from the north (0 deg): blows south
    else:
        mean = w.vector("mean_ned_m_s", 3, [0.0, 0.0, 0.0])
    if w.has("turbulence") and w.has("w20_m_s"):
        raise w.error("w20_m_s", "give either turbulence (a level) or w20_m_s, not both")
    if w.has("w20_m_s"):
        w20 = w.number("w20_m_s", ge=0, le=50)
    else:
        w20 = TURBULENCE_W20_M_S[w.string("turbulence", "none", choices=tuple(TURBULENCE_W20_M_S))]
    altitude = w.number("altitude_m", gt=0, le=MAX_ALTITUDE_M) if w.has("altitude_m") else None
    airspeed = w.number("airspeed_m_s", gt=0) if w.has("airspeed_m_s") else None
    if w20 > 0 and airspeed is None and math.hypot(*mean) < 0.5:
        raise w.error(
            "airspeed_m_s",
            "Dryden turbulence is a frozen field carried past the vehicles at an airspeed V: with a mean wind "
            "under 0.5 m/s set airspeed_m_s",
        )
    if altitude is None and not 0 < start_altitude_m <= MAX_ALTITUDE_M and w20 > 0:
        raise w.error("altitude_m", f"the start altitude {start_altitude_m:g} m is outside the low-altitude model")
    gusts = []
    for g in w.tables("gusts"):
        gusts.append(
            Gust(
                start_s=g.number("start_s", ge=0),
                amplitude_ned_m_s=g.vector("amplitude_ned_m_s", 3),  # type: ignore[arg-type]
                rise_s=g.number("rise_s", gt=0),
                hold_s=g.number("hold_s", 0.0, ge=0),
            )
        )
        g.done()
    w.done()
    return Wind(mean, w20, altitude, airspeed, tuple(gusts))  # type: ignore[arg-type]


def _factors(t: Table, names: tuple[str, ...]) -> dict[str, float]:
    return {name: t.number(name, 1.0, gt=0.05, lt=20) for name in names}


def _load_mismatch(m: Table) -> Mismatch:
    common = tuple(n for n in Mismatch.__dataclass_fields__ if n not in ("vehicle1", "vehicle2"))
    own = {}
    for name in ("vehicle1", "vehicle2"):
        t = m.table(name, required=False)
        own[name] = VehicleFactors(**_factors(t, PER_VEHICLE))
        t.done()
    out = Mismatch(**_factors(m, common), **own)
    m.done()
    return out


def _load_measurement(m: Table) -> MeasurementErrors:
    sig = {
        name: m.number(name, 0.0, ge=0, le=10)
        for name in ("pos_noise_m", "vel_noise_m_s", "att_noise_rad", "rate_noise_rad_s")
    }
    bias = {
        name: m.vector(name, 3, [0.0, 0.0, 0.0])
        for name in ("pos_bias_m", "vel_bias_m_s", "att_bias_rad", "rate_bias_rad_s")
    }
    out = MeasurementErrors(
        **sig,
        **bias,  # type: ignore[arg-type]
        pos_bias_sigma_m=m.number("pos_bias_sigma_m", 0.0, ge=0, le=10),
        att_bias_sigma_rad=m.number("att_bias_sigma_rad", 0.0, ge=0, le=1),
        corr_s=m.number("corr_s", 0.0, ge=0, le=1000),
        delay_s=m.number("delay_s", 0.0, ge=0, le=1),
        actuation_delay_s=m.number("actuation_delay_s", 0.0, ge=0, le=1),
    )
    m.done()
    return out
