"""``ycable sitl SCENARIO --px4 DIR``: real PX4 v1.16 SITL flying the Y-cable plant, ``ycable offboard`` on top.

The processes, each in a session of its own with its log in the run folder:

* ``plant``: ``ycable plant SCENARIO --px4-sim``, PX4's simulator (:mod:`sim_plant.px4_server`) on TCP
  4560 + instance, paced to the wall clock;
* ``px4_1``, ``px4_2``: PX4 instances K and K + 1 (``PX4_SIM_MODEL=none_iris``; system ids K + 1 and
  K + 2, so 1 and 2 for the default K = 0), each in ``px4_<vehicle>/`` of the run folder, with our
  airframe's parameters at boot (:mod:`ground.px4_airframe`); once both are ready (HEARTBEAT, PREARM_CHECK,
  a local position) every airframe parameter is read back and compared;
* ``offboard1``, ``offboard2``: ``ycable offboard --takeoff`` per vehicle (arm, PX4's own take-off,
  OFFBOARD, the formation; vehicle 1 exits when the mission is flown). With ``px4_only`` instead:
  ``ycable px4-position`` per vehicle, each sent its reference as position setpoints (PX4's own
  position control, no cooperative controller): the baseline.

Any process that exits early is reported by name with its last log lines, and every process is
stopped (process groups: PX4's own threads and children too). The run folder gets the plant's truth
rows, each controller's records and tlog, both PX4 logs and ULogs, and the summary.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import socket
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from pymavlink import mavutil

from flightstack.offboard_supervisor import MISSION_COMPLETE
from ground.config_file import CONFIG_DIR
from ground.mocap_config import load_mocap
from ground.offboard_config import load_offboard
from ground.px4_airframe import load_px4_airframe
from ground.px4_sim_config import load_px4_sim
from ground.runconfig import load_run_configs
from ground.sitl_config import SitlConfig
from ycable.launcher.children import (
    STOP_GRACE_S,
    Child,
    SitlError,
    free_ports,
    interrupt,
    offboard_argv,
    port_free,
    spawn,
    stop_all,
    ycable_argv,
)
from ycable.launcher.offboard_result import offboard_result
from ycable.launcher.px4_process import (
    GCS_COMPID,
    GCS_SYSID,
    OFFBOARD_PORT_BASE,
    Px4Instance,
    boot_env,
    instance_running,
    px4_binary,
    start_px4,
    stop_instance,
    wait_ready,
)
from ycable.outputs import ulog
from ycable.outputs.result import RunResult

PX4_MODEL = "none_iris"  # PX4's airframe 10016: simulator_mavlink, quad X; our parameters on top
HIL_BASE_PORT = 4560  # PX4 connects to 4560 + instance (px4-rc.mavlinksim): not movable
PX4_LOCAL_BASE = 14580  # PX4's own end of instance N's offboard link (px4-rc.mavlink)
READY_TIMEOUT_S = 120.0  # boot, the simulator connection, EKF2's GPS checks (wall clock; generous on a loaded host)
START_MARGIN_S = 60.0  # arming, take-off, the switch to OFFBOARD (wall clock, before the mission)
FRAMES = ("mocap", "gps")  # the plant as the lab's motion capture (one shared frame), or GPS only
PARAM_TOLERANCE = 1e-4  # float32 storage of a value we set: relative


@dataclass
class Px4Run:
    """Handles of a running ``--px4`` SITL (for tests that need to poke at it)."""

    out_dir: Path
    sitl: SitlConfig
    first_instance: int
    children: list[Child] = field(default_factory=list)
    px4: list[tuple[subprocess.Popen[bytes], int, Path]] = field(default_factory=list)  # process, instance, log
    label: str = "px4"  # the autopilots' folder and report prefix: px4_1, px4_2 (ArduPilot: ardupilot_N)
    kind: str = "PX4"
    stop_autopilot: Callable[[subprocess.Popen[bytes], int], object] = stop_instance

    def child(self, name: str) -> Child:
        return next(c for c in self.children if c.name == name)


def free_first_instance(start: int = 0) -> int:
    """The lowest K >= start with PX4 instances K and K + 1 not running and their simulator ports free."""
    for k in range(start, start + 20):
        if any(instance_running(k + i) for i in (0, 1)):
            continue
        try:
            free = [port_free(HIL_BASE_PORT + k + i) and port_free(OFFBOARD_PORT_BASE + k + i, socket.SOCK_DGRAM)
                    for i in (0, 1)]  # fmt: skip
        except OSError:
            continue
        if all(free):
            return k
    raise SitlError(f"no two free PX4 instances between {start} and {start + 20}")


def offboard_config_for(out: Path, frame: str, source: Path | None = None) -> Path:
    """A copy of offboard.toml in the run folder with ``[frame] source`` = ``frame``."""
    source = source or CONFIG_DIR / "offboard.toml"
    text = source.read_text()
    text, n = re.subn(r'(?m)^source = "\w+"', f'source = "{frame}"', text, count=1)
    if n != 1:
        raise ValueError("offboard.toml has no [frame] source line to set")
    loaded = load_offboard(source)  # the key files, resolved against the source's folder, not the copy's
    for key in ("gcs_key_file", "autopilot_key_file"):
        value = getattr(loaded, key)
        if value:
            text = re.sub(rf'(?m)^{key} = "[^"]*"', f'{key} = "{value}"', text, count=1)
    path = out / "offboard.toml"
    path.write_text(text)
    return path


def check_params(h: Px4Instance, want: dict[str, float]) -> list[str]:
    """Every airframe parameter as PX4 reports it against what we set; the mismatches, described."""
    bad = []
    for name, value in want.items():
        try:
            got = h.read_param(name)
        except TimeoutError:
            bad.append(f"{name}: PX4 does not know it (no PARAM_VALUE)")
            continue
        if not math.isclose(got, value, rel_tol=PARAM_TOLERANCE, abs_tol=1e-6):
            bad.append(f"{name}: set {value:g}, PX4 has {got:g}")
    return bad


def run_sitl_px4(
    scenario: str,
    out_dir: Path,
    px4_root: Path,
    *,
    px4_only: bool = False,
    duration_s: float | None = None,
    config_dir: Path | None = None,
    first_instance: int | None = None,
    speed: float = 1.0,
    frame: str = "mocap",
    on_started: Callable[[Px4Run], None] | None = None,
) -> RunResult:
    """Fly one scenario on two real PX4 instances inside the plant; returns its RunResult (mission time)."""
    binary = px4_binary(px4_root)
    cfgs = load_run_configs(scenario, config_dir, duration_s)
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    cdir = config_dir or CONFIG_DIR
    airframe = load_px4_airframe(cfgs.vehicle, cdir / "px4_airframe.toml", load_offboard(cdir / "offboard.toml"))
    boot = dict(airframe)
    origin_tick = None
    if frame == "mocap":  # EKF2 fuses the plant's motion capture only, and needs its global origin from us
        boot.update(dict(load_mocap(cdir / "mocap.toml").px4_params))
        home = load_px4_sim(cdir / "px4_sim.toml").home
        origin_tick = OriginSetter(round(home[0] * 1e7), round(home[1] * 1e7))
    k = free_first_instance() if first_instance is None else first_instance
    sitl = cfgs.sitl
    zenoh = free_ports(2, sitl.hil_host)
    sitl = sitl.with_all_ports([HIL_BASE_PORT + k, HIL_BASE_PORT + k + 1, *zenoh, sitl.gcs_port,
                                OFFBOARD_PORT_BASE + k, OFFBOARD_PORT_BASE + k + 1, PX4_LOCAL_BASE + k,
                                PX4_LOCAL_BASE + k + 1])  # fmt: skip
    sitl = _with_sysids(sitl, (k + 1, k + 2))
    out_dir.mkdir(parents=True, exist_ok=True)
    ports = ",".join(str(p) for p in sitl.all_ports())
    common = ["--out", str(out_dir), "--ports", ports, "--speed", repr(speed)]
    if config_dir is not None:
        common += ["--config-dir", str(config_dir)]
    plant_args = ["--px4-sim", "--px4-frame", frame]
    mission_s = cfgs.scenario.duration_s
    run = Px4Run(out_dir, sitl, k)
    wall0 = time.perf_counter()
    meta: dict[str, object] = {"px4_binary": str(binary), "instances": [k, k + 1], "sysids": [k + 1, k + 2],
                               "px4_only": px4_only, "frame": frame, "boot_params": boot}  # fmt: skip
    try:
        run.children.append(spawn("plant", ycable_argv("plant", scenario, *plant_args, *common), out_dir))
        _await_listening(run, sitl)
        meta["ready_wall_s"] = _boot_px4(run, binary, boot, airframe, origin_tick)
        ocfg = offboard_config_for(out_dir, frame, cdir / "offboard.toml")
        _start_controllers(run, scenario, px4_only, ocfg, common, duration_s, config_dir)
        if on_started is not None:
            on_started(run)
        _watch(run, (mission_s + START_MARGIN_S) / speed + STOP_GRACE_S)
    except BaseException:
        _stop(run)
        raise
    _stop(run)
    meta["wall_s"] = time.perf_counter() - wall0
    (out_dir / "px4_run.json").write_text(json.dumps(meta, indent=2, default=str))
    _mission_flown(out_dir, px4_only)
    result = offboard_result(
        out_dir, cfgs, float(meta["wall_s"]), harness="sitl-px4-only" if px4_only else "sitl-px4", ude=not px4_only
    )
    result.summary["px4"] = {k: meta[k] for k in ("instances", "sysids", "px4_only", "frame", "ready_wall_s")}
    result.summary["ulogs"] = sorted(p.name for p in out_dir.glob("*.ulg"))
    truths = ulog.plant_truths(out_dir)
    try:
        result.summary["px4_ulogs"] = [ulog.summary(p, None if truths is None else truths[i], frame == "mocap")
                                       for i, p in enumerate(ulog.run_ulogs(out_dir))]  # fmt: skip
    except (OSError, ValueError, KeyError) as exc:  # a truncated log (PX4 killed) must not lose the run
        result.summary["px4_ulogs"] = f"unreadable: {exc}"
    return result


def _boot_px4(
    run: Px4Run, binary: Path, boot: dict[str, float], airframe: dict[str, float], origin: OriginSetter | None
) -> list[float]:
    """Start both PX4 instances, set their EKF origins (motion capture), wait until both are ready and check
    every airframe parameter against what each reports; returns each one's time to ready [s]."""
    k, out_dir = run.first_instance, run.out_dir
    conns = []
    try:
        for i in (0, 1):  # our end of the offboard link first: no HEARTBEAT missed
            conns.append(mavutil.mavlink_connection(f"udpin:127.0.0.1:{OFFBOARD_PORT_BASE + k + i}",
                                                    source_system=GCS_SYSID, source_component=GCS_COMPID))  # fmt: skip
            folder = out_dir / f"px4_{i + 1}"
            proc = start_px4(binary, k + i, folder, boot_env(PX4_MODEL, None, boot), folder / "px4.log")
            run.px4.append((proc, k + i, folder / "px4.log"))
        handles = [Px4Instance(k + i, k + i + 1, run.px4[i][0], out_dir / f"px4_{i + 1}", run.px4[i][2], conns[i])
                   for i in (0, 1)]  # fmt: skip
        t0 = time.monotonic()
        if origin is not None:
            _set_origins(run, handles, origin)
        for h in handles:
            _ready_or_fail(run, h, t0, origin)
        for i, h in enumerate(handles):
            bad = check_params(h, airframe)
            if bad:
                raise SitlError(f"px4_{i + 1}: our airframe's parameters did not take: " + "; ".join(bad))
        return [round(h.ready_s, 2) for h in handles]
    finally:
        for c in conns:
            c.close()  # the controllers bind 14540 + instance


