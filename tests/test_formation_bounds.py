"""Formation sizes are bounded by the vehicle (vehicle.toml), in one place, for every path that sets one:
the mission (every harness builds it through ``mission_trajectory``), a ground station's formation-size
command (the commander) and its FORM_L parameter. A vehicle with shorter upper cables must refuse what
the default one accepts: before, the bounds were constants ([0.2, 1.4] m for FORM_L, [0.3, 1.3] m in the
commander) and only the in-process run compared the initial L_d with 2 l_q."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from flightstack.commander import Commander, CommandLimits
from flightstack.trajectory import Trajectory, mission_trajectory
from ground.config import load_gains, load_vehicle
from ground.config_file import ConfigError
from ground.scenario import load_scenario
from mavlink_bridge.params import FORM_L, ParamTable
from ycable.harness.sim import Simulation

VEHICLE = load_vehicle()
# upper cables of 0.5 m: 2 l_q = 1 m is scenario 1's own starting size, and 2 l_q sin 70 deg = 0.94 m
SHORT = replace(VEHICLE, upper_cable_m=0.5)


def test_every_shipped_scenario_lies_within_the_default_vehicles_bounds() -> None:
    for name in ("scenario1", "scenario2", "scenario3", "scenario4"):
        mission_trajectory(load_scenario(name), VEHICLE)


def test_a_mission_beyond_the_cables_reach_is_refused_naming_the_scenario_file() -> None:
    sc = load_scenario("scenario1")
    with pytest.raises(ConfigError) as info:
        mission_trajectory(sc, SHORT)
    assert info.value.file == sc.source and info.value.key == "reference"
    assert "[0.5, 1] m" in str(info.value) and "0.9397" in str(info.value)
    with pytest.raises(ConfigError, match="reference"):  # the in-process run refuses it too, before the plant
        Simulation(sc, SHORT, load_gains())


def test_a_mission_that_shrinks_below_two_vehicle_radii_is_refused() -> None:
    sc = load_scenario("scenario1")  # L_d 1 -> 0.5 m
    wide = replace(VEHICLE, radius_m=0.3)
    with pytest.raises(ConfigError, match=r"\[0\.5, 1\] m over the mission; the vehicle allows \[0\.6, "):
        mission_trajectory(sc, wide)


def test_initial_distance_outside_the_bounds_is_refused(tmp_path: Path) -> None:
    sc = load_scenario("scenario2")
    sc = replace(sc, pos2_ned_m=(sc.pos1_ned_m[0], sc.pos1_ned_m[1] - 1.35, sc.pos1_ned_m[2]))
    with pytest.raises(ConfigError) as info:
        mission_trajectory(sc, VEHICLE)
    assert info.value.key == "initial" and "1.35 m apart" in str(info.value)


def test_the_commander_and_form_l_take_the_vehicles_bounds() -> None:
    sc = load_scenario("scenario2")
    lo, hi = SHORT.formation_size_bounds_m
    cmd = Commander(Trajectory(sc.reference), CommandLimits.for_vehicle(SHORT))
    ok, why = cmd.set_formation_size(0.0, 0.95)  # the default vehicle's commander accepts it
    assert not ok and f"{hi:.4g}" in why
    assert Commander(Trajectory(sc.reference), CommandLimits.for_vehicle(VEHICLE)).set_formation_size(0.0, 0.95)[0]
    assert cmd.set_formation_size(0.0, 0.9)[0]
    table = ParamTable(load_gains(), 1, form_l_range_m=SHORT.formation_size_bounds_m)
    table.bind_form_l(lambda: 1.0, lambda v: (True, ""))
    ok, reason, _ = table.set(FORM_L, 0.95)
    assert not ok and "out of range" in reason
    spec = next(s for s in table.specs if s.name == FORM_L)
    assert (spec.min, spec.max) == (pytest.approx(lo), pytest.approx(hi))
    assert hi == pytest.approx(2 * 0.5 * math.sin(math.radians(70.0)))
