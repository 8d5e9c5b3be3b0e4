"""The ``--px4`` launcher's pure parts: the offboard config it writes, the parameter check, who is named first."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from ground.config_file import CONFIG_DIR
from ground.offboard_config import load_offboard
from ycable.launcher.children import Child
from ycable.launcher.sitl_px4 import Px4Run, _exited, check_params, offboard_config_for


def test_the_run_folders_offboard_config_flies_the_frame_asked_for_and_nothing_else(tmp_path: Path) -> None:
    """offboard.toml copied with [frame] source set: "gps" loads as gps, every other setting as in configs/."""
    stock = load_offboard()
    for frame in ("gps", "mocap"):
        path = offboard_config_for(tmp_path, frame)
        cfg = load_offboard(path)
        assert cfg.frame.source == frame
        assert cfg.takeoff_height_m == stock.takeoff_height_m and cfg.frame.gate == stock.frame.gate


def test_an_offboard_config_without_a_frame_source_is_refused(tmp_path: Path) -> None:
    src = tmp_path / "offboard.toml"
    src.write_text((CONFIG_DIR / "offboard.toml").read_text().replace('source = "', 'xsource = "', 1))
    out = tmp_path / "out"
    out.mkdir()
    with pytest.raises(ValueError, match="no \\[frame\\] source"):
        offboard_config_for(out, "gps", src)


@dataclass
class FakeInstance:
    """Answers PARAM_REQUEST_READ from a table; unknown names time out, as PX4 does not answer them."""

    values: dict[str, float]

    def read_param(self, name: str) -> float:
        if name not in self.values:
            raise TimeoutError(name)
        return self.values[name]


def test_every_airframe_parameter_is_compared_with_what_px4_reports() -> None:
    """float32 storage passes (0.41 comes back 0.4099999964); a different value and an unknown name are named."""
    want = {"MPC_THR_HOVER": 0.41, "CA_ROTOR0_KM": 0.016, "PD_GRIPPER_EN": 1.0, "CA_ROTOR_COUNT": 4.0}
    px4 = FakeInstance({"MPC_THR_HOVER": 0.4099999964237213, "CA_ROTOR0_KM": 0.05, "CA_ROTOR_COUNT": 4.0})
    bad = check_params(px4, want)  # type: ignore[arg-type]
    assert bad == ["CA_ROTOR0_KM: set 0.016, PX4 has 0.05", "PD_GRIPPER_EN: PX4 does not know it (no PARAM_VALUE)"]


class FakeProc:
    def __init__(self, code: int | None) -> None:
        self.returncode = code
        self.pid = 1

    def poll(self) -> int | None:
        return self.returncode


def test_the_root_cause_is_named_first(tmp_path: Path) -> None:
    """A dead PX4 makes its vehicle fall and the plant fault: PX4 first, then the plant; running ones not at all."""
    run = Px4Run(tmp_path, None, 0)  # type: ignore[arg-type]
    for name, code in (("offboard2", 1), ("plant", 4), ("offboard1", None)):
        run.children.append(Child(name, FakeProc(code), tmp_path / f"{name}.log"))  # type: ignore[arg-type]
    run.px4 = [(FakeProc(None), 0, tmp_path / "a.log"), (FakeProc(-9), 1, tmp_path / "b.log")]  # type: ignore[list-item]
    names = [e.split(" ")[0] for e in _exited(run)]
    assert names == ["px4_2", "plant", "offboard2"]
    assert "code -9" in _exited(run)[0]
