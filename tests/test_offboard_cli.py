"""`ycable offboard` as a real process: it refuses what it cannot fly (a bad config, no autopilot, the wrong
autopilot), flies both vehicles from one process, and leaves its records even when killed outright."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from processes import VehicleProcess, stop, vehicle_mode_plant

from flightstack.offboard_supervisor import Phase
from ground.config_file import CONFIG_DIR
from ground.offboard_config import load_offboard
from ground.sitl_config import load_sitl
from ycable.launcher.children import free_ports
from ycable.offboard.recorder import PHASES, load_rows

pytestmark = pytest.mark.processes  # ycable offboard as a real process

REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
ENGAGE_TIMEOUT_S = 30.0  # arming, 1.5 s of stream, the switch: a few seconds here, generous for a loaded host
ENGAGED_S = 2.0  # formation flight before the kill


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


def offboard_both(plant: VehicleProcess, out: Path, log_path: Path, *extra: str) -> subprocess.Popen[bytes]:
    """One ``ycable offboard --arm`` process flying both vehicles of ``plant``; its log goes to ``log_path``."""
    sitl = load_sitl().with_all_ports(plant.ports)
    argv = [sys.executable, "-m", "ycable", "offboard", "--arm", "--ports", ",".join(map(str, plant.ports)),
            "--out", str(out), *extra,
            "--instance", "0", "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[0]}",
            "--instance", "1", "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[1]}"]  # fmt: skip
    with log_path.open("wb") as err:
        return subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)


def wait_for_log(log_path: Path, text: str, count: int, timeout_s: float = 30.0) -> None:
    """Until ``text`` stands ``count`` times in the log (arming, 1.5 s of stream, the switch: a few seconds here,
    generous for a loaded host); fails with the log's tail."""
    deadline = time.monotonic() + timeout_s
    while log_path.read_text().count(text) < count:
        if time.monotonic() > deadline:
            raise AssertionError(log_path.read_text()[-3000:])
        time.sleep(0.1)


def watch_then_stop(proc: subprocess.Popen[bytes], log_path: Path, text: str, count: int, hold_s: float) -> str:
    """Until ``text`` stands ``count`` times in the log, then ``hold_s`` more (time for a controller that ignored
    what it logged to act on it), then Ctrl-C (its clean exit, which must be 0); the whole log."""
    try:
        wait_for_log(log_path, text, count, ENGAGE_TIMEOUT_S)
        time.sleep(hold_s)
        assert stop(proc) == 0, log_path.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
    return log_path.read_text()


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
    # real time: two controllers in one process at twice real time on a loaded 2-core machine once got 58 %
    # of their telemetry rate (a fresh-clone make test, 2026-12-21), and the telemetry watchdog rightly handed
    # back; what this test checks (one process, two peers, exit at the end) does not need the speed-up
    speed = "1"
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


def test_a_controller_killed_outright_leaves_its_rows_and_stats(tmp_path: Path) -> None:
    """SIGKILL gives no chance to write anything at the end: rows and stats must already be on disk."""
    with vehicle_mode_plant(tmp_path, com_of_loss_t_s=1.0) as plant:
        out = tmp_path / "out"
        proc = offboard_both(plant, out, tmp_path / "offboard.stderr.log")
        try:
            stats_file = out / "offboard1_stats.json"
            deadline = time.monotonic() + ENGAGE_TIMEOUT_S
            while time.monotonic() < deadline:  # the 1 s checkpoints say when the formation flies
                if stats_file.exists() and json.loads(stats_file.read_text())["phase"] == Phase.ENGAGED.value:
                    break
                time.sleep(0.1)
            else:
                raise AssertionError((tmp_path / "offboard.stderr.log").read_text()[-3000:])
            time.sleep(ENGAGED_S)
            proc.kill()
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
    for vid in (1, 2):
        rows = load_rows(out, vid)
        engaged = rows[rows[:, 3] == PHASES.index(Phase.ENGAGED)]
        # at 100 Hz, ENGAGED_S of flight minus what the last unflushed chunk and a checkpoint period hold
        assert len(engaged) >= (ENGAGED_S - 0.5) * load_offboard().setpoint_hz, (vid, len(engaged))
        assert np.isfinite(engaged[:, 4:8]).all()  # the setpoints of those ticks, whole
        stats = json.loads((out / f"offboard{vid}_stats.json").read_text())
        assert stats["phase"] == Phase.ENGAGED.value and stats["setpoints"] > 0


def test_an_autopilot_whose_offboard_loss_timeout_is_too_long_is_not_flown(tmp_path: Path) -> None:
    """COM_OF_LOSS_T read back at connect (PARAM_REQUEST_READ): 5 s is refused, nothing is armed."""
    with vehicle_mode_plant(tmp_path, com_of_loss_t_s=5.0) as plant:
        out, log_path = tmp_path / "out", tmp_path / "offboard.stderr.log"
        proc = offboard_both(plant, out, log_path)
        refusal = "refusing to fly this vehicle: COM_OF_LOSS_T 5 s above 1 s"
        log = watch_then_stop(proc, log_path, refusal, 2, 2.0)  # 2 s: past the pre-offboard stream, when it would arm
        assert log.count(refusal) == 2, log[-3000:]  # both vehicles
        assert "-> arm" not in log and "streaming setpoints" not in log
        assert stop(plant.proc) == 0
    stats = json.loads((plant.out / "plant_stats.json").read_text())
    assert [v["armed"] for v in stats["vehicles"]] == [False, False]
    for vid in (1, 2):
        s = json.loads((out / f"offboard{vid}_stats.json").read_text())
        assert s["autopilot_params"]["COM_OF_LOSS_T"] == pytest.approx(5.0) and s["setpoints"] == 0


def test_below_the_engage_height_the_formation_is_not_opened(tmp_path: Path) -> None:
    """The vehicles hover 1 m above home; with min_engage_height_m = 2 they are armed and streamed to but never
    switched to OFFBOARD: the formation must not open on (or near) the ground."""
    config = config_with(tmp_path, r"^min_engage_height_m = [0-9.]+", "min_engage_height_m = 2.0")
    with vehicle_mode_plant(tmp_path, com_of_loss_t_s=1.0) as plant:
        log_path = tmp_path / "offboard.stderr.log"
        proc = offboard_both(plant, tmp_path / "out", log_path, "--offboard-config", str(config))
        waiting = "waiting: lower than 2 m above home (the engage height): take off first"
        log = watch_then_stop(
            proc, log_path, waiting, 2, 3.0
        )  # 3 s: twice the pre-offboard stream, when it would switch
        for vid in (1, 2):
            assert f"vehicle {vid}: {waiting}" in log, log[-3000:]
        assert "-> offboard" not in log and log.count(waiting) == 2  # said once each, not every tick
        assert stop(plant.proc) == 0
    stats = json.loads((plant.out / "plant_stats.json").read_text())
    assert [v["mode"] for v in stats["vehicles"]] == ["POSCTL", "POSCTL"]  # never OFFBOARD
