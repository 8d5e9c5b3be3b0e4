"""``ycable inspect`` against real pymavlink messages: the pure state, a live UDP link, a .tlog replay.

Messages are built with ``pymavlink.dialects.v20.common`` classes, packed by one ``MAVLink`` object
per vehicle (its system id, consecutive sequence numbers) and decoded again by a pymavlink parser,
so the inspector sees exactly what a ground station would. The live test sends real datagrams to
a free UDP port; the replay tests write a .tlog (8-byte big-endian microseconds + raw packet).
"""

from __future__ import annotations

import argparse
import io
import math
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mavlink_bridge.gcs import NAMED_VALUES
from ycable.cli import main as ycable_main
from ycable.tools.inspector import Screen, register_inspect, run
from ycable.tools.inspector_render import render
from ycable.tools.inspector_state import KNOWN_NAMES, InspectorState

REPO = Path(__file__).resolve().parents[1]
ARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_SAFETY_ARMED
DISARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
TLOG_EPOCH_S = 1_767_225_600  # 2026-01-01T00:00:00Z, as the SITL tlogs
VALUES = {  # per vehicle: the NAMED_VALUE_FLOATs it sends
    1: {"L": 0.987, "L_D": 1.0, "ALPHA": 0.1, "BETA": -0.05, "TENSION": 2.5, "UDE_X": 0.125, "UDE_PSI": -0.5},
    2: {"L": 1.0234, "L_D": 1.0, "ALPHA": -0.2, "BETA": 0.02, "TENSION": 1.75, "UDE_X": -0.25, "UDE_PSI": 0.5},
}
POSITION = {1: (1.5, -0.25, -4.0), 2: (0.5, 0.75, -3.5)}


class Vehicle:
    """One vehicle's MAVLink packer: its system id and consecutive sequence numbers."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)

    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def heartbeat(self, armed: bool) -> bytes:
        return self.pack(
            mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_GENERIC,
                ARMED if armed else DISARMED,
                0,
                mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY,
                3,
            )
        )

    def attitude(self, t_s: float) -> bytes:
        return self.pack(mavlink.MAVLink_attitude_message(int(t_s * 1e3), 0.01, -0.02, 0.5, 0.0, 0.0, 0.0))

    def position(self, t_s: float) -> bytes:
        x, y, z = POSITION[self.sysid]
        return self.pack(mavlink.MAVLink_local_position_ned_message(int(t_s * 1e3), x, y, z, 0.1, 0.0, 0.0))

    def named(self, t_s: float, name: str, value: float) -> bytes:
        return self.pack(mavlink.MAVLink_named_value_float_message(int(t_s * 1e3), name.encode(), value))

    def named_all(self, t_s: float) -> list[bytes]:
        return [self.named(t_s, n, v) for n, v in VALUES[self.sysid].items()]

    def statustext(
        self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO, msg_id: int = 0, chunk: int = 0
    ) -> bytes:
        return self.pack(mavlink.MAVLink_statustext_message(severity, text.encode(), msg_id, chunk))

    def sys_status(self, errors_comm: int, drop_rate_comm: int) -> bytes:
        return self.pack(
            mavlink.MAVLink_sys_status_message(0, 0, 0, 0, 0xFFFF, -1, -1, drop_rate_comm, errors_comm, 0, 0, 0, 0)
        )


def decode(buf: bytes) -> list[mavlink.MAVLink_message]:
    """What a ground station's parser makes of these bytes (robust: bad data comes back as BAD_DATA)."""
    rx = mavlink.MAVLink(None)
    rx.robust_parsing = True
    return rx.parse_buffer(buf) or []


def feed(state: InspectorState, t_s: float, *packets: bytes) -> None:
    for buf in packets:
        for msg in decode(buf):
            state.update(msg, t_s)


def block(text: str, sysid: int) -> str:
    """The lines of one vehicle's block in a render."""
    m = re.search(rf"^== sysid {sysid} .*?(?=^== sysid |^other systems|\Z)", text, re.S | re.M)
    assert m, f"no block for sysid {sysid} in:\n{text}"
    return m.group(0)


def rate_in(text: str, sysid: int, msg_type: str) -> float:
    m = re.search(rf"\b{msg_type} (\d+\.\d)", block(text, sysid))
    assert m, f"no {msg_type} rate for sysid {sysid}"
    return float(m.group(1))


def two_vehicles_one_second() -> InspectorState:
    """Vehicle 1 armed with ATTITUDE at 20 Hz, vehicle 2 disarmed at 10 Hz; 1 s of traffic from t = 0."""
    state = InspectorState("test")
    v1, v2 = Vehicle(1), Vehicle(2)
    feed(state, 0.0, v1.heartbeat(armed=True), v2.heartbeat(armed=False))
    for k in range(1, 21):
        t = 0.05 * k
        feed(state, t, v1.attitude(t))
        if k % 2 == 0:
            feed(state, t, v2.attitude(t), v1.position(t), v2.position(t), *v1.named_all(t), *v2.named_all(t))
    feed(state, 1.0, v1.heartbeat(armed=True), v2.heartbeat(armed=False), v1.statustext("Armed"))
    return state


