"""Real PX4 v1.16 SITL processes: find the build, start an instance in its own folder, talk parameters, stop it.

Used by ``ycable sitl SCENARIO --px4`` (:mod:`ycable.launcher.sitl_px4`) and by the tests and benches
that fly real PX4 (tests/px4_sitl.py). PX4's ports are fixed by its instance number N
(``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink`` and ``px4-rc.mavlinksim``), all on 127.0.0.1:

* offboard/API link: PX4 sends from UDP 14580+N to 14540+N ("onboard" stream set);
* GCS link: 18570+N to 14550;
* simulator (``PX4_SIM_MODEL=none_iris``): PX4 connects to TCP 4560+N; system id N+1.

An instance is started in a session of its own (``start_new_session``) and stopped by its process
group: SIGTERM, then SIGKILL after ``STOP_TIMEOUT_S``; the ``/tmp/px4-sock-N`` file it leaves is removed.
Two PX4 instances with one number cannot run on one machine (PX4 holds a lock on ``/tmp/px4_lock-N``).
"""

from __future__ import annotations

import fcntl
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from mavlink_bridge.autopilot import decode_param_value, encode_param_value
from ycable.launcher.children import stop_group

PX4_DIR_ENV = "YCABLE_PX4_DIR"
BUILD = Path("build/px4_sitl_default")
SKIP_REASON = (
    f"real PX4 SITL not available: set {PX4_DIR_ENV} to a PX4-Autopilot v1.16 checkout built with "
    "`make px4_sitl_default` (it must contain build/px4_sitl_default/bin/px4)"
)
SIM_MODEL = "sihsim_quadx"
OFFBOARD_PORT_BASE = 14540  # our end of instance N's offboard link: 14540 + N (PX4's end: 14580 + N)
GCS_SYSID = 255  # we talk to PX4 as a ground station / companion on system 255
GCS_COMPID = mavutil.mavlink.MAV_COMP_ID_MISSIONPLANNER
STOP_TIMEOUT_S = 5.0  # SIGTERM, then this long, then SIGKILL
PARAM_TIMEOUT_S = 3.0  # one PARAM_REQUEST_READ / PARAM_SET: resend until answered, at most this long
PARAM_RESEND_S = 0.5
LOG_TAIL_CHARS = 3000
PREARM_CHECK = mavutil.mavlink.MAV_SYS_STATUS_PREARM_CHECK
EXTRA_READY_TYPES = ("GPS_GLOBAL_ORIGIN", "STATUSTEXT")  # passed to wait_ready's tick
INT_PARAM_TYPES = {
    mavutil.mavlink.MAV_PARAM_TYPE_UINT8, mavutil.mavlink.MAV_PARAM_TYPE_INT8, mavutil.mavlink.MAV_PARAM_TYPE_UINT16,
    mavutil.mavlink.MAV_PARAM_TYPE_INT16, mavutil.mavlink.MAV_PARAM_TYPE_UINT32, mavutil.mavlink.MAV_PARAM_TYPE_INT32,
}  # fmt: skip


def px4_dir() -> Path | None:
    """The PX4 checkout named by ``YCABLE_PX4_DIR``; None if unset or it has no SITL build."""
    value = os.environ.get(PX4_DIR_ENV, "").strip()
    if not value:
        return None
    root = Path(value).expanduser().resolve()
    return root if (root / BUILD / "bin" / "px4").is_file() and (root / BUILD / "etc").is_dir() else None


def lock_path(instance: int) -> Path:
    """The file PX4's server holds an fcntl write lock on while instance ``instance`` runs."""
    return Path(f"/tmp/px4_lock-{instance}")


def socket_path(instance: int) -> Path:
    """The Unix socket PX4's server creates for its ``px4-*`` clients, and leaves behind."""
    return Path(f"/tmp/px4-sock-{instance}")


