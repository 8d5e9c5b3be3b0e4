"""Tests of the TOML config loaders: the shipped files load, broken copies fail naming file and dotted key."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from ground.config import Gains, VehicleParams, load_gains, load_vehicle
from ground.config_file import CONFIG_DIR, ConfigError
from ground.scenario import SCENARIO_DIR, Scenario, load_scenario
from ground.sitl_config import load_sitl

GAINS_TEXT = (CONFIG_DIR / "gains.toml").read_text()
VEHICLE_TEXT = (CONFIG_DIR / "vehicle.toml").read_text()
SCENARIO1_TEXT = (SCENARIO_DIR / "scenario1.toml").read_text()
HEADER = re.compile(r"^\s*\[\[?([^\]]+)\]\]?")


def _set_key(text: str, table: str, key: str, value: str | None, occurrence: int = 0) -> str:
    """Replace ``key = ...`` in the ``occurrence``-th ``[table]`` / ``[[table]]`` (None deletes the line)."""
    lines = text.splitlines()
    seen = -1
    current = ""
    for i, line in enumerate(lines):
        m = HEADER.match(line)
        if m:
            current = m.group(1).strip()
            if current == table:
                seen += 1
            continue
        if current == table and seen == occurrence and re.match(rf"\s*{re.escape(key)}\s*=", line):
            if value is None:
                del lines[i]
            else:
                lines[i] = f"{key} = {value}"
            return "\n".join(lines) + "\n"
    raise AssertionError(f"{table}.{key} not found in the template")


def _add_key(text: str, table: str, line: str) -> str:
    """Insert ``line`` right after the ``[table]`` header."""
    out = re.sub(rf"^\[{re.escape(table)}\]\s*$", f"[{table}]\n{line}", text, count=1, flags=re.M)
    assert out != text, table
    return out


def _drop_table(text: str, table: str) -> str:
    """Remove ``[table]`` with all its keys."""
    lines = text.splitlines()
    out, skipping = [], False
    for line in lines:
        m = HEADER.match(line)
        if m:
            skipping = m.group(1).strip() == table
        if not skipping:
            out.append(line)
    assert len(out) < len(lines), table
    return "\n".join(out) + "\n"


def _expect_error(load: Callable[[Path], object], path: Path, key: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load(path)
    err = info.value
    assert str(path) in str(err), f"message must name the file: {err}"
    assert re.search(rf"(^|[\s:]){re.escape(key)}:", str(err)), f"message must name the key {key!r}: {err}"
    assert err.key == key and err.file == str(path)
    return err


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ----------------------------------------------------------------------------------------------
# shipped configs


def test_shipped_vehicle_loads_with_table2_values() -> None:
    """configs/vehicle.toml loads; Table 2 masses and cables, thrust-to-weight 2.5."""
    v = load_vehicle()
    assert isinstance(v, VehicleParams)
    assert (v.mass_kg, v.payload_mass_kg, v.lower_cable_m, v.upper_cable_m) == (1.0, 0.05, 0.5, 0.707)
    assert v.max_thrust_n == pytest.approx(2.5 * v.mass_kg * v.gravity_m_s2)
    assert not v.rotor.ideal


def test_shipped_gains_load_with_table3_values() -> None:
    """configs/gains.toml loads with Table 3's gains and T = epsilon T* of (59)."""
    g = load_gains()
    assert isinstance(g, Gains)
    assert (g.channels["x"].kp, g.channels["x"].kd, g.channels["x"].alpha, g.channels["x"].beta) == (3, 2, 5, 5)
    assert (g.channels["z"].kp, g.channels["z"].kd) == (0.5, 1.0)
    assert (g.channels["phi"].kp, g.channels["theta"].kd) == (20.0, 20.0)
    assert g.ude_time_constant("z") == pytest.approx(0.04)
    assert g.with_epsilon(2.0).ude_time_constant("x") == pytest.approx(2.0)
    assert (g.observer_l1, g.observer_l2) == (100.0, 100.0)
    assert g.max_tilt_rad == pytest.approx(math.radians(35.0))