# ------------------------------------------------------------------------------------------------
# the pure state


def test_state_renders_both_vehicles_with_their_values_and_rates() -> None:
    state = two_vehicles_one_second()
    text = render(state, 1.0)
    b1, b2 = block(text, 1), block(text, 2)
    assert "2 vehicles" in text
    assert "ARMED  ACTIVE" in b1 and "QUADROTOR / GENERIC" in b1
    assert "disarmed  STANDBY" in b2
    assert "L 0.9870 m  L_d 1.0000 m  L-L_d -13.0 mm" in b1
    assert "L 1.0234 m  L_d 1.0000 m  L-L_d +23.4 mm" in b2
    assert f"alpha {math.degrees(0.1):+.2f} deg  beta {math.degrees(-0.05):+.2f} deg  tension 2.500 N" in b1
    assert "alpha -11.46 deg  beta +1.15 deg  tension 1.750 N" in b2
    assert "x +1.500  y -0.250  z -4.000 m" in b1 and "x +0.500  y +0.750  z -3.500 m" in b2
    assert "UDE        x +0.125" in b1 and "psi -0.500" in b1
    assert "yaw +28.6 deg" in b1  # 0.5 rad
    assert "INFO      Armed" in b1 and "statustext -" in b2
    assert "OK (heartbeat 0.0 s ago)" in b1 and "LOST" not in text
    # rates over the sliding window: 20 ATTITUDE from vehicle 1 and 10 from vehicle 2 in (0, 1] s
    assert state.rate_hz(1, "ATTITUDE", 1.0) == pytest.approx(20.0)
    assert state.rate_hz(2, "ATTITUDE", 1.0) == pytest.approx(10.0)
    assert rate_in(text, 1, "ATTITUDE") == pytest.approx(20.0, abs=0.05)
    assert rate_in(text, 2, "ATTITUDE") == pytest.approx(10.0, abs=0.05)
    assert rate_in(text, 1, "LOCAL_POSITION_NED") == pytest.approx(10.0, abs=0.05)
    assert rate_in(text, 1, "NAMED_VALUE_FLOAT") == pytest.approx(10.0 * len(VALUES[1]), abs=0.05)
    assert rate_in(text, 1, "HEARTBEAT") == pytest.approx(1.0, abs=0.05)
    assert state.vehicles[1].armed and not state.vehicles[2].armed
    assert state.vehicles[1].value("L") == pytest.approx(0.987, rel=1e-6)  # float32 on the wire


def test_a_silent_vehicle_is_lost_after_5_s_and_its_rates_decay() -> None:
    state = two_vehicles_one_second()
    v1 = Vehicle(1)
    v1.mav.seq = state.vehicles[1].last_seq[mavlink.MAV_COMP_ID_AUTOPILOT1] + 1
    for t in (2.0, 3.0, 4.0, 5.0, 6.0, 7.0):  # vehicle 1 keeps beating, vehicle 2 went silent at t = 1
        feed(state, t, v1.heartbeat(armed=True))
    assert not state.is_lost(2, 6.0)  # exactly 5 s: not yet
    assert state.is_lost(2, 6.01) and not state.is_lost(1, 6.01)
    text = render(state, 7.0)
    b1, b2 = block(text, 1), block(text, 2)
    assert "** LOST **" in b2 and "LOST (no heartbeat for 6.0 s)" in b2
    assert "LOST" not in b1 and "OK (heartbeat 0.0 s ago)" in b1
    assert rate_in(text, 2, "ATTITUDE") == 0.0  # nothing in the last 5 s
    assert rate_in(text, 1, "HEARTBEAT") == pytest.approx(1.0, abs=0.05)
    assert "[6.0 s old]" in b2  # stale values say how old they are
    assert state.vehicles[1].seq_lost == 0


