"""configs/offboard.toml [frame]: loaded typed, and every bad value refused naming the file and key."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ground.config_file import CONFIG_DIR, ConfigError
from ground.offboard_config import FrameConfig, load_offboard

TEXT = (CONFIG_DIR / "offboard.toml").read_text()


def with_line(tmp_path: Path, pattern: str, line: str) -> Path:
    text, n = re.subn(pattern, line, TEXT, flags=re.M)
    assert n == 1, pattern
    path = tmp_path / "offboard.toml"
    path.write_text(text)
    return path


def test_the_repo_frame_is_mocap_enforced() -> None:
    f = load_offboard().frame
    assert f == FrameConfig(source="mocap", mocap_accuracy_m=0.005, formation_origin=None)
    assert f.gate == "enforce" and f.max_relative_error_fraction == 0.05


def test_a_configured_formation_origin_is_read(tmp_path: Path) -> None:
    path = with_line(tmp_path, r"^formation_origin = .*$", "formation_origin = [47.3977, 8.5456, 488.0]")
    assert load_offboard(path).frame.formation_origin == (47.3977, 8.5456, 488.0)


@pytest.mark.parametrize(
    ("pattern", "line", "key"),
    [
        (r'^source = "mocap"', 'source = "rtk"', "frame.source"),
        (r'^gate = "enforce"', 'gate = "off"', "frame.gate"),
        (r"^formation_origin = .*$", 'formation_origin = "vehicle2"', "frame.formation_origin"),
        (r"^formation_origin = .*$", "formation_origin = [91.0, 8.5, 400.0]", "frame.formation_origin"),
        (r"^formation_origin = .*$", "formation_origin = [47.0, 8.5]", "frame.formation_origin"),
        (
            r"^max_relative_error_fraction = .*$",
            "max_relative_error_fraction = 0.0",
            "frame.max_relative_error_fraction",
        ),
        (r"^mocap_accuracy_m = .*$", "mocap_accuracy_m = -0.01", "frame.mocap_accuracy_m"),
        (r"^\[frame\].*$", "[frame]\nsourc = 1", "frame.sourc"),
    ],
)
def test_bad_frame_values_name_file_and_key(tmp_path: Path, pattern: str, line: str, key: str) -> None:
    path = with_line(tmp_path, pattern, line)
    with pytest.raises(ConfigError) as info:
        load_offboard(path)
    assert str(path) in str(info.value) and key in str(info.value), str(info.value)