@pytest.mark.parametrize("name", ["scenario1", "scenario2", "scenario3", "scenario4"])
def test_shipped_scenarios_load(name: str) -> None:
    """Every shipped scenario loads by name and starts in the paper's initial formation."""
    sc = load_scenario(name)
    assert isinstance(sc, Scenario)
    assert sc.name == name
    assert sc.pos1_ned_m == (0.0, 0.0, -1.0) and sc.pos2_ned_m == (0.0, -1.0, -1.0)
    assert sc.duration_s > 0 and sc.reference.formation_size_m == 1.0


def test_scenario3_has_corridor_walls() -> None:
    """Scenario 3 carries its two corridor walls and the vehicle radius."""
    sc = load_scenario("scenario3")
    assert [w.name for w in sc.walls] == ["left", "right"]
    assert sc.vehicle_radius_m == 0.2


def test_loaders_accept_paths(tmp_path: Path) -> None:
    """load_gains / load_vehicle / load_scenario take a path to a copy anywhere on disk."""
    g = _write(tmp_path, "my_gains.toml", GAINS_TEXT)
    v = _write(tmp_path, "my_vehicle.toml", VEHICLE_TEXT)
    s = _write(tmp_path, "my_scenario.toml", SCENARIO1_TEXT)
    assert load_gains(g) == load_gains()
    assert load_vehicle(v) == load_vehicle()
    assert load_scenario(s).reference == load_scenario("scenario1").reference
    assert load_scenario(str(s)).reference == load_scenario("scenario1").reference


def test_missing_file_names_the_file(tmp_path: Path) -> None:
    """A path that does not exist is a ConfigError naming the file."""
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=re.escape(str(path))):
        load_gains(path)


def test_unknown_scenario_name_lists_known_ones() -> None:
    """A scenario name without a file is a ConfigError listing the shipped scenarios."""
    with pytest.raises(ConfigError, match="scenario1"):
        load_scenario("scenario_does_not_exist")


def test_invalid_toml_is_config_error(tmp_path: Path) -> None:
    """A syntax error is reported as a ConfigError naming the file, not a raw TOMLDecodeError."""
    path = _write(tmp_path, "gains.toml", GAINS_TEXT + "\nthis is = = not toml\n")
    with pytest.raises(ConfigError, match=re.escape(str(path))):
        load_gains(path)


def test_sitl_hil_transport_is_tcp_or_unix(tmp_path: Path) -> None:
    """[hil] transport: "tcp" by default (a sitl.toml without the key still loads), "unix" accepted, anything
    else a ConfigError naming the file and the key."""
    text = (CONFIG_DIR / "sitl.toml").read_text()
    assert load_sitl().hil_transport == "tcp"
    without = _write(tmp_path, "without.toml", re.sub(r"(?m)^transport = .*$", "", text))
    assert load_sitl(without).hil_transport == "tcp"
    unix = _write(tmp_path, "unix.toml", re.sub(r'(?m)^transport = "tcp"', 'transport = "unix"', text))
    sitl = load_sitl(unix)
    assert sitl.hil_transport == "unix" and sitl.hil_address(1)[1] == f"\0ycable-hil-{sitl.hil_ports[1]}"
    bad = _write(tmp_path, "bad.toml", re.sub(r'(?m)^transport = "tcp"', 'transport = "udp"', text))
    with pytest.raises(ConfigError, match=rf"{re.escape(str(bad))}.*hil\.transport"):
        load_sitl(bad)


# ----------------------------------------------------------------------------------------------
# broken gains.toml


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [
        ("channel.x", "kp", "-3.0"),
        ("channel.z", "kd", "0.0"),
        ("channel.phi", "kp", "-20.0"),
        ("channel.psi", "kp", "0"),
    ],
)
def test_gains_violating_stability_condition_1(tmp_path: Path, table: str, key: str, value: str) -> None:
    """k_p, k_d <= 0 in any channel violates Stability Condition 1 and names channel.<c>.<k>."""
    path = _write(tmp_path, "gains.toml", _set_key(GAINS_TEXT, table, key, value))
    err = _expect_error(load_gains, path, f"{table}.{key}")
    assert "Stability Condition 1" in str(err)


@pytest.mark.parametrize(("channel", "key"), [("y", "alpha"), ("psi", "beta"), ("z", "alpha")])
def test_gains_zero_alpha_or_beta_fails_sum_condition(tmp_path: Path, channel: str, key: str) -> None:
    """alpha = 0 (or beta = 0) gives alpha_1 + alpha_2 = 0, which Stability Condition 1 forbids."""
    path = _write(tmp_path, "gains.toml", _set_key(GAINS_TEXT, f"channel.{channel}", key, "0.0"))
    err = _expect_error(load_gains, path, f"channel.{channel}.{key}")
    assert f"{key}_1 + {key}_2" in str(err)