def _start_controllers(
    run: Px4Run,
    scenario: str,
    px4_only: bool,
    ocfg: Path,
    common: list[str],
    duration_s: float | None,
    config_dir: Path | None,
) -> None:
    """The two ``ycable offboard --takeoff`` controllers, or (``px4_only``) the one ``ycable px4-position``."""
    k = run.first_instance
    urls = [f"udpin:127.0.0.1:{OFFBOARD_PORT_BASE + k + i}" for i in (0, 1)]
    if px4_only:  # one ground-station script for both: PX4's own position control
        extra = ["--duration", repr(duration_s)] if duration_s is not None else []
        if config_dir is not None:
            extra += ["--config-dir", str(config_dir)]
        argv = ycable_argv("px4-position", "--scenario", scenario, "--out", str(run.out_dir),
                           "--vehicle", urls[0], "--vehicle", urls[1], "--sysid", str(k + 1),
                           "--sysid", str(k + 2), *extra)  # fmt: skip
        run.children.append(spawn("offboard1", argv, run.out_dir))
        return
    for i in (0, 1):
        argv = offboard_argv(i, ["--scenario", scenario, "--vehicle", urls[i], "--sysid", str(k + i + 1),
                                 "--takeoff", "--offboard-config", str(ocfg), "--autopilot-model", "px4_plant",
                                 *common], duration_s)  # fmt: skip
        run.children.append(spawn(f"offboard{i + 1}", argv, run.out_dir))


