"""`ycable offboard` hands its vehicle back to the autopilot's hold: telemetry loss, peer loss, GCS loss, Ctrl-C.

Real processes: the plant in vehicle mode (two PX4-like vehicles on UDP) and one `ycable offboard`
per vehicle, peers over Zenoh. Vehicle 1's MAVLink goes through a UDP relay in this test, so its
telemetry can be cut while its commands still get through (a one-way radio fade).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from processes import stop
from pymavlink.dialects.v20 import common as mavlink

from ground.offboard_config import load_offboard
from ground.sitl_config import load_sitl
from ycable.launcher.children import free_ports

pytestmark = pytest.mark.processes  # the plant and ycable offboard as real processes

REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
ENGAGE_TIMEOUT_S = 20.0
POLL_S = 0.01


class UdpRelay(threading.Thread):
    """Forwards datagrams between a vehicle and its controller; ``cut_telemetry`` drops vehicle -> controller,
    ``position_offset_m`` shifts every LOCAL_POSITION_NED's x on its way (an estimator reset)."""

    def __init__(self, listen_port: int, controller_port: int) -> None:
        super().__init__(daemon=True)
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind((HOST, listen_port))
        self.vehicle_side.settimeout(0.05)
        self.controller_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.controller_side.bind((HOST, 0))
        self.controller_side.settimeout(0.05)
        self.controller = (HOST, controller_port)
        self.vehicle: tuple[str, int] | None = None
        self.cut_telemetry = False
        self.position_offset_m = 0.0
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self.running = True
        self.back = threading.Thread(target=self._controller_to_vehicle, daemon=True)

    def run(self) -> None:
        self.back.start()
        while self.running:
            try:
                data, addr = self.vehicle_side.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            self.vehicle = addr
            if self.position_offset_m:
                data = self._shift_positions(data)
            if not self.cut_telemetry:
                self.controller_side.sendto(data, self.controller)

    def _shift_positions(self, data: bytes) -> bytes:
        out = b""
        for m in self._parser.parse_buffer(data) or []:
            if m.get_type() == "LOCAL_POSITION_NED":
                m.x += self.position_offset_m
            mav = mavlink.MAVLink(None, srcSystem=m.get_srcSystem(), srcComponent=m.get_srcComponent())
            mav.seq = m.get_seq()
            out += m.pack(mav)
        return out

    def _controller_to_vehicle(self) -> None:
        while self.running:
            try:
                data, _ = self.controller_side.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            if self.vehicle is not None:
                self.vehicle_side.sendto(data, self.vehicle)

    def inject(self, msg: mavlink.MAVLink_message, sysid: int = 1) -> None:
        """A forged message to the controller, from the vehicle's system and address (a corrupted link)."""
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=mavlink.MAV_COMP_ID_AUTOPILOT1)
        self.controller_side.sendto(msg.pack(mav), self.controller)

    def stop(self) -> None:
        self.running = False
        self.join(1.0)
        self.back.join(1.0)
        self.vehicle_side.close()
        self.controller_side.close()


@dataclass
class Formation:
    out: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    relay: UdpRelay | None = None
    gcs: socket.socket | None = None

    def log(self, name: str) -> str:
        return (self.out / f"{name}.stderr.log").read_text(errors="replace")

    def wait_for(self, name: str, pattern: str, timeout_s: float) -> float:
        """Wall time it took until ``pattern`` appears in process ``name``'s log (fails on timeout)."""
        t0 = time.monotonic()
        rx = re.compile(pattern)
        while time.monotonic() - t0 < timeout_s:
            if rx.search(self.log(name)):
                return time.monotonic() - t0
            time.sleep(POLL_S)
        raise AssertionError(f"{name}: no {pattern!r} within {timeout_s} s:\n{self.log(name)[-3000:]}")

    def interrupt(self, name: str, timeout_s: float = 15.0) -> int:
        p = self.procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.wait(timeout_s)
        return p.returncode

    def plant_stats(self) -> dict[str, object]:
        return json.loads((self.out / "plant_stats.json").read_text())