def instance_running(instance: int) -> bool:
    """Whether some PX4 already runs as ``instance`` (PX4's own test: is its lock file locked?)."""
    path = lock_path(instance)
    if not path.exists():
        return False
    with path.open("rb+") as f:
        try:
            fcntl.lockf(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.lockf(f, fcntl.LOCK_UN)
    return False


def _decode_param(msg: Any) -> float:
    """PARAM_VALUE's value: PX4 sends integer parameters byte-wise in the float field."""
    return decode_param_value(float(msg.param_value), int(msg.param_type), bytewise=True)


def _encode_param(value: float, param_type: int) -> float:
    """The float field of a PARAM_SET of ``value`` (byte-wise for PX4's INT32 parameters)."""
    if param_type in INT_PARAM_TYPES and value != round(value):
        raise ValueError(f"integer parameter cannot take {value}")
    return encode_param_value(value, param_type, bytewise=True)


def _param_id(msg: Any) -> str:
    pid = msg.param_id
    return (pid.decode(errors="replace") if isinstance(pid, bytes) else pid).rstrip("\x00")


@dataclass
class Px4Instance:
    """One running PX4 SIH instance and our MAVLink connection to its offboard link."""

    instance: int
    sysid: int
    proc: subprocess.Popen[bytes]
    work_dir: Path
    log_path: Path
    mav: Any  # pymavlink mavudp on udpin:127.0.0.1:14540+instance
    ready_s: float = math.nan  # start to ready (heartbeat, PREARM_CHECK, local position)
    param_types: dict[str, int] = field(default_factory=dict)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def offboard_port(self) -> int:
        return OFFBOARD_PORT_BASE + self.instance

    def log(self, n_chars: int = LOG_TAIL_CHARS) -> str:
        """The last ``n_chars`` of PX4's stdout/stderr log."""
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:]
        except OSError as exc:
            return f"(no log: {exc})"

    def read_param(self, name: str, timeout_s: float = PARAM_TIMEOUT_S) -> float:
        """PARAM_REQUEST_READ of ``name`` and the value of the PARAM_VALUE that answers it."""
        return self._param_exchange(name, None, timeout_s)

    def set_param(self, name: str, value: float, timeout_s: float = PARAM_TIMEOUT_S) -> float:
        """PARAM_SET ``name`` = ``value``, confirmed by the PARAM_VALUE PX4 answers; returns that value.

        The parameter's type is read first (PX4 refuses a PARAM_SET whose type differs), and a
        confirmation that differs from ``value`` (beyond float32 rounding) raises.
        """
        if name not in self.param_types:
            self.read_param(name, timeout_s)
        got = self._param_exchange(name, value, timeout_s)
        if not math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6):
            raise RuntimeError(f"PX4 instance {self.instance}: set {name} = {value}, it answered {got}")
        return got

    def _param_exchange(self, name: str, value: float | None, timeout_s: float) -> float:
        if len(name) > 16:
            raise ValueError(f"parameter name longer than 16 characters: {name}")
        deadline = time.monotonic() + timeout_s
        next_send = 0.0
        while (now := time.monotonic()) < deadline:
            if now >= next_send:
                if value is None:
                    self.mav.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
                else:
                    ptype = self.param_types[name]
                    self.mav.mav.param_set_send(self.sysid, 1, name.encode(), _encode_param(value, ptype), ptype)
                next_send = now + PARAM_RESEND_S
            msg = self.mav.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if msg is not None and msg.get_srcSystem() == self.sysid and _param_id(msg) == name:
                self.param_types[name] = msg.param_type
                got = _decode_param(msg)
                if value is None or math.isclose(got, value, rel_tol=1e-6, abs_tol=1e-6):
                    return got
        what = "read" if value is None else f"set to {value}"
        raise TimeoutError(f"PX4 instance {self.instance}: parameter {name} not {what} in {timeout_s:g} s")


