"""SITL with real processes, TCP sockets and Zenoh sessions: the same law as in-process, over the wire."""

from __future__ import annotations

import json
import os
import random
import re
import socket
import threading
import time
from collections.abc import Callable
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import zenoh
from processes import signed_config_dir
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from ground.config import load_gains, load_vehicle
from ground.peer_packet import PeerPacket
from ground.scenario import load_scenario
from ycable.harness.sim import Simulation
from ycable.launcher.children import SitlError, free_ports, port_free
from ycable.launcher.fuzz_driver import once_connected, start_fuzzers
from ycable.launcher.sitl import SitlRun, run_sitl
from ycable.outputs.result import RunResult
from zenoh_link.codec import PACKET_SIZE, encode

pytestmark = pytest.mark.processes  # the three SITL processes

DURATION_S = 10.0
POSITION_COLUMNS = [f"q{i}_{a}_m" for i in (1, 2) for a in "xyz"]


@cache
def in_process() -> RunResult:
    return Simulation(load_scenario("scenario4").with_duration(DURATION_S), load_vehicle(), load_gains()).run()


@cache
def clean_sitl(tmp: str) -> RunResult:
    return run_sitl("scenario4", Path(tmp) / "clean", duration_s=DURATION_S)


@pytest.fixture(scope="module")
def sitl_dir(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(tmp_path_factory.mktemp("sitl"))


def _port_is_free(port: int) -> bool:
    """Nobody listens on it (SO_REUSEADDR: connections lingering in TIME_WAIT do not count)."""
    return port_free(port)


def test_sitl_matches_the_in_process_run_within_a_micrometre(sitl_dir: str) -> None:
    """Same classes, same delivery rule: positions agree within 1e-6 m at every logged sample (issue 14's
    bound; measured 4e-9 m over scenario 4's 40 s: the only difference is ODOMETRY's float32 fields)."""
    sitl, ref = clean_sitl(sitl_dir), in_process()
    assert sitl.data.shape == ref.data.shape
    np.testing.assert_array_equal(sitl.col("t_s"), ref.col("t_s"))
    for name in POSITION_COLUMNS:
        assert np.max(np.abs(sitl.col(name) - ref.col(name))) < 1e-6, name
    assert sitl.summary["peer_packets_missing"] == 0
    assert sitl.summary["formation_size_error_max_m"] == pytest.approx(
        ref.summary["formation_size_error_max_m"], rel=0.01
    )


def test_a_scheduled_release_happens_at_the_same_step_as_in_process(tmp_path: Path) -> None:
    """`[events] release_s`: the SITL plant opens the hook at the step the in-process harness does, and
    the runs stay the same (positions within 1 mm, the tension gone from the same sample on)."""
    from ground.config_file import CONFIG_DIR

    release_s, duration_s = 3.0, 5.0
    path = tmp_path / "scenario4_release.toml"
    path.write_text(
        (CONFIG_DIR / "scenarios" / "scenario4.toml").read_text() + f"\n[events]\nrelease_s = {release_s}\n"
    )
    ref = Simulation(load_scenario(path).with_duration(duration_s), load_vehicle(), load_gains()).run()
    sitl = run_sitl(str(path), tmp_path / "run", duration_s=duration_s)
    for r in (ref, sitl):
        t, tension = r.col("t_s"), r.col("tension_n")
        assert np.all(tension[t <= release_s] > 0.4) and np.all(tension[t > release_s] == 0.0)
    for name in POSITION_COLUMNS:
        assert np.max(np.abs(sitl.col(name) - ref.col(name))) < 1e-3, name
    assert sitl.summary["payload_released_s"] == pytest.approx(release_s)


def test_sitl_writes_readable_tlogs_per_flight_stack_link(sitl_dir: str) -> None:
    """One .tlog per flight-stack HIL link, readable by pymavlink with both directions' messages."""
    out = Path(sitl_dir) / "clean"
    clean_sitl(sitl_dir)
    for vid in (1, 2):
        mlog = mavutil.mavlink_connection(str(out / f"vehicle{vid}_hil.tlog"))
        types: dict[str, int] = {}
        while (m := mlog.recv_match()) is not None:
            types[m.get_type()] = types.get(m.get_type(), 0) + 1
        steps = int(DURATION_S * load_gains().attitude_hz)
        assert types["HIL_ACTUATOR_CONTROLS"] == steps + 1
        assert types["ODOMETRY"] == steps + 1
        assert types["HIL_SENSOR"] == steps + 1
        assert types["HEARTBEAT"] >= DURATION_S


def test_two_sitl_runs_are_identical(sitl_dir: str) -> None:
    """Lockstep: a second run gives the identical time series, bit for bit."""
    again = run_sitl("scenario4", Path(sitl_dir) / "again", duration_s=DURATION_S)
    np.testing.assert_array_equal(again.data, clean_sitl(sitl_dir).data)


def test_the_unix_socket_transport_flies_the_tcp_run_bit_for_bit(sitl_dir: str, tmp_path: Path) -> None:
    """The optional local HIL transport ([hil] transport = "unix", ``--hil-transport unix``) carries the same
    frames: the time series equals the TCP run's bit for bit, and both ends said which socket they used."""
    local = run_sitl("scenario4", tmp_path / "unix", duration_s=DURATION_S, hil_transport="unix")
    np.testing.assert_array_equal(local.data, clean_sitl(sitl_dir).data)
    plant_log = (tmp_path / "unix" / "plant.stderr.log").read_text()
    assert plant_log.count("HIL endpoint listening on unix:@ycable-hil-") == 2
    for i in (0, 1):
        assert (
            "connected to the plant on unix:@ycable-hil-"
            in (tmp_path / "unix" / f"flightstack{i}.stderr.log").read_text()
        )


def test_a_secured_sitl_flies_the_same_run_bit_for_bit(sitl_dir: str, tmp_path: Path) -> None:
    """Issue 13: MAVLink signing on every ground-station and API link ([signing] key_file) and the Zenoh link
    over mutual TLS with access control ([zenoh] tls_dir): the time series equals the unsecured run's, bit
    for bit; every frame the links sent was signed, and the stacks spoke over TLS."""
    cfg, _ = signed_config_dir(tmp_path, tls=True)
    signed = run_sitl("scenario4", tmp_path / "signed", duration_s=DURATION_S, config_dir=cfg)
    np.testing.assert_array_equal(signed.data, clean_sitl(sitl_dir).data)
    for vid in (1, 2):
        stats = json.loads((tmp_path / "signed" / f"vehicle{vid}_stats.json").read_text())
        assert stats["gcs"]["tx_messages"] > 0 and stats["api"]["tx_messages"] > 0
    log = mavutil.mavlink_connection(str(tmp_path / "signed" / "vehicle1_gcs.tlog"))
    frames = [m for m in iter(lambda: log.recv_match(), None) if m.get_type() != "BAD_DATA"]
    log.close()
    assert frames and all(m.get_msgbuf()[2] & 0x01 for m in frames)  # every frame sent went out signed
    for i in (0, 1):
        assert "mutual TLS, access control" in (tmp_path / "signed" / f"flightstack{i}.stderr.log").read_text()


def test_killing_vehicle_2_is_detected_within_100_ms_and_shuts_down_cleanly(tmp_path: Path) -> None:
    """Liveliness: vehicle 1 sees vehicle 2's loss < 100 ms after the kill; the launcher names it and stops all."""
    killed: dict[str, float] = {}
    started: list[SitlRun] = []

    def killer(run: SitlRun) -> None:
        started.append(run)

        def go() -> None:
            fs2 = run.child("flightstack1")
            log0 = run.child("flightstack0").stderr_path
            deadline = time.monotonic() + 60
            while "connected to the plant" not in log0.read_text() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)  # well into the run
            killed["wall"] = time.time()
            fs2.proc.kill()

        threading.Thread(target=go, daemon=True).start()

    with pytest.raises(SitlError, match="flightstack1") as exc:
        run_sitl("scenario4", tmp_path, duration_s=600.0, on_started=killer)
    assert "signal 9" in str(exc.value)
    run = started[0]
    for c in run.children:
        assert c.proc.poll() is not None, f"{c.name} still running"
    text = run.child("flightstack0").stderr_path.read_text()
    m = re.search(r"PEER_LOST vehicle=2 wall=([0-9.]+)", text)
    assert m, text[-2000:]
    assert 0.0 <= float(m.group(1)) - killed["wall"] < 0.1
    for port in (*run.hil_ports, *run.zenoh_ports):
        assert _port_is_free(port), port