def _spawn(f: Formation, name: str, argv: list[str]) -> None:
    with (f.out / f"{name}.stderr.log").open("wb") as err:
        f.procs[name] = subprocess.Popen(argv, cwd=REPO, stdin=subprocess.DEVNULL, stdout=err, stderr=err,
                                         start_new_session=True)  # fmt: skip


@contextlib.contextmanager
def flying(tmp_path: Path, scenario: str = "scenario1") -> Iterator[Formation]:
    """Plant + relay for vehicle 1 + two controllers with --arm (and a GCS link for vehicle 1), flying."""
    sitl = load_sitl()
    ports = free_ports(len(sitl.all_ports()) + 2)
    sitl = sitl.with_all_ports(ports[:-2])
    relay_target, gcs_port = ports[-2], ports[-1]
    f = Formation(tmp_path)
    f.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    f.gcs.bind((HOST, gcs_port))
    f.gcs.settimeout(0.2)
    port_arg = ",".join(map(str, sitl.all_ports()))
    try:
        f.relay = UdpRelay(sitl.api_remote_ports[0], relay_target)
        f.relay.start()
        _spawn(f, "plant", [sys.executable, "-m", "ycable", "plant", scenario, "--vehicle-mode", "--out", str(tmp_path),
                            "--ports", port_arg, "--duration", "120"])  # fmt: skip
        for i, (port, gcs) in enumerate(((relay_target, ["--gcs", f"udpout:{HOST}:{gcs_port}"]),
                                         (sitl.api_remote_ports[1], []))):  # fmt: skip
            _spawn(f, f"offboard{i + 1}", [sys.executable, "-m", "ycable", "offboard", "--instance", str(i),
                                           "--vehicle", f"udpin:{HOST}:{port}", "--arm", "--ports", port_arg,
                                           "--scenario", scenario, "--out", str(tmp_path), *gcs])  # fmt: skip
        f.wait_for("offboard1", "mission clock started", ENGAGE_TIMEOUT_S)
        yield f
    finally:
        for name in ("offboard1", "offboard2", "plant"):
            if name in f.procs:
                stop(f.procs[name], 15.0)
        if f.relay is not None:
            f.relay.stop()
        f.gcs.close()


@pytest.fixture
def formation(tmp_path: Path) -> Iterator[Formation]:
    with flying(tmp_path) as f:
        yield f


def _vehicles(f: Formation, codes: tuple[int, int] = (0, 0)) -> list[dict[str, object]]:
    """Stop everything; each controller's exit code: 1 where its own formation ended by a failure (telemetry,
    a lost ground station or peer), 0 after a clean end (Ctrl-C, or its peer's hand-back, which the peer reports)."""
    assert f.interrupt("offboard1") == codes[0]
    assert f.interrupt("offboard2") == codes[1]
    assert f.interrupt("plant") == 0
    return f.plant_stats()["vehicles"]  # type: ignore[return-value]


def test_telemetry_loss_hands_back_to_hold(formation: Formation) -> None:
    cfg = load_offboard()
    assert formation.relay is not None
    # every stream stops at once: the one whose last sample is older goes stale first
    formation.relay.cut_telemetry = True
    dt = formation.wait_for("offboard1", r"handing back to the autopilot's hold: telemetry: (position|attitude) stale",
                            5.0)  # fmt: skip
    print(f"telemetry cut -> hand-back after {dt * 1e3:.0f} ms (stale timeout {cfg.stale_timeout_s:g} s)")
    assert dt < cfg.stale_timeout_s + 0.25
    formation.wait_for("offboard2", "handing back to the autopilot's hold: peer handed its vehicle back", 2.0)
    v1, v2 = _vehicles(formation, (1, 0))
    assert v1["mode"] == v2["mode"] == "AUTO.LOITER"
    assert v1["offboard_losses"] == 0  # the hold command got through before PX4's own COM_OF_LOSS_T
    assert v2["offboard_losses"] == 0
    stats = json.loads((formation.out / "offboard1_stats.json").read_text())
    assert stats["handed_back_because"].startswith("telemetry")