@pytest.mark.parametrize(
    ("table", "key", "value", "dotted"),
    [
        ("channel.x", "kp", '"3.0"', "channel.x.kp"),
        ("channel.theta", "kd", "true", "channel.theta.kd"),
        ("rates", "attitude_hz", '"fast"', "rates.attitude_hz"),
        ("observer", "l1", "[100.0]", "observer.l1"),
        ("channel.z", "t_star_s", "nan", "channel.z.t_star_s"),
    ],
)
def test_gains_wrong_type_names_key(tmp_path: Path, table: str, key: str, value: str, dotted: str) -> None:
    """A string, boolean, list or NaN where a number is expected names the dotted key."""
    path = _write(tmp_path, "gains.toml", _set_key(GAINS_TEXT, table, key, value))
    _expect_error(load_gains, path, dotted)


def test_gains_top_level_epsilon_must_be_positive(tmp_path: Path) -> None:
    """epsilon <= 0 breaks the mapping (59) and names the key ``epsilon``."""
    path = _write(tmp_path, "gains.toml", GAINS_TEXT.replace("epsilon = 1.0", "epsilon = 0.0", 1))
    _expect_error(load_gains, path, "epsilon")


@pytest.mark.parametrize(
    ("table", "line", "dotted"),
    [
        ("channel.x", "kpp = 3.0", "channel.x.kpp"),
        ("limits", "max_tilt_degs = 30.0", "limits.max_tilt_degs"),
        ("channel.phi", "alpha = 5.0", "channel.phi.alpha"),  # alpha/beta do not exist in the eta channels
    ],
)
def test_gains_unknown_key_is_rejected(tmp_path: Path, table: str, line: str, dotted: str) -> None:
    """A typo'd extra key is an error (it must not silently fall back to a default)."""
    path = _write(tmp_path, "gains.toml", _add_key(GAINS_TEXT, table, line))
    err = _expect_error(load_gains, path, dotted)
    assert "unknown key" in str(err)


def test_gains_unknown_top_level_key_is_rejected(tmp_path: Path) -> None:
    """A misspelt top-level key next to epsilon is an error naming it."""
    path = _write(tmp_path, "gains.toml", "epsilonn = 2.0\n" + GAINS_TEXT)
    _expect_error(load_gains, path, "epsilonn")


def test_gains_misspelt_key_is_reported_missing(tmp_path: Path) -> None:
    """Renaming kd to kdd in channel.y reports the missing channel.y.kd (read before the typo check)."""
    text = _set_key(GAINS_TEXT, "channel.y", "kd", None)
    text = _add_key(text, "channel.y", "kdd = 2.0")
    path = _write(tmp_path, "gains.toml", text)
    err = _expect_error(load_gains, path, "channel.y.kd")
    assert "missing" in str(err)


@pytest.mark.parametrize("table", ["observer", "limits", "rates", "attitude_reference", "channel.theta"])
def test_gains_missing_table(tmp_path: Path, table: str) -> None:
    """Dropping a whole table is a 'missing table' error naming it."""
    path = _write(tmp_path, "gains.toml", _drop_table(GAINS_TEXT, table))
    err = _expect_error(load_gains, path, table)
    assert "missing table" in str(err)


SHIPPED_ATTITUDE_HZ = load_gains().attitude_hz


@pytest.mark.parametrize("ratio", [2.5, 0.5, 1.0 / 0.96])
def test_gains_position_rate_must_divide_attitude_rate(tmp_path: Path, ratio: float) -> None:
    """position_hz must divide attitude_hz: ratios 2.5, 0.5 and 0.96 are rejected under rates.position_hz."""
    text = _set_key(GAINS_TEXT, "rates", "position_hz", repr(SHIPPED_ATTITUDE_HZ / ratio))
    path = _write(tmp_path, "gains.toml", text)
    _expect_error(load_gains, path, "rates.position_hz")