def _with_sysids(sitl: SitlConfig, ids: tuple[int, int]) -> SitlConfig:
    return replace(sitl, system_ids=ids)


def _await_listening(run: Px4Run, sitl: SitlConfig, timeout_s: float = 60.0) -> None:
    """Wait until the plant has bound both simulator ports (probed by binding, never by connecting: the
    first connection to a port is its vehicle's), so that a plant failing at start is a clear error."""
    deadline = time.monotonic() + timeout_s
    plant = run.child("plant")
    while any(port_free(p) for p in sitl.hil_ports):
        if plant.proc.poll() is not None:
            raise SitlError(f"plant exited at start (code {plant.proc.returncode}):\n{plant.tail()}")
        if time.monotonic() > deadline:
            raise SitlError(f"plant not listening on tcp {sitl.hil_ports} after {timeout_s:.0f} s")
        time.sleep(0.1)


class OriginSetter:
    """wait_ready's tick: SET_GPS_GLOBAL_ORIGIN (the plant's home, altitude 0: docs/px4.md) once a second until
    PX4 echoes it in GPS_GLOBAL_ORIGIN; PX4's STATUSTEXT on the way is logged."""

    def __init__(self, lat_e7: int, lon_e7: int) -> None:
        self.lat_e7, self.lon_e7 = lat_e7, lon_e7
        self.done: set[int] = set()
        self.next_s: dict[int, float] = {}

    def __call__(self, h: Px4Instance, msg: object) -> None:
        if msg is not None and msg.get_srcSystem() == h.sysid:  # type: ignore[attr-defined]
            kind = msg.get_type()  # type: ignore[attr-defined]
            if kind == "GPS_GLOBAL_ORIGIN" and abs(msg.latitude - self.lat_e7) <= 1:  # type: ignore[attr-defined]
                self.done.add(h.sysid)
        now = time.monotonic()
        if h.sysid not in self.done and now >= self.next_s.get(h.sysid, 0.0):
            h.mav.mav.set_gps_global_origin_send(h.sysid, self.lat_e7, self.lon_e7, 0, 0)
            self.next_s[h.sysid] = now + 1.0