def test_link_health_counts_gaps_bad_data_non_finite_and_reported_errors() -> None:
    state = InspectorState("test")
    v1, gcs = Vehicle(1), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    feed(state, 0.0, v1.heartbeat(armed=False))
    v1.mav.seq += 3  # three messages lost on the way (and below, one corrupted)
    feed(state, 0.1, v1.named(0.1, "L", float("nan")), v1.sys_status(errors_comm=4, drop_rate_comm=250))
    corrupt = bytearray(v1.attitude(0.2))
    corrupt[12] ^= 0xFF  # a payload byte: the CRC no longer matches
    feed(state, 0.2, bytes(corrupt))
    gcs_heartbeat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    feed(state, 0.3, gcs_heartbeat.pack(gcs))
    chunk1 = "x" * 50
    feed(state, 0.4, v1.statustext(chunk1, mavlink.MAV_SEVERITY_WARNING, 7, 0), v1.statustext("end", 4, 7, 1))
    text = render(state, 0.5)
    b1 = block(text, 1)
    assert "seq lost 4" in b1 and "non-finite 1" in b1  # 3 skipped + the corrupted one
    assert "reported: comm errors 4, drop 2.5%" in b1
    assert "1 bad data (last: invalid MAVLink CRC" in text
    assert "1 vehicle  |" in text and "== sysid 255" not in text and "other systems: 255 (GCS, 1 msgs)" in text
    assert f"WARNING   {chunk1}end" in b1  # the chunks of one long STATUSTEXT are joined
    assert "L nan m" in b1


def test_every_named_value_of_the_gcs_link_has_a_place() -> None:
    assert set(NAMED_VALUES) <= KNOWN_NAMES


def test_screen_redraws_in_place_on_a_terminal_and_prints_blocks_otherwise() -> None:
    tty, plain = io.StringIO(), io.StringIO()
    for text in ("first\nblock", "second"):
        Screen(tty, redraw=True).show(text)
        Screen(plain, redraw=False).show(text)
    assert tty.getvalue().startswith("\x1b[2J\x1b[H") and "block\x1b[K\n" in tty.getvalue()
    assert tty.getvalue().endswith("second\x1b[K\n\x1b[J")
    assert "\x1b" not in plain.getvalue()


# ------------------------------------------------------------------------------------------------
# live: real datagrams on a real UDP port


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def senders() -> Iterator[int]:
    """Two vehicles sending to a free port: ATTITUDE at 20 Hz, positions and named values at 10 Hz."""
    port = free_udp_port()
    stop = threading.Event()

    def send() -> None:
        vehicles = [Vehicle(1), Vehicle(2)]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            t0, k = time.monotonic(), 0
            while not stop.is_set():
                t = 0.05 * k
                for v in vehicles:
                    packets = [v.attitude(t)]
                    if k % 2 == 0:
                        packets += [v.position(t), *v.named_all(t)]
                    if k % 10 == 0:
                        packets.append(v.heartbeat(armed=v.sysid == 1))
                    for buf in packets:
                        try:
                            sock.sendto(buf, ("127.0.0.1", port))
                        except OSError:
                            pass
                k += 1
                stop.wait(max(0.0, t0 + 0.05 * k - time.monotonic()))

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    yield port
    stop.set()
    thread.join(timeout=2)


@pytest.mark.network
def test_live_udp_shows_both_vehicles(senders: int) -> None:
    out = io.StringIO()
    t0 = time.monotonic()
    text = run(f"udpin:127.0.0.1:{senders}", once=True, duration=1.5, out=out)
    assert 1.4 < time.monotonic() - t0 < 3.0
    assert out.getvalue() == text + "\n"  # --once: the final render only
    assert "2 vehicles" in text
    b1, b2 = block(text, 1), block(text, 2)
    assert "ARMED  ACTIVE" in b1 and "disarmed  STANDBY" in b2
    assert "L 0.9870 m  L_d 1.0000 m" in b1 and "L 1.0234 m  L_d 1.0000 m" in b2
    assert "alpha +5.73 deg" in b1 and "alpha -11.46 deg" in b2
    assert "x +1.500  y -0.250  z -4.000 m" in b1
    for sysid in (1, 2):
        assert 12.0 < rate_in(text, sysid, "ATTITUDE") < 28.0  # 20 Hz, wall-clock jitter allowed
        assert 5.0 < rate_in(text, sysid, "LOCAL_POSITION_NED") < 15.0
    assert "LOST" not in text and "seq lost 0" in b1 and "0 bad data" in text


@pytest.mark.processes
def test_ctrl_c_stops_a_live_session_cleanly(senders: int) -> None:
    cmd = [sys.executable, "-m", "ycable", "inspect", f"udpin:127.0.0.1:{senders}", "--refresh", "0.2"]
    # Ctrl-C as from a terminal: a shell without job control starts background jobs with SIGINT ignored,
    # and a child inherits that (a `make test &` once failed here so); the terminal's default is restored
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()  # the first block is out: the loop is running
        assert first.startswith("ycable inspect")
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    last = stdout.rsplit("ycable inspect", 1)[-1]  # the final render, printed on the way out
    assert "== sysid 1" in last and "== sysid 2" in last


# ------------------------------------------------------------------------------------------------
# replay of a .tlog