def test_peer_loss_hands_back_and_the_orphan_falls_back_by_com_of_loss_t(formation: Formation) -> None:
    cfg = load_offboard()
    formation.procs["offboard2"].kill()  # vehicle 2's companion computer dies
    dt = formation.wait_for("offboard1", "handing back to the autopilot's hold: peer lost", 5.0)
    print(f"peer killed -> vehicle 1 hand-back after {dt * 1e3:.0f} ms (peer timeout {cfg.peer_timeout_s:g} s)")
    assert dt < cfg.peer_timeout_s + 0.25
    formation.wait_for("plant", "vehicle 2: offboard lost", 3.0)  # no controller left: PX4's own failsafe
    assert formation.interrupt("offboard1") == 1  # its formation ended early: not a clean exit
    assert formation.interrupt("plant") == 0
    v1, v2 = formation.plant_stats()["vehicles"]  # type: ignore[misc]
    assert v1["mode"] == v2["mode"] == "AUTO.LOITER"
    assert v1["offboard_losses"] == 0 and v2["offboard_losses"] == 1


def test_ground_station_loss_hands_back(formation: Formation) -> None:
    cfg = load_offboard()
    gcs = formation.gcs
    assert gcs is not None
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    data, addr = gcs.recvfrom(65535)  # the controller's own link: its heartbeats arrive here
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:  # a ground station talks for a second ...
        gcs.sendto(hb.pack(mav), addr)
        time.sleep(0.2)
    # ... then goes silent: the controller hands back once the silence exceeds gcs.timeout_s
    dt = formation.wait_for("offboard1", "handing back to the autopilot's hold: ground station lost",
                            cfg.gcs_timeout_s + 3.0)  # fmt: skip
    print(f"ground station silent -> hand-back after {dt:.2f} s (timeout {cfg.gcs_timeout_s:g} s)")
    assert cfg.gcs_timeout_s - 0.5 < dt < cfg.gcs_timeout_s + 1.0
    v1, v2 = _vehicles(formation, (1, 0))
    assert v1["mode"] == v2["mode"] == "AUTO.LOITER"


def test_ctrl_c_hands_back_and_exits_cleanly(formation: Formation) -> None:
    t0 = time.monotonic()
    assert formation.interrupt("offboard1") == 0
    print(f"Ctrl-C -> hand-back confirmed and exit in {time.monotonic() - t0:.2f} s")
    assert "handing back to the autopilot's hold: stopped (Ctrl-C / SIGTERM)" in formation.log("offboard1")
    assert "the autopilot holds" in formation.log("offboard1")
    formation.wait_for("offboard2", "handing back to the autopilot's hold: peer", 2.0)
    assert formation.interrupt("offboard2") == 0
    assert formation.interrupt("plant") == 0
    v1, v2 = formation.plant_stats()["vehicles"]  # type: ignore[misc]
    assert v1["mode"] == v2["mode"] == "AUTO.LOITER" and v1["offboard_losses"] == v2["offboard_losses"] == 0


def _drain(gcs: socket.socket) -> None:
    """Drop the telemetry backlog, so the next answer is read within its timeout."""
    gcs.setblocking(False)
    try:
        while True:
            gcs.recv(65535)
    except BlockingIOError:
        pass
    finally:
        gcs.setblocking(True)
        gcs.settimeout(0.2)


