"""Real PX4 SITL (SIH, the simulator inside PX4) for the tests and benches: start, wait until armable, stop.

The tests that fly real PX4 need a PX4 v1.16 checkout built with ``make px4_sitl_default``; the
environment variable ``YCABLE_PX4_DIR`` names it, and without it they skip::

    pytestmark = pytest.mark.skipif(px4_dir() is None, reason=SKIP_REASON)

``px4_sih(n, work_dir)`` starts instances 0..n-1 of ``sihsim_quadx`` (``PX4_SIM_MODEL=sihsim_quadx
PX4_SIMULATOR=sihsim px4 -i N -d etc``), each in its own empty folder ``work_dir/px4_N``, so each boots
on stock parameters and leaves its log, ``parameters.bson`` and ``.ulg`` there. PX4's ports, per
instance N (``ROMFS/.../px4-rc.mavlink``), all on 127.0.0.1:

* offboard/API link: PX4 sends from UDP 14580+N to 14540+N ("onboard" stream set) and answers
  whoever sends to 14580+N; the handle's ``mav`` listens on ``udpin:127.0.0.1:14540+N``;
* GCS link: 18570+N to 14550; SIH ground truth (HIL_STATE_QUATERNION, 25 Hz): 19450+N to 19410+N.

An instance is ready when (1) it sends a HEARTBEAT from system N+1 on its offboard link and (2)
SYS_STATUS has MAV_SYS_STATUS_PREARM_CHECK in ``onboard_control_sensors_health`` and LOCAL_POSITION_NED
arrives. (2) is what "the estimator is ready" means: LOCAL_POSITION_NED streams from boot, long
before EKF2 has a position (it has none until its GPS checks pass); the PREARM_CHECK bit is
commander's "armable in the current mode" (the boot mode is AUTO.LOITER, which needs a valid local
position), set about 4-5 s after start, when the log says "Ready for takeoff!". ESTIMATOR_STATUS
flags reach 0x3ff a little earlier, but they say nothing about the other arming checks.

SIH runs in lockstep: PX4's clock (``time_boot_ms``) is simulation time, paced to wall time at 1x
but not locked to it; map host times onto it with TIMESYNC or the echo of a setpoint, never by
assuming the two clocks run together. Stopping: SIGTERM to the instance's own process group, SIGKILL
after ``STOP_TIMEOUT_S``, then the ``/tmp/px4-sock-N`` file it leaves is removed. A test that uses this
must be marked ``processes`` (tests/conftest.py): it starts processes and opens sockets.
"""

from __future__ import annotations

import fcntl
import math
import os
import signal
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil

from ground.geodesy import ned_from_geodetic
from mavlink_bridge.autopilot import decode_param_value, encode_param_value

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
    if proc.poll() is None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)  # its own group: start_new_session made it the leader
            except ProcessLookupError:
                break
            try:
                proc.wait(timeout_s)
                break
            except subprocess.TimeoutExpired:
                continue
    socket_path(instance).unlink(missing_ok=True)
    return proc.returncode if proc.returncode is not None else -signal.SIGKILL


