"""`ycable sitl scenario1 --offboard` end to end: real processes, MAVLink over UDP, Zenoh between controllers.

The plant runs in vehicle mode (two PX4-like vehicles on their offboard ports), one `ycable offboard`
per vehicle arms it, streams setpoints, switches it to OFFBOARD, flies the whole of scenario 1 with
its peer and hands back to hold at the end. Run in real time: the controllers' timeouts are in vehicle
time, and at 2x the 0.3 s stale-telemetry timeout was 150 ms of wall time, which a 161 ms stall of this
2-core VM once exceeded (summary.json's max_loop_late_wall_s shows such stalls).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from ground.offboard_config import load_offboard
from ycable.launcher.secure_configs import secure_configs

pytestmark = pytest.mark.processes  # ycable sitl --offboard: real processes

REPO = Path(__file__).resolve().parents[1]
SPEED = 1.0
SETTLE_S = 10.0  # scenario 1 hovers for its first 10 s: the UDE converges from zero while the formation holds


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """PX4-like vehicles, with the security PX4 allows on (issue 13): the controllers' Zenoh link over mutual
    TLS and their ground-station links signed (PX4 v1.16 cannot sign its own link)."""
    base = tmp_path_factory.mktemp("offboard")
    out, cfg = base / "run", base / "configs"
    shutil.copytree(REPO / "configs", cfg)
    secure_configs(cfg, sitl_key=False, offboard_keys=("gcs_key_file",))
    argv = [sys.executable, "-m", "ycable", "sitl", "scenario1", "--offboard", "--speed", str(SPEED),
            "--free-ports", "--out", str(out), "--json", "--no-plots", "--config-dir", str(cfg)]  # fmt: skip
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    (out / "cli_stdout.json").write_text(proc.stdout)
    return out


def summary(run_dir: Path) -> dict[str, object]:
    return json.loads((run_dir / "cli_stdout.json").read_text())


def series(run_dir: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(run_dir / "timeseries.csv", delimiter=",", names=True)
    return {name: data[name] for name in data.dtype.names}


def test_scenario1_flies_end_to_end_and_agrees_with_real_px4(run_dir: Path) -> None:
    """The stand-in (PX4's attitude structure, its EKF-on-mocap error, configs/sim_estimate.toml) against
    real PX4 SIH in the motion-capture setup (tests/data/px4_offboard_reference.toml): the formation-size
    error after the first 10 s of the mission, mean |.| and rms, each within the issue's factor. The max
    is printed, not asserted: it is one extreme of one flight (real PX4's three flights: 13.6-21.1 cm;
    the stand-in's has come out 12.5-21 cm)."""
    s = summary(run_dir)
    ts = series(run_dir)
    t, err = ts["t_s"], ts["L_m"] - ts["L_d_m"]
    why = f"handed back: {s['handed_back_because']}, loops late (wall s): {s['max_loop_late_wall_s']}"
    assert t[-1] > 79.0, why  # the whole 80 s mission, in mission time
    e = err[t >= SETTLE_S]
    flown = {"max": float(np.abs(e).max()), "mean_abs": float(np.abs(e).mean()), "rms": float(np.sqrt(np.mean(e**2)))}
    ref = tomllib.loads((REPO / "tests" / "data" / "px4_offboard_reference.toml").read_text())
    k = ref["agreement_factor"]
    both = {n: (round(100 * v, 2), round(100 * ref[f"formation_error_{n}_m"], 2)) for n, v in flown.items()}
    print("offboard scenario 1 after 10 s, stand-in vs real PX4 [cm]:", both)
    for name in ("mean_abs", "rms"):
        value, real = flown[name], ref[f"formation_error_{name}_m"]
        assert real / k <= value <= real * k, f"{name}: stand-in {value:.4f} m, real PX4 {real:.4f} m"
    # the whole flight, the start included (the autopilots' own hold lets the cable pull the pair together
    # before OFFBOARD): never a slack cable nor straight upper cables (a plant fault), nothing non-finite
    assert s["all_finite"] and s["plant_fault"] is None and s["slack_events"] == 0
    assert s["fallback_setpoints"] == [0, 0]
    # the L_d the controllers flew is the scenario's: 1 m, then 0.5 m after the shrink
    assert abs(ts["L_d_m"][0] - 1.0) < 1e-9 and abs(ts["L_d_m"][-1] - 0.5) < 1e-9


def test_setpoints_within_the_limits_as_on_real_px4(run_dir: Path) -> None:
    """Real PX4 in the same setup: no setpoint on the tilt or thrust limits; the stand-in under 5 % each."""
    for v in (1, 2):
        st = json.loads((run_dir / f"offboard{v}_stats.json").read_text())
        assert st["tilt_limited"] < 0.05 * st["setpoints"] and st["thrust_limited"] < 0.05 * st["setpoints"], st


def test_both_vehicles_end_in_the_autopilots_hold(run_dir: Path) -> None:
    s = summary(run_dir)
    assert s["handed_back_because"] == ["mission complete", "peer handed its vehicle back"], s["max_loop_late_wall_s"]
    plant = json.loads((run_dir / "plant_stats.json").read_text())
    for v in plant["vehicles"]:
        assert v["mode"] == "AUTO.LOITER" and v["armed"]
        assert v["offboard_losses"] == 0  # handed back by command, before PX4's own failsafe
        assert v["rejected_setpoints"] == 0


def test_setpoints_streamed_at_the_configured_rate_with_intervals_requested(run_dir: Path) -> None:
    cfg = load_offboard()
    for vid in (1, 2):
        mlog = mavutil.mavlink_connection(str(run_dir / f"offboard{vid}_vehicle.tlog"))
        boot_ms: list[int] = []
        intervals: dict[int, float] = {}
        acks: dict[int, int] = {}
        while (m := mlog.recv_match()) is not None:
            kind = m.get_type()
            if kind == "SET_ATTITUDE_TARGET":
                boot_ms.append(m.time_boot_ms)
                assert m.type_mask == 7 and 0.0 <= m.thrust <= 1.0
                assert abs(sum(q * q for q in m.q) - 1.0) < 1e-6
            elif kind == "COMMAND_LONG" and m.command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                intervals[int(m.param1)] = m.param2
            elif kind == "COMMAND_ACK":
                acks[m.command] = m.result
        span_s = (boot_ms[-1] - boot_ms[0]) / 1e3  # the vehicle's clock: simulated seconds
        rate = (len(boot_ms) - 1) / span_s
        print(f"vehicle {vid}: {len(boot_ms)} setpoints at {rate:.1f} Hz (configured {cfg.setpoint_hz:g} Hz)")
        assert 0.9 * cfg.setpoint_hz <= rate <= 1.1 * cfg.setpoint_hz
        assert np.max(np.diff(boot_ms)) < 500  # never a gap PX4 would call a broken stream (> 2 Hz)
        M = mavutil.mavlink
        for name, hz in cfg.stream_rates_hz:
            assert intervals[getattr(M, f"MAVLINK_MSG_ID_{name}")] == pytest.approx(1e6 / hz)
        for cmd in (M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE):
            assert acks[cmd] == M.MAV_RESULT_ACCEPTED


# --- ArduPilot: the same path against simulated ArduCopters (GUIDED_NOGPS, climb-rate thrust) ------------
AP_DURATION_S = 25.0  # the hover, the climb and the start of the cruise


@pytest.fixture(scope="module")
def ardupilot_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """ArduCopter-like vehicles on an exact estimate: ArduPilot's EKF error on mocap is not measured (the
    PX4 one of sim_estimate.toml would be a guess), so this flies the control path alone. With MAVLink
    signing on (issue 13): the vehicles sign (ArduPilot does) and the controllers sign their autopilot
    links with the same key ([signing] of sitl.toml and offboard.toml); the controllers' Zenoh link runs
    over mutual TLS with access control ([zenoh] tls_dir)."""
    base = tmp_path_factory.mktemp("offboard_ap")
    out, cfg = base / "run", base / "configs"
    shutil.copytree(REPO / "configs", cfg)
    secure_configs(cfg, offboard_keys=("autopilot_key_file", "gcs_key_file"))
    est = (cfg / "sim_estimate.toml").read_text()
    est, n = re.subn(r"(?m)^(estimator_sigma_[hv]_m) = [0-9.]+", r"\1 = 0.0", est)
    assert n == 2
    (cfg / "sim_estimate.toml").write_text(est)
    argv = [sys.executable, "-m", "ycable", "sitl", "scenario1", "--offboard", "--autopilot", "ardupilot",
            "--duration", str(AP_DURATION_S), "--speed", str(SPEED), "--free-ports", "--out", str(out), "--json",
            "--no-plots", "--config-dir", str(cfg)]  # fmt: skip
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-4000:]
    (out / "cli_stdout.json").write_text(proc.stdout)
    return out


def test_ardupilot_climb_rate_path_flies_the_climb_within_the_formation_error(ardupilot_dir: Path) -> None:
    s = summary(ardupilot_dir)
    ts = series(ardupilot_dir)
    t, err = ts["t_s"], ts["L_m"] - ts["L_d_m"]
    settled = np.abs(err[t >= SETTLE_S]).max()
    print(f"ardupilot (climb-rate thrust): formation error after {SETTLE_S:g} s {settled * 1e3:.2f} mm")
    assert t[-1] > AP_DURATION_S - 1.0
    assert ts["q1_z_m"][-1] < -3.9  # the 3 m climb was flown, through ArduPilot's climb-rate meaning
    assert settled < 0.005
    assert s["handed_back_because"] == ["mission complete", "peer handed its vehicle back"], s["max_loop_late_wall_s"]
    plant = json.loads((ardupilot_dir / "plant_stats.json").read_text())
    assert [v["mode"] for v in plant["vehicles"]] == ["BRAKE", "BRAKE"]  # the hold without a pilot (issue 15)
    assert all(v["rejected_setpoints"] == 0 for v in plant["vehicles"])
    # signed both ways, nothing refused
    assert all(v["signing_accepted"] > 1000 for v in plant["vehicles"])
    for i in (1, 2):
        ctl = json.loads((ardupilot_dir / f"offboard{i}_stats.json").read_text())
        assert ctl["signing_accepted"] > 1000
        assert not any(v for k, v in ctl.items() if k.startswith("signing_") and k != "signing_accepted")
    assert not any(v[k] for v in plant["vehicles"] for k in v if k.startswith("signing_") and k != "signing_accepted")
    for i in (1, 2):
        assert "mutual TLS, access control" in (ardupilot_dir / f"offboard{i}.stderr.log").read_text()


def test_ardupilot_dialect_on_the_wire(ardupilot_dir: Path) -> None:
    """GUIDED_NOGPS and BRAKE by number, climb-rate thrust around 0.5, the autopilot seen as ArduPilot; no
    setpoint before the switch (in GUIDED, where the stand-in boots, ArduCopter would fly it)."""
    M = mavutil.mavlink
    mlog = mavutil.mavlink_connection(str(ardupilot_dir / "offboard1_vehicle.tlog"))
    modes: list[float] = []
    thrust: list[float] = []
    autopilots: set[int] = set()
    while (m := mlog.recv_match()) is not None:
        kind = m.get_type()
        if kind == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE:
            modes.append(m.param2)
        elif kind == "SET_ATTITUDE_TARGET":
            assert modes, "a setpoint before DO_SET_MODE GUIDED_NOGPS"
            thrust.append(m.thrust)
        elif kind == "HEARTBEAT" and m.type == M.MAV_TYPE_QUADROTOR:
            autopilots.add(m.autopilot)
    assert autopilots == {M.MAV_AUTOPILOT_ARDUPILOTMEGA}
    assert modes[0] == 20 and modes[-1] == 17  # GUIDED_NOGPS, then back to BRAKE
    th = np.array(thrust)
    assert np.all((th >= 0) & (th <= 1))
    assert abs(np.median(th) - 0.5) < 0.05  # mostly "hold altitude" or a gentle climb
    assert th.max() > 0.55  # the climb was asked for


def test_the_px4_run_was_secured(run_dir: Path) -> None:
    """The controllers' Zenoh link ran over mutual TLS with access control, and every frame their GCS links
    sent was signed (the figures above are of that run)."""
    for i in (1, 2):
        assert "mutual TLS, access control" in (run_dir / f"offboard{i}.stderr.log").read_text()
        log = mavutil.mavlink_connection(str(run_dir / f"offboard{i}_gcs.tlog"))
        frames = [m for m in iter(lambda log=log: log.recv_match(), None) if m.get_type() != "BAD_DATA"]
        log.close()
        assert len(frames) > 100 and all(m.get_msgbuf()[2] & 0x01 for m in frames)


def test_plot_from_the_controllers_ground_station_tlogs(run_dir: Path) -> None:
    """A real flight has no simulator truth: `ycable plot --from-tlog` takes L from the two positions."""
    from ycable.outputs.tlog_result import find_tlogs, result_from_tlogs

    tlogs = find_tlogs(run_dir)
    assert [p.name for p in tlogs] == ["offboard1_gcs.tlog", "offboard2_gcs.tlog"]
    r = result_from_tlogs(tlogs)
    L, L_d = r.col("L_m"), r.col("L_d_m")
    ok = np.isfinite(L) & np.isfinite(L_d)
    assert ok.sum() > 500
    # the shrunk formation, from telemetry: each position carries its EKF's error (sim_estimate.toml, about
    # 2 cm per axis, 1/e after 0.45 s), so the distance of the two is judged over the last 10 s (~20
    # independent errors: 3 cm is three standard deviations of their median, plus the control's own error)
    t = r.col("t_s")[ok]
    assert abs(np.median(L[ok][t > t[-1] - 10.0]) - 0.5) < 0.03 and abs(L_d[ok][-1] - 0.5) < 1e-6
    out = run_dir.parent / "tlog_figures"
    proc = subprocess.run([sys.executable, "-m", "ycable", "plot", str(run_dir), "--from-tlog", "--out", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert (out / "fig_formation.png").stat().st_size > 10_000