def _next_message(gcs: socket.socket, match: Callable[[Any], bool], what: str, timeout_s: float = 5.0) -> Any:
    """The next message on the ground-station socket that ``match`` accepts (fails after ``timeout_s``)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            data = gcs.recv(65535)
        except TimeoutError:
            continue
        for m in parser.parse_buffer(data) or []:
            if match(m):
                return m
    raise AssertionError(f"no {what} within {timeout_s} s")  # the logs are in the fixture's folder


def _param_value(gcs: socket.socket, name: str) -> float:
    """The next PARAM_VALUE for ``name``."""
    is_it = lambda m: m.get_type() == "PARAM_VALUE" and m.param_id.rstrip("\x00") == name  # noqa: E731
    return float(_next_message(gcs, is_it, f"PARAM_VALUE {name}").param_value)


def _command_ack(gcs: socket.socket, command: int) -> int:
    """The result of the next COMMAND_ACK for ``command``."""
    is_it = lambda m: m.get_type() == "COMMAND_ACK" and m.command == command  # noqa: E731
    return int(_next_message(gcs, is_it, f"COMMAND_ACK for {command}").result)


def test_safety_limits_are_live_mavlink_parameters(formation: Formation) -> None:
    """offboard.toml's limits as OFB_* parameters: read, changed live, and refused when inconsistent."""
    cfg = load_offboard()
    gcs = formation.gcs
    assert gcs is not None
    _, addr = gcs.recvfrom(65535)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sysid, compid = 1, cfg.component_id

    def send(msg: mavlink.MAVLink_message) -> None:
        _drain(gcs)
        gcs.sendto(msg.pack(mav), addr)

    send(mavlink.MAVLink_param_request_read_message(sysid, compid, b"OFB_TILTMAX", -1))
    assert _param_value(gcs, "OFB_TILTMAX") == pytest.approx(35.0)
    send(mavlink.MAVLink_param_set_message(sysid, compid, b"OFB_TILTMAX", 20.0, mavlink.MAV_PARAM_TYPE_REAL32))
    assert _param_value(gcs, "OFB_TILTMAX") == pytest.approx(20.0)
    formation.wait_for("offboard1", r"limit tilt_max_rad = 0\.349", 5.0)
    # above the hover thrust (0.4): SetpointLimits refuses, the value stays
    send(mavlink.MAVLink_param_set_message(sysid, compid, b"OFB_THR_MIN", 0.45, mavlink.MAV_PARAM_TYPE_REAL32))
    assert _param_value(gcs, "OFB_THR_MIN") == pytest.approx(cfg.thrust_min)
    send(mavlink.MAVLink_param_set_message(sysid, compid, b"OFB_XY_VEL_MAX", 0.05, mavlink.MAV_PARAM_TYPE_REAL32))
    assert _param_value(gcs, "OFB_XY_VEL_MAX") == pytest.approx(cfg.vel_xy_max_m_s)  # below its range
    assert "Traceback" not in formation.log("offboard1")


def test_payload_release_from_the_ground_station_through_the_autopilot(formation: Formation) -> None:
    """DO_GRIPPER on the controller's ground-station link goes to its autopilot, whose gripper output
    opens the hook (vehicle mode: vehicle 1's); the formation flies on without the payload."""
    gcs = formation.gcs
    assert gcs is not None
    _, addr = gcs.recvfrom(65535)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    release = mavlink.MAVLink_command_long_message(1, load_offboard().component_id, mavlink.MAV_CMD_DO_GRIPPER, 0,
                                                   1.0, mavlink.GRIPPER_ACTION_RELEASE, 0, 0, 0, 0, 0)  # fmt: skip
    _drain(gcs)
    gcs.sendto(release.pack(mav), addr)
    assert _command_ack(gcs, mavlink.MAV_CMD_DO_GRIPPER) == mavlink.MAV_RESULT_ACCEPTED
    formation.wait_for("offboard1", "the autopilot opened the release hook: payload released", 2.0)
    formation.wait_for("plant", r"payload released at t = .* \(DO_GRIPPER to vehicle 1\)", 2.0)
    _drain(gcs)
    gcs.sendto(release.pack(mav), addr)  # once released, a second release is refused by the controller
    assert _command_ack(gcs, mavlink.MAV_CMD_DO_GRIPPER) == mavlink.MAV_RESULT_DENIED
    time.sleep(3.0)  # the formation flies on: each UDE absorbs the payload share it no longer carries
    for name in ("offboard1", "offboard2"):
        assert "handing back" not in formation.log(name), formation.log(name)[-2000:]
    v1, v2 = _vehicles(formation)
    assert v1["mode"] == v2["mode"] == "AUTO.LOITER"
    assert formation.plant_stats()["payload_released_s"] is not None
    stats = json.loads((formation.out / "offboard1_stats.json").read_text())
    assert stats["handed_back_because"] == "stopped (Ctrl-C / SIGTERM)"


