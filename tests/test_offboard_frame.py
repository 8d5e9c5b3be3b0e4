"""One frame for two vehicles, end to end: the simulated vehicles' own EKF origins, reconciled by `ycable offboard`.

Scenario 1 starts the vehicles 1 m apart (vehicle 2 1 m west, y = -1). With configs/sim_estimate.toml
``source = "gps"`` each simulated vehicle's EKF origin is its own start point, so both report
LOCAL_POSITION_NED about (0, 0, -1): subtracted raw, L = 0, 1 m wrong. Real processes (plant in vehicle
mode, one ``ycable offboard`` for both vehicles), MAVLink over UDP, Zenoh between the controllers.

Without ``--arm`` nothing moves (the plant holds its start until both vehicles are armed), so the true
positions are the scenario's and the controllers' frame figures (``offboard<N>_stats.json`` "frame") are
checked against them. Timing: the verdict is logged within a few seconds of start; bounds are generous
for a loaded 2-core host.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import REPO, stop

from ground.config_file import CONFIG_DIR
from ground.scenario import load_scenario
from ground.sitl_config import load_sitl
from ycable.launcher.children import free_ports

pytestmark = [pytest.mark.processes, pytest.mark.network]
HOST = "127.0.0.1"
VERDICT_TIMEOUT_S = 40.0  # start-up (Zenoh, numba), the first accuracy reports, the peer's packet: a few seconds
RTK = {"sigma_h_m": "0.001", "sigma_v_m": "0.002"}  # RTK-like: the frame gate passes (with the origins' degE7 rounding)
SC = load_scenario("scenario1")


def config_dir(tmp_path: Path, sim_source: str, frame_source: str, gps: dict[str, str] | None = None) -> Path:
    """A copy of configs/ with sim_estimate.toml ``source`` and offboard.toml ``[frame] source`` set."""
    d = tmp_path / "configs"
    shutil.copytree(CONFIG_DIR, d)
    _sub(d / "sim_estimate.toml", r'^source = "\w+"', f'source = "{sim_source}"')
    for key, value in (gps or {}).items():
        _sub(d / "sim_estimate.toml", rf"^{key} = [0-9.]+", f"{key} = {value}")
    _sub(d / "offboard.toml", r'^source = "\w+"', f'source = "{frame_source}"')
    return d


def _sub(path: Path, pattern: str, replacement: str) -> None:
    text, n = re.subn(pattern, replacement, path.read_text(), flags=re.M)
    assert n == 1, pattern
    path.write_text(text)


def run_pair(
    tmp_path: Path, cfg: Path, wait_for: str, *extra: str, autopilot: str = "px4"
) -> tuple[list[dict[str, object]], str]:
    """Plant + both controllers until ``wait_for`` stands in the log twice (once per vehicle), then Ctrl-C;
    the two controllers' stats and the log."""
    ports = free_ports(len(load_sitl().all_ports()))
    sitl = load_sitl().with_all_ports(ports)
    p = ",".join(map(str, ports))
    out, log_path = tmp_path / "out", tmp_path / "offboard.log"
    plant = subprocess.Popen([sys.executable, "-m", "ycable", "plant", "scenario1", "--vehicle-mode", "--out",
                              str(tmp_path / "plant"), "--ports", p, "--duration", "120", "--config-dir", str(cfg),
                              "--autopilot", autopilot],
                             cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)  # fmt: skip
    try:
        argv = [sys.executable, "-m", "ycable", "offboard", "--ports", p, "--out", str(out), "--config-dir", str(cfg),
                "--autopilot", autopilot, *extra,
                "--instance", "0", "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[0]}",
                "--instance", "1", "--vehicle", f"udpin:{HOST}:{sitl.api_remote_ports[1]}"]  # fmt: skip
        with log_path.open("wb") as err:
            proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
        try:
            deadline = time.monotonic() + VERDICT_TIMEOUT_S
            while log_path.read_text().count(wait_for) < 2:
                assert time.monotonic() < deadline and proc.poll() is None, log_path.read_text()[-4000:]
                time.sleep(0.1)
            time.sleep(1.0)  # a few more verdicts
            assert stop(proc) == 0, log_path.read_text()[-3000:]
        finally:
            if proc.poll() is None:
                proc.kill()
    finally:
        stop(plant)
    stats = [json.loads((out / f"offboard{v}_stats.json").read_text()) for v in (1, 2)]
    return stats, log_path.read_text()


