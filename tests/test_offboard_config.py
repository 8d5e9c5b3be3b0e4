"""Tests of :func:`ground.offboard_config.load_offboard` on configs/offboard.toml and broken copies of it."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from flightstack.attitude_setpoint import SetpointLimits
from flightstack.offboard_supervisor import OffboardSupervisor
from ground.config import VehicleParams, load_vehicle
from ground.config_file import CONFIG_DIR, ConfigError
from ground.offboard_config import OffboardConfig, load_offboard

SOURCE = CONFIG_DIR / "offboard.toml"
TEXT = SOURCE.read_text()


def variant(tmp_path: Path, key: str, value: str | None, table: str | None = None, extra: str = "") -> Path:
    """A copy of offboard.toml with ``key = ...`` replaced by ``key = value`` (None: deleted), plus ``extra``."""
    pattern = re.compile(rf"^{re.escape(key)} = .*$", re.MULTILINE)
    assert len(pattern.findall(TEXT)) == 1, key
    text = pattern.sub("" if value is None else f"{key} = {value}", TEXT)
    if table is not None:
        text = text.replace(f"[{table}]", f"[{table}]\n{extra}", 1)
    elif extra:
        text += "\n" + extra + "\n"
    path = tmp_path / "offboard.toml"
    path.write_text(text)
    return path


def load_error(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_offboard(path)
    err = info.value
    assert err.file == str(path)
    assert str(path) in str(err) and err.key in str(err)
    return err


def test_repo_file_loads() -> None:
    cfg = load_offboard()
    assert cfg == load_offboard(SOURCE)
    assert cfg.setpoint_hz == 100.0 and cfg.component_id == 191
    assert cfg.stream_rates_hz == (("LOCAL_POSITION_NED", 100.0), ("ATTITUDE_QUATERNION", 100.0))
    assert cfg.tilt_max_rad == pytest.approx(math.radians(35.0))
    assert (cfg.thrust_min, cfg.thrust_max) == (0.12, 0.9)
    assert cfg.pre_offboard_stream_s == 1.5 and cfg.mode_retry_s == 1.0 and cfg.mode_attempts == 5
    assert cfg.max_bad_samples == 5 and isinstance(cfg.max_bad_samples, int)
    assert cfg.hover_thrust is None  # "model"
    assert cfg.ardupilot_thrust_meaning == "climb_rate" and cfg.ardupilot_hold_mode == 17
    assert isinstance(cfg.component_id, int) and isinstance(cfg.mode_attempts, int)


def test_model_hover_thrust_from_vehicle_toml() -> None:
    cfg = load_offboard()
    v = load_vehicle()
    # m_q g / (4 k_f w_max^2) = 1.0 * 9.8 / 24.5
    assert cfg.hover_thrust_for(v) == pytest.approx(v.mass_kg * v.gravity_m_s2 / v.max_thrust_n)
    assert cfg.hover_thrust_for(v) == pytest.approx(0.4)
    heavy = VehicleParams(mass_kg=1.5)
    assert cfg.hover_thrust_for(heavy) == pytest.approx(0.6)


def test_configured_hover_thrust(tmp_path: Path) -> None:
    path = variant(tmp_path, "hover_thrust", "0.35")
    cfg = load_offboard(path)
    assert cfg.hover_thrust == 0.35
    assert cfg.hover_thrust_for(load_vehicle()) == 0.35
    assert cfg.hover_thrust_origin() == f"{path} [thrust] hover_thrust"  # the file it came from, not the repo's


def test_model_hover_thrust_is_credited_to_the_vehicle_model() -> None:
    assert "vehicle model" in load_offboard().hover_thrust_origin()


def test_repo_config_fits_the_controller() -> None:
    """The shipped settings construct the limits and the supervisor the controller builds from them."""
    cfg = load_offboard()
    SetpointLimits(cfg.tilt_max_rad, cfg.thrust_min, cfg.thrust_max, cfg.hover_thrust_for(load_vehicle()),
                   "thrust", cfg.climb_rate_up_m_s, cfg.climb_rate_down_m_s)  # fmt: skip
    OffboardSupervisor(cfg.pre_offboard_stream_s, cfg.mode_retry_s, cfg.mode_attempts)


def test_dataclass_defaults_match_the_issue_floors() -> None:
    d = OffboardConfig()
    assert d.setpoint_hz >= 50 and d.pre_offboard_stream_s > 1


@pytest.mark.parametrize(
    ("table", "line", "key"),
    [
        ("link", "setpoint_rate = 100.0", "link.setpoint_rate"),
        ("limits", "MPC_TILTMAX = 30.0", "limits.MPC_TILTMAX"),
        ("thrust", "hover = 0.4", "thrust.hover"),
    ],
)
def test_unknown_key(tmp_path: Path, table: str, line: str, key: str) -> None:
    path = variant(tmp_path, "component_id", "191", table=table, extra=line)
    err = load_error(path)
    assert err.key == key and "unknown key" in str(err)


def test_unknown_table(tmp_path: Path) -> None:
    err = load_error(variant(tmp_path, "component_id", "191", extra="[safety]\nx = 1"))
    assert err.key == "safety" and "unknown key" in str(err)


@pytest.mark.parametrize(
    ("key", "dotted"),
    [("setpoint_hz", "link.setpoint_hz"), ("MPC_THR_MAX", "limits.MPC_THR_MAX"), ("timeout_s", None)],
)
def test_missing_key(tmp_path: Path, key: str, dotted: str | None) -> None:
    if dotted is None:  # timeout_s appears twice ([peer], [gcs]); drop the whole [gcs] table instead
        text = TEXT.replace("[gcs]\ntimeout_s = 5.0", "")
        assert text != TEXT
        path = tmp_path / "offboard.toml"
        path.write_text(text)
        err = load_error(path)
        assert err.key == "gcs" and "missing table" in str(err)
        return
    err = load_error(variant(tmp_path, key, None))
    assert err.key == dotted and "missing" in str(err)


@pytest.mark.parametrize(("thr_min", "thr_max"), [("0.5", "0.5"), ("0.8", "0.3")])
def test_thrust_min_not_below_max(tmp_path: Path, thr_min: str, thr_max: str) -> None:
    path = variant(tmp_path, "MPC_THR_MIN", thr_min)
    path.write_text(re.sub(r"^MPC_THR_MAX = .*$", f"MPC_THR_MAX = {thr_max}", path.read_text(), flags=re.M))
    err = load_error(path)
    assert err.key == "limits.MPC_THR_MIN" and "MPC_THR_MAX" in str(err)


@pytest.mark.parametrize(
    ("key", "value", "dotted"),
    [
        ("setpoint_hz", "49.9", "link.setpoint_hz"),
        ("setpoint_hz", "10", "link.setpoint_hz"),
        ("setpoint_hz", "nan", "link.setpoint_hz"),
        ("setpoint_hz", "inf", "link.setpoint_hz"),
        ("pre_offboard_stream_s", "1.0", "mode.pre_offboard_stream_s"),
        ("pre_offboard_stream_s", "0.5", "mode.pre_offboard_stream_s"),
        ("mode_attempts", "0", "mode.mode_attempts"),
        ("mode_retry_s", "0", "mode.mode_retry_s"),
        ("thrust_meaning", '"pwm"', "ardupilot.thrust_meaning"),
        ("thrust_meaning", '"Climb_Rate"', "ardupilot.thrust_meaning"),
        ("hover_thrust", "1.2", "thrust.hover_thrust"),
        ("hover_thrust", "0.0", "thrust.hover_thrust"),
        ("hover_thrust", "-0.3", "thrust.hover_thrust"),
        ("hover_thrust", "0.05", "thrust.hover_thrust"),  # below MPC_THR_MIN
        ("hover_thrust", "0.95", "thrust.hover_thrust"),  # above MPC_THR_MAX
        ("hover_thrust", "0.12", "thrust.hover_thrust"),  # on MPC_THR_MIN: nothing left to go down with
        ("MPC_TILTMAX_AIR", "0", "limits.MPC_TILTMAX_AIR"),
        ("MPC_TILTMAX_AIR", "90", "limits.MPC_TILTMAX_AIR"),
        ("MPC_THR_MAX", "1.1", "limits.MPC_THR_MAX"),
        ("min_rate_fraction", "1.5", "telemetry.min_rate_fraction"),
        ("LOCAL_POSITION_NED", "0", "telemetry.LOCAL_POSITION_NED"),
        ("component_id", "0", "link.component_id"),
        ("component_id", "256", "link.component_id"),
        ("component_id", "191.5", "link.component_id"),
        ("hold_mode", "300", "ardupilot.hold_mode"),
        ("autopilot_heartbeat_hz", "0.5", "link.autopilot_heartbeat_hz"),
    ],
)
def test_bad_value(tmp_path: Path, key: str, value: str, dotted: str) -> None:
    err = load_error(variant(tmp_path, key, value))
    assert err.key == dotted


@pytest.mark.parametrize(
    ("key", "value", "dotted", "text"),
    [
        ("setpoint_hz", '"100"', "link.setpoint_hz", "must be a number"),
        ("setpoint_hz", "true", "link.setpoint_hz", "must be a number"),
        ("MPC_TILTMAX_AIR", "[35.0]", "limits.MPC_TILTMAX_AIR", "must be a number"),
        ("hover_thrust", '"auto"', "thrust.hover_thrust", "must be a number"),
        ("hover_thrust", "true", "thrust.hover_thrust", "must be a number"),
        ("thrust_meaning", "1", "ardupilot.thrust_meaning", "must be a string"),
        ("mode_attempts", '"5"', "mode.mode_attempts", "must be a number"),
    ],
)
def test_wrong_type(tmp_path: Path, key: str, value: str, dotted: str, text: str) -> None:
    err = load_error(variant(tmp_path, key, value))
    assert err.key == dotted and text in str(err)


def test_table_of_the_wrong_type(tmp_path: Path) -> None:
    without = TEXT.replace("[peer]\ntimeout_s = 0.5", "")
    assert without != TEXT
    path = tmp_path / "offboard.toml"
    path.write_text("peer = 0.5\n" + without)  # a top-level key must come before the first table
    err = load_error(path)
    assert err.key == "peer" and "must be a table" in str(err)


@pytest.mark.parametrize(
    ("key", "value", "dotted"),
    [
        ("mode_attempts", "2.5", "mode.mode_attempts"),
        ("max_bad_samples", "5.5", "telemetry.max_bad_samples"),
        ("hold_mode", "17.5", "ardupilot.hold_mode"),
    ],
)
def test_counts_and_mode_numbers_must_be_integers(tmp_path: Path, key: str, value: str, dotted: str) -> None:
    """Like component_id, a count or a mode number with a fraction is an error, not silently truncated.

    Fails until ground/offboard_config.py checks these as it does component_id (it int()s them).
    """
    err = load_error(variant(tmp_path, key, value))
    assert err.key == dotted and "integer" in str(err)


def test_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "offboard.toml"
    path.write_text("[link\nsetpoint_hz = 100")
    assert "invalid TOML" in str(load_error(path))
    assert "not found" in str(load_error(tmp_path / "nope.toml"))


def test_boundary_values_accepted(tmp_path: Path) -> None:
    assert load_offboard(variant(tmp_path, "setpoint_hz", "50.0")).setpoint_hz == 50.0
    assert load_offboard(variant(tmp_path, "pre_offboard_stream_s", "1.01")).pre_offboard_stream_s == 1.01
    assert load_offboard(variant(tmp_path, "thrust_meaning", '"thrust"')).ardupilot_thrust_meaning == "thrust"
    assert load_offboard(variant(tmp_path, "hold_mode", "4")).ardupilot_hold_mode == 4  # GUIDED: its stopping point


# LOITER, ALT_HOLD, POSHOLD, STABILIZE, LAND, GUIDED_NOGPS
@pytest.mark.parametrize("mode", ["5", "2", "16", "0", "9", "20"])
def test_a_hand_back_mode_that_follows_the_sticks_is_refused(tmp_path: Path, mode: str) -> None:
    """Real ArduCopter SITL without a pilot (throttle stick low) descended at 2.44 m/s in LOITER after the hand-back
    and hit the ground 3 s later (issue 15): only BRAKE and GUIDED hold without one; LAND lands; GUIDED_NOGPS is
    the mode we fly in, no hold."""
    err = load_error(variant(tmp_path, "hold_mode", mode))
    assert err.key == "ardupilot.hold_mode" and "BRAKE" in str(err) and "holds without a pilot" in str(err)


def test_the_hold_modes_are_arducopters_numbers() -> None:
    """ground/ does not import mavlink_bridge: its copy of the two mode numbers must agree with the dialect's."""
    from ground.offboard_config import ARDUPILOT_HOLD_MODES
    from mavlink_bridge.modes import COPTER_BRAKE, COPTER_GUIDED, copter_mode_name

    assert set(ARDUPILOT_HOLD_MODES) == {COPTER_BRAKE, COPTER_GUIDED}
    assert all(copter_mode_name(n) == name for n, name in ARDUPILOT_HOLD_MODES.items())