def test_the_scenarios_scheduled_release_goes_through_vehicle_1s_autopilot(tmp_path: Path) -> None:
    """`[events] release_s` in mission time: vehicle 1's controller (it keeps the mission clock) asks its
    autopilot; the hook opens that long after both vehicles engaged, and the formation flies on."""
    from ground.config_file import CONFIG_DIR

    release_s = 1.5
    path = tmp_path / "scenario1_release.toml"
    path.write_text(
        (CONFIG_DIR / "scenarios" / "scenario1.toml").read_text() + f"\n[events]\nrelease_s = {release_s}\n"
    )
    with flying(tmp_path, str(path)) as f:
        f.wait_for("offboard1", "the autopilot opened the release hook: payload released", release_s + 3.0)
        f.wait_for("plant", r"payload released at t = .* \(DO_GRIPPER to vehicle 1\)", 1.0)
        time.sleep(2.0)
        for name in ("offboard1", "offboard2"):
            assert "handing back" not in f.log(name), f.log(name)[-2000:]
        v1, v2 = _vehicles(f)
        assert v1["mode"] == v2["mode"] == "AUTO.LOITER"
        assert f.plant_stats()["payload_released_s"] is not None
        log1 = f.log("offboard1")

    def wall_s(event: str) -> float:
        m = re.search(r"^(\d\d):(\d\d):(\d\d\.\d+) offboard1 INFO vehicle 1: " + event, log1, re.M)
        assert m is not None, event
        return 3600.0 * int(m[1]) + 60.0 * int(m[2]) + float(m[3])

    m = re.search(r"scenario release_s reached at mission time ([0-9.]+) s", log1)
    assert m is not None
    period = 1.0 / load_offboard().setpoint_hz
    assert release_s <= float(m[1]) < release_s + 2.0 * period  # the first tick at or after release_s
    # ... and on the wall clock (log stamps: 1 ms resolution, taken when each line was written)
    after_s = wall_s("scenario release_s reached") - wall_s("formation engaged: mission clock started")
    print(f"scheduled release at mission time {m[1]} s, {after_s:.3f} s of wall time after the mission clock started")
    assert release_s - 0.02 < after_s < release_s + 0.1


def _setpoints(tlog: Path) -> list[mavlink.MAVLink_message]:
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog))
    out = []
    while (m := mlog.recv_match(type="SET_ATTITUDE_TARGET")) is not None:
        out.append(m)
    return out


def test_corrupt_telemetry_never_reaches_a_setpoint(formation: Formation) -> None:
    """NaN, a non-unit quaternion and position jumps on the live link: rejected one by one, the formation
    flies on with finite, in-limit setpoints; an estimator reset (every later position 5 m off) hands back."""
    cfg = load_offboard()
    relay = formation.relay
    assert relay is not None
    nan = math.nan
    t_ms = 0
    for _ in range(3):
        relay.inject(mavlink.MAVLink_local_position_ned_message(t_ms, nan, 0.0, -1.0, 0.0, 0.0, 0.0))
        relay.inject(mavlink.MAVLink_attitude_quaternion_message(t_ms, nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        relay.inject(mavlink.MAVLink_attitude_quaternion_message(t_ms, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        relay.inject(mavlink.MAVLink_local_position_ned_message(t_ms, 5.0, 0.0, -1.0, 0.0, 0.0, 0.0))  # a jump
        time.sleep(0.3)
    time.sleep(1.0)
    assert "handing back" not in formation.log("offboard1")  # single bad samples are not a reason to stop
    relay.position_offset_m = 5.0  # the estimate jumped and stays there
    formation.wait_for("offboard1", "handing back to the autopilot's hold: telemetry: .* bad position samples", 2.0)
    v1, v2 = _vehicles(formation, (1, 0))
    assert v1["mode"] == v2["mode"] == "AUTO.LOITER"
    stats = json.loads((formation.out / "offboard1_stats.json").read_text())
    tel = stats["telemetry"]
    assert tel["non_finite"] >= 6 and tel["bad_quaternion"] >= 3 and tel["jump"] >= 3 + cfg.max_bad_samples
    assert stats["fallback_setpoints"] == 0
    sps = _setpoints(formation.out / "offboard1_vehicle.tlog")
    assert len(sps) > 100
    for m in sps:
        q = np.array(m.q, dtype=float)
        assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-6
        assert math.isfinite(m.thrust) and cfg.thrust_min - 1e-6 <= m.thrust <= cfg.thrust_max + 1e-6
        w, x, y, z = q
        tilt = math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x * x + y * y))))  # angle of the body z axis
        assert tilt <= cfg.tilt_max_rad + 1e-6