def test_gains_position_rate_dividing_attitude_rate_is_accepted(tmp_path: Path) -> None:
    """position_hz = attitude_hz / 5 divides attitude_hz and loads."""
    text = _set_key(GAINS_TEXT, "rates", "position_hz", repr(SHIPPED_ATTITUDE_HZ / 5.0))
    path = _write(tmp_path, "gains.toml", text)
    assert load_gains(path).position_hz == SHIPPED_ATTITUDE_HZ / 5.0


def test_gains_thrust_ratio_order(tmp_path: Path) -> None:
    """min_thrust_ratio must be below max_thrust_ratio."""
    path = _write(tmp_path, "gains.toml", _set_key(GAINS_TEXT, "limits", "min_thrust_ratio", "0.96"))
    _expect_error(load_gains, path, "limits.min_thrust_ratio")


def test_gains_tilt_limit_range(tmp_path: Path) -> None:
    """max_tilt_deg must lie in (0, 90)."""
    path = _write(tmp_path, "gains.toml", _set_key(GAINS_TEXT, "limits", "max_tilt_deg", "90.0"))
    _expect_error(load_gains, path, "limits.max_tilt_deg")


# ----------------------------------------------------------------------------------------------
# broken vehicle.toml


@pytest.mark.parametrize(
    ("table", "key", "value"),
    [
        ("quadrotor", "mass_kg", "0.0"),
        ("quadrotor", "mass_kg", '"1 kg"'),
        ("payload", "lower_cable_m", "-0.5"),
        ("rotor", "model", '"electric"'),
        ("rotor", "max_speed_rad_s", "0"),
        ("quadrotor", "radius_m", "0"),
        ("payload", "max_cable_angle_deg", "90"),  # the upper cables straight: L = 2 l_q, the singular geometry
        ("payload", "max_cable_angle_deg", "0"),
    ],
)
def test_vehicle_bad_value_names_key(tmp_path: Path, table: str, key: str, value: str) -> None:
    """Out-of-range or wrongly typed vehicle parameters name table.key."""
    path = _write(tmp_path, "vehicle.toml", _set_key(VEHICLE_TEXT, table, key, value))
    _expect_error(load_vehicle, path, f"{table}.{key}")


def test_vehicle_negative_inertia_component(tmp_path: Path) -> None:
    """A non-positive inertia component names quadrotor.inertia_kg_m2."""
    path = _write(tmp_path, "vehicle.toml", _set_key(VEHICLE_TEXT, "quadrotor", "inertia_kg_m2", "[0.01, -0.01, 0.01]"))
    _expect_error(load_vehicle, path, "quadrotor.inertia_kg_m2")


def test_vehicle_too_weak_to_lift(tmp_path: Path) -> None:
    """A rotor whose total maximum thrust cannot lift the vehicle and its payload share is rejected."""
    path = _write(tmp_path, "vehicle.toml", _set_key(VEHICLE_TEXT, "rotor", "thrust_coeff", "2.0e-6"))
    _expect_error(load_vehicle, path, "rotor.thrust_coeff")


def test_vehicle_unknown_key_and_missing_table(tmp_path: Path) -> None:
    """A typo'd key in [payload] and a missing [environment] table are both named."""
    path = _write(tmp_path, "vehicle.toml", _add_key(VEHICLE_TEXT, "payload", "mas_kg = 0.05"))
    _expect_error(load_vehicle, path, "payload.mas_kg")
    path = _write(tmp_path, "vehicle2.toml", _drop_table(VEHICLE_TEXT, "environment"))
    _expect_error(load_vehicle, path, "environment")


def test_vehicle_formation_bounds_follow_the_cables_and_the_vehicle_size(tmp_path: Path) -> None:
    """The formation sizes the stacks accept come from vehicle.toml: [2 radius, 2 l_q sin(max cable angle)]; a
    vehicle too wide for its cables is refused, naming quadrotor.radius_m."""
    lo, hi = load_vehicle().formation_size_bounds_m
    assert lo == pytest.approx(0.4) and hi == pytest.approx(2 * 0.707 * math.sin(math.radians(70.0)))
    short = load_vehicle(_write(tmp_path, "short.toml", _set_key(VEHICLE_TEXT, "payload", "upper_cable_m", "0.5")))
    assert short.formation_size_bounds_m[1] == pytest.approx(math.sin(math.radians(70.0)))
    wide = _write(tmp_path, "wide.toml", _set_key(VEHICLE_TEXT, "quadrotor", "radius_m", "0.7"))
    err = _expect_error(load_vehicle, wide, "quadrotor.radius_m")
    assert "1.4 m" in str(err) and "1.3287" in str(err)


