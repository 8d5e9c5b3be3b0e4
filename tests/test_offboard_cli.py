"""`ycable offboard` refuses what it cannot fly: a bad config, no autopilot, the wrong autopilot (real processes)."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import stop

from ground.config_file import CONFIG_DIR
from ground.sitl_config import load_sitl
from ycable.launcher.children import free_ports

pytestmark = pytest.mark.processes  # ycable offboard as a real process

REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"


def offboard(tmp_path: Path, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    sitl = load_sitl().with_all_ports(free_ports(len(load_sitl().all_ports())))
    argv = [sys.executable, "-m", "ycable", "offboard", "--instance", "0", "--out", str(tmp_path / "out"),
            "--ports", ",".join(map(str, sitl.all_ports())), *args]  # fmt: skip
    return subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def config_with(tmp_path: Path, pattern: str, replacement: str) -> Path:
    text = (CONFIG_DIR / "offboard.toml").read_text()
    new, n = re.subn(pattern, replacement, text, flags=re.M)
    assert n == 1
    path = tmp_path / "offboard.toml"
    path.write_text(new)
    return path


def test_a_bad_config_exits_2_naming_file_and_key(tmp_path: Path) -> None:
    bad = config_with(tmp_path, r"^MPC_THR_MIN = [0-9.]+", "MPC_THR_MIN = 0.95")
    t0 = time.monotonic()
    proc = offboard(tmp_path, "--vehicle", f"udpin:{HOST}:{free_ports(1)[0]}", "--offboard-config", str(bad))
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "limits.MPC_THR_MIN" in proc.stderr
    assert time.monotonic() - t0 < 20.0  # and it does not hang on its open sessions


def test_no_autopilot_heartbeat_exits_3(tmp_path: Path) -> None:
    cfg = config_with(tmp_path, r"^heartbeat_wait_s = [0-9.]+", "heartbeat_wait_s = 1.0")
    proc = offboard(tmp_path, "--vehicle", f"udpin:{HOST}:{free_ports(1)[0]}", "--offboard-config", str(cfg))
    assert proc.returncode == 3
    assert "no autopilot HEARTBEAT" in proc.stderr


def test_the_wrong_autopilot_is_refused(tmp_path: Path) -> None:
    """A PX4 vehicle on the link but --autopilot ardupilot: its modes would mean something else. Exit 3."""
    sitl = load_sitl().with_all_ports(free_ports(len(load_sitl().all_ports())))
    ports = ",".join(map(str, sitl.all_ports()))
    plant = subprocess.Popen([sys.executable, "-m", "ycable", "plant", "scenario1", "--vehicle-mode", "--out",
                              str(tmp_path / "plant"), "--ports", ports, "--duration", "60"], cwd=REPO,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip
    try:
        argv = [sys.executable, "-m", "ycable", "offboard", "--instance", "0", "--autopilot", "ardupilot",
                "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[0]}", "--out", str(tmp_path / "out"),
                "--ports", ports]  # fmt: skip
        proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=30)
        assert proc.returncode == 3
        assert "runs MAV_AUTOPILOT 12, not ardupilot" in proc.stderr
        assert "-> arm" not in proc.stderr and "-> offboard" not in proc.stderr  # nothing was commanded
    finally:
        stop(plant)


def test_one_process_flies_both_vehicles(tmp_path: Path) -> None:
    """`--instance 0 --vehicle A --instance 1 --vehicle B`: both controllers in one process, still peers
    over Zenoh; with --exit-at-end it flies the mission, hands both back and exits 0 by itself."""
    sitl = load_sitl().with_all_ports(free_ports(len(load_sitl().all_ports())))
    ports = ",".join(map(str, sitl.all_ports()))
    speed = "2"
    plant = subprocess.Popen([sys.executable, "-m", "ycable", "plant", "scenario1", "--vehicle-mode", "--out",
                              str(tmp_path / "plant"), "--ports", ports, "--duration", "90", "--speed", speed],
                             cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)  # fmt: skip
    try:
        argv = [sys.executable, "-m", "ycable", "offboard", "--arm", "--exit-at-end", "--duration", "12",
                "--speed", speed, "--ports", ports, "--out", str(tmp_path / "out"),
                "--instance", "0", "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[0]}",
                "--instance", "1", "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[1]}"]  # fmt: skip
        proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr[-3000:]
        err = proc.stderr
        assert "vehicle 1: formation engaged: mission clock started" in err
        assert "vehicle 1: handing back to the autopilot's hold: mission complete" in err
        assert "vehicle 2: handing back to the autopilot's hold: peer handed its vehicle back" in err
        assert err.count("the autopilot holds") == 2
    finally:
        stop(plant)