def _garbage_hil(port: int, stop: threading.Event) -> None:
    """A second client on vehicle 1's HIL port: random bytes, truncated frames, a stale actuator message."""
    rng = random.Random(7)
    mav = mavlink.MAVLink(None, srcSystem=66, srcComponent=1)
    good = mavlink.MAVLink_hil_actuator_controls_message(123, [1.0] * 16, 129, 1).pack(mav)
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        try:
            while not stop.is_set():
                s.sendall(bytes(rng.getrandbits(8) for _ in range(64)))
                s.sendall(good[: len(good) // 2])
                s.sendall(good)
                time.sleep(0.01)
        except OSError:
            pass  # the plant closed the link at the end of the run


def _garbage_zenoh(port: int, stop: threading.Event) -> None:
    """A third Zenoh session publishing junk on both vehicles' state keys."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    rng = random.Random(11)
    pkt = PeerPacket(vehicle_id=1, seq=0)
    valid = bytearray(encode(pkt))
    wrong_version = bytes(valid[:2]) + bytes([99]) + bytes(valid[3:])
    with zenoh.open(cfg) as session:
        pubs = [session.declare_publisher(f"ycable/ycable/{v}/state") for v in (1, 2)]
        while not stop.is_set():
            for pub in pubs:
                pub.put(bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 2 * PACKET_SIZE))))
                pub.put(bytes(valid[: PACKET_SIZE // 2]))
                pub.put(wrong_version)
            time.sleep(0.01)


Inject = Callable[[SitlRun, threading.Event, list, list], None]


def fly_while_injecting(tmp_path: Path, start: Inject) -> tuple[RunResult, list]:
    """The clean run's SITL while ``start(run, stop, threads, closables)``, called once both stacks are
    connected, starts its intruders; they are stopped, joined and closed afterwards, whatever happened."""
    stop = threading.Event()
    threads: list = []
    keep: list = []

    def inject(run: SitlRun) -> None:
        once_connected(run, lambda: start(run, stop, threads, keep))

    try:
        res = run_sitl("scenario4", tmp_path, duration_s=DURATION_S, on_started=inject)
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        for k in keep:
            k.close()
    return res, threads


def test_garbage_on_the_hil_port_and_the_zenoh_keys_is_rejected_and_changes_nothing(
    tmp_path: Path, sitl_dir: str
) -> None:
    """Random bytes, truncated and wrong-version packets are dropped and counted; the result is unchanged."""

    def start(run: SitlRun, stop: threading.Event, threads: list, keep: list) -> None:
        for target, arg in ((_garbage_hil, run.hil_ports[0]), (_garbage_zenoh, run.zenoh_ports[0])):
            t = threading.Thread(target=target, args=(arg, stop), daemon=True)
            t.start()
            threads.append(t)

    res, _ = fly_while_injecting(tmp_path, start)
    s = res.summary
    assert s["hil_rejected"][0] > 0  # the intruder's actuator messages were not used
    zen = s["zenoh"]
    rejected = sum(v for z in zen for k, v in z.items() if k.startswith("rejected_"))
    assert rejected > 0
    np.testing.assert_array_equal(res.data, clean_sitl(sitl_dir).data)


def test_malformed_inputs_into_every_input_change_nothing(tmp_path: Path, sitl_dir: str) -> None:
    """Issue 13's fuzz, short (bench/fuzz_inputs.py sends 10^6 per input): 4000 malformed inputs into each
    of the eight inputs (both HIL ports, both GCS and API links, both Zenoh state keys) while the run flies:
    every process exits cleanly and the time series is the clean run's, bit for bit."""
    res, senders = fly_while_injecting(tmp_path, lambda run, stop, threads, keep: start_fuzzers(
        run, 4000, 5, stop, threads, keep))  # fmt: skip
    assert sorted(t.name for t in senders) == ["api1", "api2", "gcs1", "gcs2", "hil1", "hil2", "zenoh1", "zenoh2"]
    assert all(t.sent > 0 for t in senders), [(t.name, t.sent) for t in senders]
    stacks = [json.loads((tmp_path / f"vehicle{i}_stats.json").read_text()) for i in (1, 2)]
    assert all(s["gcs"]["rx_datagrams"] > 100 and s["api"]["rx_datagrams"] > 100 for s in stacks)
    assert all(s["gcs"]["handler_errors"] == 0 and s["api"]["handler_errors"] == 0 for s in stacks)
    np.testing.assert_array_equal(res.data, clean_sitl(sitl_dir).data)


def test_free_ports_are_distinct_and_bindable() -> None:
    """The launcher's port picker gives distinct, bindable ports (parallel runs never collide)."""
    ports = free_ports(6)
    assert len(set(ports)) == 6
    assert all(_port_is_free(p) for p in ports)


def test_realtime_mode_paces_the_run_and_vehicle_1_follows_an_offboard_stream(tmp_path: Path) -> None:
    """--realtime --speed 2: wall time ~ sim/2; SET_POSITION_TARGET_LOCAL_NED on the offboard port moves vehicle 1."""
    stop = threading.Event()
    target = (0.3, 0.0, -1.2)

    def stream(run: SitlRun) -> None:
        def go() -> None:
            mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
            mask = 0b110111111000  # position only: ignore velocity, acceleration, yaw rate
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                while not stop.is_set():
                    msg = mavlink.MAVLink_set_position_target_local_ned_message(
                        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *target, 0, 0, 0, 0, 0, 0, 0.0, 0.0
                    )
                    s.sendto(msg.pack(mav), ("127.0.0.1", run.sitl.api_local_ports[0]))
                    time.sleep(0.05)

        threading.Thread(target=go, daemon=True).start()

    try:
        res = run_sitl("scenario4", tmp_path, duration_s=6.0, realtime=True, speed=2.0, on_started=stream)
    finally:
        stop.set()
    # paced: never faster than 6 s / speed 2 = 3 s; slower only when the shared host stalls the processes
    # (seen: 4.2 s once under load), so the upper bound is generous
    assert 3.0 * 0.97 <= res.summary["sim_wall_s"] <= 3.0 * 2.0
    assert res.col("ref_x_m")[-1] == pytest.approx(target[0])
    assert res.col("ref_z_m")[-1] == pytest.approx(target[2])
    assert res.col("q1_x_m")[-1] > 0.2  # it flew there (and vehicle 2 followed through the guidance law)
    assert res.col("q2_x_m")[-1] > 0.2
    vstats = json.loads((tmp_path / "vehicle1_stats.json").read_text())
    assert vstats["offboard_setpoints"]["accepted"] > 10


def test_plot_draws_the_figures_from_the_ground_station_tlogs(sitl_dir: str) -> None:
    """`ycable plot RUN_DIR --from-tlog`: the GCS links' tlogs alone rebuild L, alpha and the UDE estimates."""
    from ycable.cli import main
    from ycable.outputs.tlog_result import find_tlogs, result_from_tlogs

    out = Path(sitl_dir) / "clean"
    ref = clean_sitl(sitl_dir)
    res = result_from_tlogs(find_tlogs(out))
    assert res.data.shape[0] >= DURATION_S * 10 - 1  # NAMED_VALUE_FLOAT at 10 Hz
    t_ref = ref.col("t_s")
    for name in ("L_m", "L_d_m", "q1_fhat_y_m_s2", "q2_x_m"):
        got = res.col(name)
        want = np.interp(res.col("t_s"), t_ref, ref.col(name))
        assert np.nanmax(np.abs(got - want)) < 2e-3, name  # float32 telemetry, sampled between log rows
    assert main(["plot", str(out), "--from-tlog", "--out", str(out / "from-tlog")]) == 0
    assert {p.name for p in (out / "from-tlog").glob("*.png")} >= {"fig_formation.png", "fig_ude.png"}


def test_ctrl_c_stops_all_three_processes(tmp_path: Path) -> None:
    """SIGINT to `ycable sitl` mid-run: exit 130, every child gone, no port left listening."""
    import signal
    import subprocess
    import sys

    out = tmp_path / "run"
    argv = [sys.executable, "-m", "ycable", "sitl", "scenario4", "--duration", "600", "--free-ports"]
    proc = subprocess.Popen([*argv, "--out", str(out), "--no-plots"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    log = out / "flightstack0.stderr.log"
    deadline = time.monotonic() + 60
    while not (log.exists() and "connected to the plant" in log.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err.decode()[-1000:]
    assert _processes_mentioning(str(out)) == []


def _processes_mentioning(text: str) -> list[str]:
    """PIDs whose command line contains ``text`` (processes may vanish while we look)."""
    found = []
    for pid in os.listdir("/proc"):
        try:
            if pid.isdigit() and text.encode() in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.append(pid)
        except OSError:
            continue
    return found