# ----------------------------------------------------------------------------------------------
# broken scenario files


def test_scenario_vehicle2_off_formation(tmp_path: Path) -> None:
    """Vehicle 2 must start at vehicle 1 + Delta_d(0) of (31); 1.2 m instead of 1 m is rejected."""
    text = SCENARIO1_TEXT.replace("vehicle2_pos_ned_m = [0.0, -1.0, -1.0]", "vehicle2_pos_ned_m = [0.0, -1.2, -1.0]")
    path = _write(tmp_path, "scenario.toml", text)
    _expect_error(load_scenario, path, "initial.vehicle2_pos_ned_m")


def test_scenario_formation_follows_initial_yaw(tmp_path: Path) -> None:
    """With yaw_rad = pi/2 the formation of (31) puts vehicle 2 at +L along x, and that position loads."""
    text = _set_key(SCENARIO1_TEXT, "reference", "yaw_rad", repr(math.pi / 2))
    path = _write(tmp_path, "bad.toml", text)
    _expect_error(load_scenario, path, "initial.vehicle2_pos_ned_m")
    text = _set_key(text, "initial", "vehicle2_pos_ned_m", "[1.0, 0.0, -1.0]")
    assert load_scenario(_write(tmp_path, "good.toml", text)).pos2_ned_m == (1.0, 0.0, -1.0)


def test_scenario_vehicle1_not_at_reference_start(tmp_path: Path) -> None:
    """The reference must start where vehicle 1 starts."""
    path = _write(tmp_path, "scenario.toml", _set_key(SCENARIO1_TEXT, "reference", "x_m", "0.5"))
    _expect_error(load_scenario, path, "initial.vehicle1_pos_ned_m")


@pytest.mark.parametrize(
    ("occurrence", "key", "value", "dotted"),
    [
        (0, "kind", '"jump"', "reference.segments[0].kind"),
        (2, "kind", '"spline"', "reference.segments[2].kind"),
        (1, "channel", '"altitude"', "reference.segments[1].channel"),
        (3, "duration_s", "0.0", "reference.segments[3].duration_s"),
        (0, "start_s", '"ten"', "reference.segments[0].start_s"),
    ],
)
def test_scenario_bad_segment_names_index(tmp_path: Path, occurrence: int, key: str, value: str, dotted: str) -> None:
    """An unknown segment kind or channel, a zero duration or a string start names reference.segments[i].key."""
    text = _set_key(SCENARIO1_TEXT, "reference.segments", key, value, occurrence)
    path = _write(tmp_path, "scenario.toml", text)
    _expect_error(load_scenario, path, dotted)


def test_scenario_unknown_key_in_segment(tmp_path: Path) -> None:
    """A typo inside a segment (chnage) is an unknown key; the real key is then missing first."""
    text = _set_key(SCENARIO1_TEXT, "reference.segments", "change", "-3.0\nchnage = 1.0", 0)
    path = _write(tmp_path, "scenario.toml", text)
    _expect_error(load_scenario, path, "reference.segments[0].chnage")


def test_scenario_missing_table(tmp_path: Path) -> None:
    """A scenario without [plant] is a 'missing table' error naming plant."""
    path = _write(tmp_path, "scenario.toml", _drop_table(SCENARIO1_TEXT, "plant"))
    err = _expect_error(load_scenario, path, "plant")
    assert "missing table" in str(err)


def test_scenario_negative_orbit_radius_is_a_left_turn(tmp_path: Path) -> None:
    """orbit_radius_m < 0 is accepted (a left-hand coordinated turn); a non-number is not."""
    path = _write(tmp_path, "scenario.toml", _add_key(SCENARIO1_TEXT, "reference", "orbit_radius_m = -5.0"))
    assert load_scenario(str(path)).reference.orbit_radius_m == -5.0
    path = _write(tmp_path, "scenario.toml", _add_key(SCENARIO1_TEXT, "reference", 'orbit_radius_m = "left"'))
    _expect_error(load_scenario, path, "reference.orbit_radius_m")