def write_tlog(path: Path) -> Path:
    """8 s of log: vehicle 1 throughout (ATTITUDE 50 Hz), vehicle 2 until t = 2 s (ATTITUDE 25 Hz), one bad record."""
    v1, v2 = Vehicle(1), Vehicle(2)
    records: list[tuple[float, bytes]] = []
    for k in range(8 * 50 + 1):
        t = k / 50
        records.append((t, v1.attitude(t)))
        if k % 2 == 0 and t <= 2.0:
            records.append((t, v2.attitude(t)))
        if k % 5 == 0:
            records += [(t, v1.position(t)), *((t, b) for b in v1.named_all(t))]
            if t <= 2.0:
                records += [(t, v2.position(t)), *((t, b) for b in v2.named_all(t))]
        if k % 50 == 0:
            records.append((t, v1.heartbeat(armed=True)))
            if t <= 2.0:
                records.append((t, v2.heartbeat(armed=False)))
        if k == 100:
            records.append((t, v1.statustext("Takeoff", mavlink.MAV_SEVERITY_NOTICE)))
            bad = bytearray(v1.attitude(t))
            bad[12] ^= 0xFF
            records.append((t, bytes(bad)))
    with path.open("wb") as fh:
        for t, buf in records:
            fh.write(struct.pack(">Q", int(round((TLOG_EPOCH_S + t) * 1e6))) + buf)
    return path


def check_replay(text: str) -> None:
    assert "log time 2026-01-01 00:00:08.0 UTC (t = 8.0 s)" in text
    assert "2 vehicles" in text and "1 bad data" in text
    b1, b2 = block(text, 1), block(text, 2)
    assert "ARMED  ACTIVE" in b1 and "L 0.9870 m  L_d 1.0000 m" in b1 and "NOTICE    Takeoff" in b1
    assert "OK (heartbeat 0.0 s ago)" in b1
    assert "** LOST **" in b2 and "LOST (no heartbeat for 6.0 s)" in b2 and "disarmed  STANDBY" in b2
    assert "alpha -11.46 deg" in b2
    # rates from the tlog's timestamps (the replay itself takes milliseconds): 250 ATTITUDE in (3, 8] s
    assert rate_in(text, 1, "ATTITUDE") == pytest.approx(50.0, abs=0.05)
    assert rate_in(text, 1, "LOCAL_POSITION_NED") == pytest.approx(10.0, abs=0.05)
    assert rate_in(text, 1, "HEARTBEAT") == pytest.approx(1.0, abs=0.05)
    assert rate_in(text, 2, "ATTITUDE") == 0.0
    assert "seq lost 1" in b1  # the corrupted record is one message missing from vehicle 1's sequence


@pytest.fixture(scope="module")
def tlog(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tlog(tmp_path_factory.mktemp("inspect") / "two_vehicles.tlog")


def test_replay_uses_the_tlog_timestamps(tlog: Path) -> None:
    out = io.StringIO()
    t0 = time.monotonic()
    text = run(str(tlog), once=True, out=out)
    assert time.monotonic() - t0 < 2.0  # as fast as possible
    assert out.getvalue() == text + "\n"
    check_replay(text)


def test_replay_at_a_given_speed_paces_the_wall_clock_not_the_result(tlog: Path) -> None:
    fast = run(str(tlog), once=True, out=io.StringIO())
    t0 = time.monotonic()
    paced = run(str(tlog), once=True, replay_speed=20.0, out=io.StringIO())
    assert 0.38 < time.monotonic() - t0 < 3.0  # 8 s of log at 20x
    assert paced == fast


def test_replay_duration_is_log_time_and_blocks_are_printed_per_refresh(tlog: Path) -> None:
    out = io.StringIO()
    text = run(str(tlog), duration=3.0, replay_speed=10.0, refresh=0.1, out=out)
    assert "(t = 3.0 s)" in text and "LOST" not in text  # vehicle 2's last heartbeat is 1 s old
    blocks = out.getvalue().count("ycable inspect")
    assert 2 <= blocks <= 8  # about one per 0.1 s of the 0.3 s replay, plus the final one
    assert out.getvalue().endswith(text + "\n")


@pytest.mark.processes
def test_python_m_ycable_inspect_replays_a_tlog(tlog: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "ycable", "inspect", str(tlog), "--once"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert res.returncode == 0, res.stderr
    assert "\x1b" not in res.stdout
    check_replay(res.stdout)


def test_register_inspect_plugs_into_a_ycable_style_parser(tlog: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="ycable")
    register_inspect(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["inspect", str(tlog), "--once"])
    assert args.func(args) == 0
    check_replay(capsys.readouterr().out)
    live = parser.parse_args(["inspect", "--duration", "2", "--replay-speed", "0"])
    assert live.connection == "udpin:127.0.0.1:14550" and live.duration == 2.0 and not live.once
    assert ycable_main(["inspect", str(tlog.with_name("missing.tlog")), "--once"]) == 2
    assert "missing.tlog" in capsys.readouterr().err
    assert ycable_main(["inspect", "--replay-speed", "-1"]) == 2