def _set_origins(run: Px4Run, handles: list[Px4Instance], tick: OriginSetter, timeout_s: float = 60.0) -> None:
    """Both EKFs' global origin set (and echoed) before either sets its home: a home set first keeps its own
    altitude, and the take-off altitude (AMSL) computed from it would be off by the difference."""
    deadline = time.monotonic() + timeout_s
    while len(tick.done) < len(handles):
        if time.monotonic() > deadline:
            missing = [h.sysid for h in handles if h.sysid not in tick.done]
            raise SitlError(f"PX4 system(s) {missing} did not take the global origin in {timeout_s:.0f} s")
        for i, (proc, _inst, log) in enumerate(run.px4):
            if proc.poll() is not None:
                raise SitlError(f"px4_{i + 1} exited at start (code {proc.returncode}):\n{_px4_tail(log)}")
        for h in handles:
            tick(h, h.mav.recv_match(type=["GPS_GLOBAL_ORIGIN"], blocking=True, timeout=0.05))


def _ready_or_fail(run: Px4Run, h: Px4Instance, t0: float, tick: OriginSetter | None) -> None:
    plant = run.child("plant")
    try:
        wait_ready(h, t0, READY_TIMEOUT_S, tick)
    except (RuntimeError, TimeoutError) as exc:
        if plant.proc.poll() is not None:
            raise SitlError(f"plant exited (code {plant.proc.returncode}):\n{plant.tail()}") from exc
        raise SitlError(f"px4_{h.instance - run.first_instance + 1}: {exc}") from exc