def _start(
    root: Path, instance: int, work_dir: Path, stack: ExitStack, boot_params: Mapping[str, float] | None = None
) -> Px4Instance:
    """Start instance ``instance`` in ``work_dir/px4_<instance>`` (connection first: no HEARTBEAT missed).

    ``boot_params`` are set by PX4's rcS before any module starts (``PX4_PARAM_<name>``), for those
    that need a reboot (EKF2_HGT_REF, EKF2_MAG_TYPE, ...) and SIH's home (SIH_LOC_LAT0/LON0/H0).
    """
    if instance_running(instance):
        raise RuntimeError(f"a PX4 instance {instance} is already running ({lock_path(instance)} is locked)")
    folder = work_dir / f"px4_{instance}"
    folder.mkdir(parents=True, exist_ok=False)  # empty: stock parameters, no old dataman
    log_path = folder / "px4.log"
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # as ycable's autopilot link: MAVLink 2 (ODOMETRY etc.)
        os.environ["MAVLINK20"] = "1"  # mavutil picks the wire version from this when it loads a dialect
        mavutil.set_dialect("ardupilotmega")
    mav = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{OFFBOARD_PORT_BASE + instance}", source_system=GCS_SYSID, source_component=GCS_COMPID
    )
    stack.callback(mav.close)
    mav.mav.robust_parsing = True
    env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}  # no inherited speed factor etc.
    env.update(PX4_SIM_MODEL=SIM_MODEL, PX4_SIMULATOR="sihsim")
    for name, value in (boot_params or {}).items():  # rcS: `param set <name> <value>` for each PX4_PARAM_<name>
        env[f"PX4_PARAM_{name}"] = str(int(value)) if value == int(value) else repr(float(value))
    argv = [str(root / BUILD / "bin" / "px4"), "-i", str(instance), "-d", str(root / BUILD / "etc")]
    with log_path.open("wb") as out:
        proc = subprocess.Popen(argv, cwd=folder, env=env, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
    stack.callback(stop_instance, proc, instance)
    return Px4Instance(instance, instance + 1, proc, folder, log_path, mav)


def _wait_ready(h: Px4Instance, t_start: float, timeout_s: float) -> None:
    """Block until ``h`` sends its HEARTBEAT, is armable (PREARM_CHECK) and streams LOCAL_POSITION_NED."""
    heartbeat = prearm = position = False
    while not (heartbeat and prearm and position):
        if h.proc.poll() is not None:
            raise RuntimeError(f"PX4 instance {h.instance} exited with {h.proc.returncode}; log tail:\n{h.log()}")
        if time.monotonic() - t_start > timeout_s:
            missing = [w for w, ok in (("HEARTBEAT", heartbeat), ("SYS_STATUS PREARM_CHECK", prearm),
                                       ("LOCAL_POSITION_NED", position)) if not ok]  # fmt: skip
            raise TimeoutError(f"PX4 instance {h.instance} not ready in {timeout_s:g} s (no {', '.join(missing)}); "
                               f"log tail of {h.log_path}:\n{h.log()}")  # fmt: skip
        msg = h.mav.recv_match(type=["HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED"], blocking=True, timeout=0.2)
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


def sih_homes(lat_deg: float, lon_deg: float, alt_m: float, east_m: float) -> list[tuple[float, float, float]]:
    """Two SIH homes (SIH_LOC_LAT0, _LON0, _H0), the second ``east_m`` east of the first, as PX4 stores them:
    the parameters are float32, so both are float32 values and the second longitude is the float32 nearest
    ``east_m`` east (one step is about 7 cm here). The true offset: ned_from_geodetic of the two."""
    lat, lon0, alt = (float(np.float32(v)) for v in (lat_deg, lon_deg, alt_m))
    step = float(np.spacing(np.float32(lon0)))
    step_m = ned_from_geodetic(lat, lon0 + step, alt, lat, lon0, alt)[1]
    lon1 = float(np.float32(lon0) + np.float32(round(east_m / step_m) * step))
    return [(lat, lon0, alt), (lat, lon1, alt)]


@contextmanager
def px4_sih(
    n: int,
    work_dir: Path,
    *,
    params: dict[str, float] | None = None,
    timeout_s: float = 60.0,
    boot_params: Mapping[str, float] | Sequence[Mapping[str, float]] | None = None,
    first: int = 0,
) -> Iterator[list[Px4Instance]]:
    """Instances first..first+n-1 of PX4 SIH, each ready (armable) and with ``params`` set and confirmed.

    ``boot_params`` (one mapping for all, or one per instance) are set at boot, before "ready".

    Yields one :class:`Px4Instance` per instance (system id = instance + 1). Whatever happens, on
    exit the connections are closed and the processes stopped by their own process groups. An
    instance that exits or is not ready within ``timeout_s`` (from its start) raises with its log tail.
    """
    root = px4_dir()
    if root is None:
        raise RuntimeError(SKIP_REASON)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    with ExitStack() as stack:
        t_start = time.monotonic()
        per = [boot_params] * n if boot_params is None or isinstance(boot_params, Mapping) else list(boot_params)
        if len(per) != n:
            raise ValueError(f"boot_params: {len(per)} mappings for {n} instances")
        handles = [_start(root, first + i, Path(work_dir), stack, per[i]) for i in range(n)]  # all boot together
        for h in handles:
            _wait_ready(h, t_start, timeout_s)
            for name, value in (params or {}).items():
                try:
                    h.set_param(name, value)
                except (TimeoutError, RuntimeError) as exc:
                    raise RuntimeError(f"{exc}; log tail:\n{h.log()}") from exc
        yield handles