def latest(stats: dict[str, object]) -> dict[str, object]:
    frame = stats["frame"]
    assert isinstance(frame, dict)
    out = frame["latest"]
    assert isinstance(out, dict)
    return out


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_two_ekf_origins_one_metre_apart_give_the_true_formation_size(tmp_path: Path, autopilot: str) -> None:
    """GPS frames, RTK-like errors: each controller's L is the true 1 m within the frame's accuracy bound,
    and vehicle 2's mapped position is its true one about vehicle 1's origin; the gate passes. ArduPilot
    sends no ESTIMATOR_STATUS: its accuracy is GPS_RAW_INT's alone."""
    cfg = config_dir(tmp_path, "gps", "gps", RTK)
    stats, log = run_pair(tmp_path, cfg, "frame gate passed", autopilot=autopilot)
    true_l = 1.0  # scenario 1: vehicle 2 starts 1 m west of vehicle 1, nothing moves without --arm
    for s in stats:
        n = latest(s)
        assert n["decision"] == "pass" and n["source"] == "gps", n
        e = float(n["relative_error_m"])
        assert 0 < e < float(n["threshold_m"])
        print(f"vehicle {s['vehicle_id']}: L = {n['distance_m']:.4f} m (true {true_l}), error bound {e:.4f} m")
        assert abs(float(n["distance_m"]) - true_l) <= e, n
    n2 = latest(stats[1])
    start2 = [b - a for a, b in zip(SC.pos1_ned_m, SC.pos2_ned_m, strict=True)]
    offset = n2["offset_ned_m"]
    assert isinstance(offset, list)
    # vehicle 2's EKF origin is 1 m west of vehicle 1's, up to the two origins' GPS errors
    e_h = float(n2["relative_error_h_m"])
    assert abs(offset[1] - (-1.0)) <= e_h and abs(offset[0]) <= e_h
    pos2 = n2["position_ned_m"]
    assert isinstance(pos2, list)
    assert abs(pos2[1] - start2[1]) <= e_h
    assert "EKF origin" in log and "(GPS_GLOBAL_ORIGIN)" in log


def test_without_reconciliation_the_frame_mix_up_is_the_whole_metre(tmp_path: Path) -> None:
    """The same vehicles (own EKF origins), but the controllers are told the frame is shared ([frame] source =
    "mocap", wrongly): they subtract two frames and see L = 0 instead of 1 m, the error the frame exists for."""
    stats, _ = run_pair(tmp_path, config_dir(tmp_path, "gps", "mocap", RTK), "frame gate passed")
    for s in stats:
        n = latest(s)
        assert abs(float(n["distance_m"]) - 0.0) < 0.05, n  # both at their own origin: about 1 m wrong
        assert abs(float(n["distance_m"]) - 1.0) > 0.9


def test_gps_errors_larger_than_the_gate_refuse_to_engage_and_say_why(tmp_path: Path) -> None:
    """A standard GPS outdoors (configs/sim_estimate.toml's sigmas): armed and airborne, the controllers refuse to
    switch to OFFBOARD; the log names the numbers; the stats hold the decision."""
    cfg = config_dir(tmp_path, "gps", "gps")
    stats, log = run_pair(tmp_path, cfg, "not engaging: frame: relative position error bound", "--arm")
    assert "-> offboard" not in log and "OFFBOARD: flying" not in log  # never asked for OFFBOARD
    for s in stats:
        assert s["armed"] and s["setpoints"] > 0  # armed, streaming, waiting (then Ctrl-C: handed back)
        n = latest(s)
        assert n["decision"] == "refuse" and float(n["relative_error_m"]) > float(n["threshold_m"]), n
    m = re.search(r"relative position error bound ([0-9.]+) m .* above ([0-9.]+) m", log)
    threshold_m = 0.05 * min(0.5, 2 * 0.707 - 1.0)  # offboard.toml 0.05 x min(smallest L_d, 2 l_q - largest L_d)
    assert float(latest(stats[0])["threshold_m"]) == pytest.approx(threshold_m, rel=1e-9)
    assert m is not None and float(m.group(1)) > 1.0 and float(m.group(2)) == pytest.approx(threshold_m, abs=5e-4)


def test_gate_warn_lets_the_same_frame_through_loudly(tmp_path: Path) -> None:
    cfg = config_dir(tmp_path, "gps", "gps")
    _sub(cfg / "offboard.toml", r'^gate = "enforce"', 'gate = "warn"')
    stats, log = run_pair(tmp_path, cfg, "OFFBOARD: flying the formation", "--arm")
    assert "FRAME GATE OFF" in log and log.count("frame gate overridden") == 2
    for s in stats:
        frame = s["frame"]
        assert isinstance(frame, dict) and frame["engaged_on"]["decision"] == "overridden"