def stop_instance(proc: subprocess.Popen[bytes], instance: int, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM to the instance's own process group, SIGKILL after ``timeout_s``; remove its socket file."""
    stop_group(proc, timeout_s)
    socket_path(instance).unlink(missing_ok=True)
    return proc.returncode if proc.returncode is not None else -signal.SIGKILL


def px4_binary(root: Path) -> Path:
    """The ``px4`` binary of a PX4 checkout (or of its build folder); FileNotFoundError naming what is missing."""
    root = Path(root).expanduser().resolve()
    for cand in (root / BUILD, root):
        if (cand / "bin" / "px4").is_file() and (cand / "etc").is_dir():
            return cand / "bin" / "px4"
    raise FileNotFoundError(f"no PX4 SITL build in {root}: expected {root / BUILD}/bin/px4 and etc/ "
                            "(build it with `make px4_sitl_default` in a PX4-Autopilot v1.16 checkout)")  # fmt: skip


def boot_env(model: str, simulator: str | None, boot_params: Mapping[str, float] | None) -> dict[str, str]:
    """The environment of a PX4 instance: ours without inherited PX4_* settings, the model, the simulator and
    one ``PX4_PARAM_<name>`` per boot parameter (rcS sets each before any module starts)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
    env["PX4_SIM_MODEL"] = model
    if simulator:
        env["PX4_SIMULATOR"] = simulator
    for name, value in (boot_params or {}).items():
        env[f"PX4_PARAM_{name}"] = str(int(value)) if value == int(value) else repr(float(value))
    return env


def start_px4(
    binary: Path, instance: int, folder: Path, env: Mapping[str, str], log_path: Path
) -> subprocess.Popen[bytes]:
    """Start ``px4 -i instance`` in ``folder`` (created empty: stock parameters, no old dataman), its output
    to ``log_path``."""
    if instance_running(instance):
        raise RuntimeError(f"a PX4 instance {instance} is already running ({lock_path(instance)} is locked)")
    folder.mkdir(parents=True, exist_ok=False)
    argv = [str(binary), "-i", str(instance), "-d", str(binary.parent.parent / "etc")]
    with log_path.open("wb") as out:
        return subprocess.Popen(argv, cwd=folder, env=dict(env), stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip


def wait_ready(
    h: Px4Instance, t_start: float, timeout_s: float, tick: Callable[[Px4Instance, Any], None] | None = None
) -> None:
    """Block until ``h`` sends its HEARTBEAT, is armable (PREARM_CHECK) and streams LOCAL_POSITION_NED;
    ``tick(h, message or None)`` is called after every wait of at most 0.2 s."""
    heartbeat = prearm = position = False
    while not (heartbeat and prearm and position):
        if h.proc.poll() is not None:
            raise RuntimeError(f"PX4 instance {h.instance} exited with {h.proc.returncode}; log tail:\n{h.log()}")
        if time.monotonic() - t_start > timeout_s:
            missing = [w for w, ok in (("HEARTBEAT", heartbeat), ("SYS_STATUS PREARM_CHECK", prearm),
                                       ("LOCAL_POSITION_NED", position)) if not ok]  # fmt: skip
            raise TimeoutError(f"PX4 instance {h.instance} not ready in {timeout_s:g} s (no {', '.join(missing)}); "
                               f"log tail of {h.log_path}:\n{h.log()}")  # fmt: skip
        msg = h.mav.recv_match(type=["HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED", *EXTRA_READY_TYPES],
                               blocking=True, timeout=0.2)  # fmt: skip
        if tick is not None:
            tick(h, msg)  # e.g. set the EKF's global origin (motion capture: no GPS)
        if msg is None or msg.get_srcSystem() != h.sysid:
            continue
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4:
            if not heartbeat:  # say who we are once, so PX4 sees a ground station on this link
                h.mav.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            heartbeat = True
        elif kind == "SYS_STATUS":
            prearm = bool(msg.onboard_control_sensors_health & PREARM_CHECK)
        elif kind == "LOCAL_POSITION_NED":
            position = True
    h.ready_s = time.monotonic() - t_start