def _px4_tail(log: Path, n: int = 12) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _exited(run: Px4Run) -> list[str]:
    """The processes that have ended, the root causes first (a PX4 instance, then the plant, then the
    controllers: a dead PX4 makes its vehicle fall and the plant fault), each with its last log lines."""
    out = []
    for i, (proc, inst, log) in enumerate(run.px4):
        if proc.poll() is not None:
            out.append(f"{run.label}_{i + 1} ({run.kind} instance {inst}) exited (code {proc.returncode}); "
                       "its last log lines:\n"
                       f"{_px4_tail(log)}")  # fmt: skip
    for name in ("plant", "offboard1", "offboard2"):
        c = next((c for c in run.children if c.name == name), None)
        if c is not None and c.proc.poll() is not None:
            out.append(f"{c.name} exited (code {c.proc.returncode}); its last log lines:\n{c.tail()}")
    return out


def _watch(run: Px4Run, wall_bound_s: float) -> None:
    """Until vehicle 1's controller finishes: any other process that ends first is a failure, named."""
    v1 = run.child("offboard1")
    deadline = time.monotonic() + wall_bound_s
    while v1.proc.poll() is None:
        early = [e for e in _exited(run) if not e.startswith("offboard1 ")]
        if early:
            first, *rest = early
            also = "".join(f"\n-- then: {e}" for e in rest)
            raise SitlError(f"{first}{also}")
        if time.monotonic() > deadline:
            raise SitlError(f"offboard1 did not finish the mission in {wall_bound_s:.0f} s:\n{v1.tail()}")
        time.sleep(0.05)
    v1.returncode = v1.proc.returncode
    if v1.returncode != 0:
        raise SitlError(f"offboard1 failed (exit code {v1.returncode}); its last log lines:\n{v1.tail()}")


def _mission_flown(out: Path, px4_only: bool) -> None:
    """A mission that ended early (a controller handed back: telemetry, peer, frame, a failsafe) is a failed
    run, whatever the exit codes: SitlError with each vehicle's reason and how far the host lagged."""
    reasons = []
    for i in (1, 2):
        try:
            reasons.append(json.loads((out / f"offboard{i}_stats.json").read_text())["handed_back_because"])
        except (OSError, ValueError, KeyError):
            reasons.append("no stats")
        if px4_only:
            break  # one process flies both
    if reasons[0] == MISSION_COMPLETE:
        return
    try:
        lag = json.loads((out / "plant_stats.json").read_text()).get("max_behind_wall_s")
    except (OSError, ValueError):
        lag = None
    why = "; ".join(f"vehicle {i + 1}: {r}" for i, r in enumerate(reasons))
    host = "" if lag is None else f" (the plant fell up to {lag:.2f} s behind the wall clock)"
    raise SitlError(f"the mission was not flown to its end: {why}{host}; the records are in {out}")


def _stop(run: Px4Run) -> None:
    """Controllers (Ctrl-C: their clean exit), the plant (Ctrl-C: rows and stats), then the autopilots (process
    groups). The plant goes before the autopilots: once they are gone it ends by itself (both links lost) and
    writes its records, and a Ctrl-C arriving while it writes them would lose them."""
    for c in run.children:
        if c.name.startswith("offboard"):
            interrupt(c, 15.0)
    for c in run.children:
        if c.name == "plant":
            interrupt(c, 10.0)
    for proc, inst, _log in run.px4:
        run.stop_autopilot(proc, inst)
    stop_all(run.children)
    _collect_ulogs(run)


def _collect_ulogs(run: Px4Run) -> None:
    """Each PX4's ULogs (rootfs log/<date>/*.ulg) copied to ``vehicle<N>_<k>.ulg`` in the run folder."""
    for i in (0, 1):
        logs = sorted((run.out_dir / f"px4_{i + 1}").glob("log/*/*.ulg"))
        for j, src in enumerate(logs):
            shutil.copyfile(src, run.out_dir / f"vehicle{i + 1}_{j}.ulg")
