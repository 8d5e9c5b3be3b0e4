"""Real ArduCopter SITL processes flying the plant's JSON physics: find the build, start an instance, stop it.

Instance N (``arducopter --model JSON -I N``) takes its physics from UDP 9002 + 10 N (the plant,
``ycable plant --ardupilot-sim``) and serves MAVLink on SERIAL0, TCP 5760 + 10 N (one client at a time). It
runs in its own folder (its eeprom, logs and ``ID.parm`` with ``MAV_SYSID``: this firmware's name; older
releases call it SYSID_THISMAV), with ``--defaults`` = ArduPilot's SITL copter defaults, our airframe, ID.parm,
and ``--home`` = the ground below its start point. It is stopped by its own process group.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from mavlink_bridge import signing as sig
from mavlink_bridge.autopilot import decode_param_value
from ycable.launcher.children import stop_group

ARDUPILOT_DIR_ENV = "YCABLE_ARDUPILOT_DIR"
BINARY = Path("build/sitl/bin/arducopter")
COPTER_DEFAULTS = Path("Tools/autotest/default_params/copter.parm")
SERIAL0_BASE = 5760  # TCP 5760 + 10 N
STOP_TIMEOUT_S = 5.0
EKF_READY = (mavutil.mavlink.EKF_ATTITUDE | mavutil.mavlink.EKF_VELOCITY_HORIZ | mavutil.mavlink.EKF_POS_HORIZ_ABS
             | mavutil.mavlink.EKF_POS_VERT_ABS)  # fmt: skip


def ardupilot_dir() -> Path | None:
    """The ArduPilot checkout named by ``YCABLE_ARDUPILOT_DIR``; None if unset or it has no SITL build."""
    value = os.environ.get(ARDUPILOT_DIR_ENV, "").strip()
    if not value:
        return None
    root = Path(value).expanduser().resolve()
    return root if (root / BINARY).is_file() else None


def arducopter_binary(root: Path) -> Path:
    """``build/sitl/bin/arducopter`` of an ArduPilot checkout; FileNotFoundError naming what is missing."""
    path = Path(root).expanduser().resolve() / BINARY
    if not path.is_file():
        raise FileNotFoundError(f"no ArduCopter SITL build: expected {path} (`./waf configure --board sitl` "
                                "and `./waf copter` in an ArduPilot checkout)")  # fmt: skip
    return path


def write_parm(path: Path, params: dict[str, float]) -> Path:
    """An ArduPilot .parm file (``NAME VALUE`` per line)."""
    lines = [f"{n} {int(v) if v == int(v) else repr(float(v))}" for n, v in params.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def start_arducopter(
    binary: Path,
    instance: int,
    folder: Path,
    home: tuple[float, float, float],
    parms: list[Path],
    sysid: int,
    model: str = "JSON",
    extra_args: tuple[str, ...] = (),
) -> subprocess.Popen[bytes]:
    """Start ``arducopter --model MODEL -I instance`` in ``folder`` (created empty), its output to arducopter.log.

    ``model`` "JSON": the plant's physics; "+" (or any of ArduPilot's own frames): SITL's built-in physics, as a
    reference vehicle. ``extra_args``: e.g. ``--serial5=sim:vicon:`` (SITL's simulated motion capture)."""
    folder.mkdir(parents=True, exist_ok=False)
    id_parm = write_parm(folder / "ID.parm", {"MAV_SYSID": sysid})
    root = binary.parents[3]  # <checkout>/build/sitl/bin/arducopter
    defaults = ",".join(str(p) for p in [root / COPTER_DEFAULTS, *parms, id_parm])
    lat, lon, alt = home
    argv = [str(binary), "--model", model, "-I", str(instance), "-w", "--serial0", "tcp:0", "--defaults", defaults,
            "--home", f"{lat:.9f},{lon:.9f},{alt:.3f},0", *extra_args]  # fmt: skip
    with (folder / "arducopter.log").open("wb") as out:
        return subprocess.Popen(argv, cwd=folder, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)  # fmt: skip


def stop_arducopter(proc: subprocess.Popen[bytes], timeout_s: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM to its process group, SIGKILL after ``timeout_s``."""
    stop_group(proc, timeout_s)


def connect(instance: int, timeout_s: float = 30.0) -> Any:
    """A MAVLink connection to instance N's SERIAL0 (TCP 5760 + 10 N), retried until it listens."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return mavutil.mavlink_connection(f"tcp:127.0.0.1:{SERIAL0_BASE + 10 * instance}", source_system=255,
                                              source_component=mavutil.mavlink.MAV_COMP_ID_MISSIONPLANNER)  # fmt: skip
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def wait_ready(conn: Any, sysid: int, proc: subprocess.Popen[bytes], timeout_s: float) -> float:
    """Until the EKF has an absolute position (EKF_STATUS_REPORT) and the pre-arm checks pass (SYS_STATUS
    PREARM_CHECK); returns the seconds it took. RuntimeError if the process exits, TimeoutError with what is
    still missing otherwise."""
    t0 = time.monotonic()
    ekf = prearm = False
    why = ""  # ArduCopter's latest "PreArm: ..." text: what the checks still refuse
    conn.mav.request_data_stream_send(sysid, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 4, 1)
    while not (ekf and prearm):
        if proc.poll() is not None:
            raise RuntimeError(f"arducopter (system {sysid}) exited with {proc.returncode}")
        if time.monotonic() - t0 > timeout_s:
            missing = [w for w, ok in (("EKF position", ekf), ("pre-arm checks", prearm)) if not ok]
            raise TimeoutError(f"ArduCopter system {sysid} not ready in {timeout_s:g} s (no {', '.join(missing)})"
                               + (f"; it says {why!r}" if why else ""))  # fmt: skip
        m = conn.recv_match(type=["EKF_STATUS_REPORT", "SYS_STATUS", "STATUSTEXT"], blocking=True, timeout=0.5)
        if m is None or m.get_srcSystem() != sysid:
            continue
        if m.get_type() == "STATUSTEXT":
            if "PreArm" in m.text:
                why = m.text
        elif m.get_type() == "EKF_STATUS_REPORT":
            ekf = (m.flags & EKF_READY) == EKF_READY
        else:
            prearm = bool(m.onboard_control_sensors_health & mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    return time.monotonic() - t0


def read_param(conn: Any, sysid: int, name: str, timeout_s: float = 3.0) -> float:
    """PARAM_REQUEST_READ and the value PARAM_VALUE answers (ArduPilot sends numbers C-cast, not byte-wise)."""
    deadline = time.monotonic() + timeout_s
    next_send = 0.0
    while (now := time.monotonic()) < deadline:
        if now >= next_send:
            conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
            next_send = now + 0.5
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == sysid:
            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
            if pid.rstrip("\x00") == name:
                return decode_param_value(float(m.param_value), int(m.param_type), bytewise=False)
    raise TimeoutError(f"ArduCopter system {sysid}: parameter {name} not read in {timeout_s:g} s")


def close_gripper(conn: Any, sysid: int, timeout_s: float = 5.0) -> None:
    """MAV_CMD_DO_GRIPPER grab until ACCEPTED: the payload loaded (ArduPilot boots its gripper servo at
    GRIP_NEUTRAL, and a hook only opens on a release after a grab). RuntimeError if refused, TimeoutError."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            result = command(conn, sysid, mavutil.mavlink.MAV_CMD_DO_GRIPPER, 1.0,
                             float(mavutil.mavlink.GRIPPER_ACTION_GRAB), timeout_s=1.0)  # fmt: skip
        except TimeoutError:
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"ArduCopter system {sysid}: no answer to the gripper grab in {timeout_s:g} s"
                ) from None
            continue  # sent again, as before: a command on a busy link may go unanswered
        if result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"ArduCopter system {sysid} refused the gripper grab (MAV_RESULT {result})")
        return


def local_position(conn: Any, sysid: int, timeout_s: float = 5.0) -> tuple[float, float, float]:
    """The EKF's LOCAL_POSITION_NED x, y, z [m] (asked for with MAV_CMD_REQUEST_MESSAGE); TimeoutError."""
    deadline = time.monotonic() + timeout_s
    next_send = 0.0
    while (now := time.monotonic()) < deadline:
        if now >= next_send:
            msg_id = float(mavutil.mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
            conn.mav.command_long_send(sysid, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0)
            next_send = now + 0.5
        m = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == sysid:
            return float(m.x), float(m.y), float(m.z)
    raise TimeoutError(f"ArduCopter system {sysid}: no LOCAL_POSITION_NED in {timeout_s:g} s")


def command(conn: Any, sysid: int, command_id: int, *params: float, timeout_s: float = 5.0) -> int:
    """COMMAND_LONG (params padded to seven) and the MAV_RESULT of its COMMAND_ACK from ``sysid``; TimeoutError."""
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    conn.mav.command_long_send(sysid, 1, command_id, 0, *p)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.get_srcSystem() == sysid and m.command == command_id:
            return int(m.result)
    raise TimeoutError(f"ArduCopter system {sysid}: no COMMAND_ACK for command {command_id} in {timeout_s:g} s")


def setup_signing(conn: Any, sysid: int, key: bytes, timeout_s: float = 10.0) -> None:
    """Store ``key`` in ArduCopter ``sysid`` as the specification provisions it: SETUP_SIGNING over SERIAL0
    (``conn``), the link ArduPilot treats as secure (USB on a flight controller); then wait until what it
    sends is signed with it. Call while disarmed (ArduPilot refuses it armed). TimeoutError otherwise."""
    conn.mav.setup_signing_send(sysid, 1, list(key), sig.now_ticks())
    check = sig.Verifier(key)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.2)
        if m is None or m.get_type() == "BAD_DATA" or m.get_srcSystem() != sysid:
            continue
        if check.check(m.get_msgbuf(), m.get_msgId(), m.get_srcSystem(), m.get_srcComponent()) == "":
            return
    raise TimeoutError(f"ArduCopter system {sysid} does not sign with the key of [signing] autopilot_key_file")
