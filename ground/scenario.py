"""Scenario files (Table 4): initial state, vehicle 1's reference, plant and log rates, obstacles."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ground.config_file import CONFIG_DIR, ConfigError, Table, read_toml, resolve_named
from ground.disturbances import NONE, Disturbances, load_disturbances, merge_overrides
from ground.reference import CHANNELS, KINDS, ReferenceSpec, Segment

SCENARIO_DIR = CONFIG_DIR / "scenarios"


@dataclass(frozen=True)
class Wall:
    name: str
    points: tuple[tuple[float, float], ...]  # x, y NED [m]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration_s: float
    pos1_ned_m: tuple[float, float, float]
    pos2_ned_m: tuple[float, float, float]
    plant_rate_hz: float
    log_rate_hz: float
    reference: ReferenceSpec
    walls: tuple[Wall, ...] = ()
    vehicle_radius_m: float = 0.0
    release_s: float | None = None  # open the release hook at this time (the payload drops)
    source: str = ""
    disturbances: Disturbances = field(default=NONE)  # [disturbances]: wind, mismatch, measurement and link faults

    def with_duration(self, duration_s: float) -> Scenario:
        if not duration_s > 0:
            raise ValueError(f"duration must be > 0, got {duration_s}")
        return replace(self, duration_s=float(duration_s))


def resolve_scenario_path(name_or_path: str) -> Path:
    """``scenario1`` names a file in configs/scenarios; anything else is a path."""
    return resolve_named(name_or_path, SCENARIO_DIR, "scenario")


def load_scenario(name_or_path: str, disturb: dict[str, Any] | None = None) -> Scenario:
    """Load a scenario file; ``disturb`` holds dotted overrides of its ``[disturbances]`` table."""
    path = resolve_scenario_path(name_or_path)
    data = read_toml(path)
    if disturb:
        dist = data.get("disturbances", {})
        if not isinstance(dist, dict):
            raise ConfigError(path, "disturbances", "must be a table")
        try:
            data["disturbances"] = merge_overrides(dist, disturb)
        except ValueError as exc:
            raise ConfigError(path, "disturbances", str(exc)) from None
    root = Table(data, path)
    init = root.table("initial")
    plant = root.table("plant")
    logt = root.table("log")
    ref = root.table("reference")
    segments = []
    for seg in ref.tables("segments"):
        s = Segment(
            channel=seg.string("channel", choices=CHANNELS),
            kind=seg.string("kind", choices=KINDS),
            start_s=seg.number("start_s", ge=0),
            duration_s=seg.number("duration_s", gt=0),
            change=seg.number("change"),
        )
        seg.done()
        segments.append(s)
    spec = ReferenceSpec(
        x_m=ref.number("x_m"),
        y_m=ref.number("y_m"),
        z_m=ref.number("z_m"),
        yaw_rad=ref.number("yaw_rad"),
        formation_size_m=ref.number("formation_size_m", gt=0),
        orbit_radius_m=ref.number("orbit_radius_m", 0.0),  # < 0: a left-hand turn
        segments=tuple(segments),
    )
    walls: list[Wall] = []
    radius = 0.0
    release_s = None
    if root.has("events"):
        ev = root.table("events")
        release_s = ev.number("release_s", ge=0) if ev.has("release_s") else None
        ev.done()
    if root.has("corridor"):
        cor = root.table("corridor")
        radius = cor.number("vehicle_radius_m", ge=0)
        for w in cor.tables("walls"):
            walls.append(Wall(name=w.string("name"), points=w.points("points")))
            w.done()
        cor.done()
    sc = Scenario(
        name=root.string("name"),
        description=root.string("description", ""),
        duration_s=root.number("duration_s", gt=0),
        pos1_ned_m=init.vector("vehicle1_pos_ned_m", 3),  # type: ignore[arg-type]
        pos2_ned_m=init.vector("vehicle2_pos_ned_m", 3),  # type: ignore[arg-type]
        plant_rate_hz=plant.number("rate_hz", gt=0, le=100000),
        log_rate_hz=logt.number("rate_hz", gt=0),
        reference=spec,
        walls=tuple(walls),
        vehicle_radius_m=radius,
        release_s=release_s,
        source=str(path),
        disturbances=load_disturbances(root, -init.vector("vehicle1_pos_ned_m", 3)[2]),
    )
    for t in (root, init, plant, logt, ref):
        t.done()
    _check_consistency(sc, path)
    return sc


def _check_consistency(sc: Scenario, path: Path) -> None:
    """The reference must start at vehicle 1 and the vehicles in the formation of (31)."""
    r = sc.reference
    start = (r.x_m, r.y_m, r.z_m)
    if max(abs(a - b) for a, b in zip(start, sc.pos1_ned_m, strict=True)) > 1e-6:
        raise ConfigError(path, "initial.vehicle1_pos_ned_m", f"must equal the reference start {start}")
    want = (
        sc.pos1_ned_m[0] + r.formation_size_m * math.sin(r.yaw_rad),
        sc.pos1_ned_m[1] - r.formation_size_m * math.cos(r.yaw_rad),
        sc.pos1_ned_m[2],
    )
    if max(abs(a - b) for a, b in zip(want, sc.pos2_ned_m, strict=True)) > 1e-6:
        raise ConfigError(path, "initial.vehicle2_pos_ned_m", f"must be vehicle 1 + Delta_d(0) = {want}")
