"""The layering contract (pyproject.toml [tool.importlinter]) catches an import that points up.

The real packages are copied into a scratch folder; ``lint-imports`` with the project's own
contract passes on the copy as it is, and fails, naming the offending import, once a lower layer
imports a higher one.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("ground", "flightstack", "mavlink_bridge", "zenoh_link", "sim_plant", "ycable")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
TIMEOUT_S = 120  # grimp builds the import graph of ~130 modules: seconds here, generous for a loaded machine

pytestmark = pytest.mark.processes  # runs lint-imports as a process on a copy of the tree


def _copy_tree(dst: Path) -> None:
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(REPO / "pyproject.toml", dst / "pyproject.toml")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S, check=False)  # fmt: skip


@pytest.mark.parametrize(
    ("module", "upward", "expected"),
    [
        ("ground/kinematics.py", "import flightstack.laws", "ground is not allowed to import flightstack"),
        ("flightstack/laws.py", "import mavlink_bridge.gcs", "flightstack is not allowed to import mavlink_bridge"),
        ("sim_plant/plant.py", "import ycable.cli", "sim_plant is not allowed to import ycable"),
        ("ycable/outputs/result.py", "import ycable.launcher.sitl", "ycable.outputs is not allowed to import"),
    ],
)
def test_an_upward_import_breaks_the_contract(tmp_path: Path, module: str, upward: str, expected: str) -> None:
    assert LINT_IMPORTS.exists(), "lint-imports is installed with the test extras (pyproject.toml)"
    _copy_tree(tmp_path)
    clean = _lint(tmp_path)
    assert clean.returncode == 0, clean.stdout + clean.stderr
    target = tmp_path / module
    target.write_text(target.read_text() + f"\n{upward}  # noqa\n")
    broken = _lint(tmp_path)
    assert broken.returncode != 0
    assert "BROKEN" in broken.stdout and expected in broken.stdout, broken.stdout
