"""``ycable sitl SCENARIO --ardupilot DIR --ardupilot-only``: real ArduCopter SITL flying the Y-cable plant.

The plant is ArduPilot's JSON physics (``ycable plant --ardupilot-sim K K+1``, sim_plant/ardupilot_server.py);
ArduCopter instances K and K + 1 (``--model JSON``, system ids K + 1 and K + 2), each in ``ardupilot_N/`` of the
run folder with ArduPilot's SITL copter defaults and our airframe (:mod:`ground.ardupilot_airframe`, read back
and compared before anything flies), ``--home`` the ground below its start point; then ``ycable px4-position
--autopilot ardupilot``: ArduCopter's own position control in GUIDED (the baseline). The run folder is the
``--px4`` one's, with ArduPilot's dataflash logs (``vehicle<N>_<k>.BIN``) instead of ULogs.

Not yet: ``ycable offboard`` on top (the cooperative controller on ArduCopter needs the offboard path's
ArduCopter work of issue 15: frames, take-off, disarm hand-over, a hold without a pilot).
"""

from __future__ import annotations

import json
import shutil
import socket
import time
from pathlib import Path

from ground.ardupilot_airframe import ardupilot_airframe_params
from ground.ardupilot_sim_config import load_ardupilot_sim
from ground.config_file import CONFIG_DIR
from ground.geodesy import geodetic_from_ned
from ground.offboard_config import load_offboard
from ground.px4_sim_config import load_px4_sim
from ground.runconfig import load_run_configs
from ycable.launcher import ardupilot_process as apx
from ycable.launcher.children import STOP_GRACE_S, SitlError, port_free, spawn, ycable_argv
from ycable.launcher.offboard_result import offboard_result
from ycable.launcher.sitl_px4 import START_MARGIN_S, Px4Run, _mission_flown, _stop, _watch, check_params
from ycable.outputs.result import RunResult

READY_TIMEOUT_S = 120.0


def _stop_arducopter(proc: object, instance: int) -> None:
    apx.stop_arducopter(proc)  # type: ignore[arg-type]


def free_first_instance(base_port: int, start: int = 0) -> int:
    """The lowest K >= start whose two instances' MAVLink (TCP 5760 + 10 N) and physics ports are free."""
    for k in range(start, start + 20):
        ok = all(port_free(apx.SERIAL0_BASE + 10 * (k + i)) and port_free(base_port + 10 * (k + i), socket.SOCK_DGRAM)
                 for i in (0, 1))  # fmt: skip
        if ok:
            return k
    raise SitlError(f"no two free ArduPilot instances between {start} and {start + 20}")


class _ApParams:
    """check_params's view of an ArduCopter link (C-cast PARAM_VALUE)."""

    def __init__(self, conn: object, sysid: int) -> None:
        self.conn, self.sysid = conn, sysid

    def read_param(self, name: str) -> float:
        return apx.read_param(self.conn, self.sysid, name)


def run_sitl_ardupilot(
    scenario: str,
    out_dir: Path,
    root: Path,
    *,
    duration_s: float | None = None,
    config_dir: Path | None = None,
    first_instance: int | None = None,
    speed: float = 1.0,
) -> RunResult:
    """Fly one scenario on two real ArduCopter instances inside the plant (the baseline); its RunResult."""
    binary = apx.arducopter_binary(root)
    cfgs = load_run_configs(scenario, config_dir, duration_s)
    cdir = config_dir or CONFIG_DIR
    sim = load_ardupilot_sim(cdir / "ardupilot_sim.toml")
    params = ardupilot_airframe_params(cfgs.vehicle, sim, load_offboard(cdir / "offboard.toml"))
    home = load_px4_sim(cdir / "px4_sim.toml").home  # the plant frame's geodetic origin
    k = free_first_instance(sim.base_port) if first_instance is None else first_instance
    out_dir.mkdir(parents=True, exist_ok=True)
    parm = apx.write_parm(out_dir / "ycable_airframe.parm", params)
    common = ["--out", str(out_dir), "--speed", repr(speed)]
    if config_dir is not None:
        common += ["--config-dir", str(config_dir)]
    run = Px4Run(out_dir, cfgs.sitl, k, label="ardupilot", kind="ArduCopter", stop_autopilot=_stop_arducopter)
    wall0 = time.perf_counter()
    meta: dict[str, object] = {"binary": str(binary), "instances": [k, k + 1], "sysids": [k + 1, k + 2],
                               "params": params}  # fmt: skip
    try:
        argv = ycable_argv("plant", scenario, "--ardupilot-sim", str(k), str(k + 1), *common)
        run.children.append(spawn("plant", argv, out_dir))
        deadline = time.monotonic() + 60.0
        while any(port_free(sim.port(k + i), socket.SOCK_DGRAM) for i in (0, 1)):
            if run.child("plant").proc.poll() is not None or time.monotonic() > deadline:
                raise SitlError(f"plant did not start:\n{run.child('plant').tail()}")
            time.sleep(0.1)
        starts = (cfgs.scenario.pos1_ned_m, cfgs.scenario.pos2_ned_m)
        for i in (0, 1):
            folder = out_dir / f"ardupilot_{i + 1}"
            ground = geodetic_from_ned(starts[i][0], starts[i][1], 0.0, *home)
            proc = apx.start_arducopter(binary, k + i, folder, ground, [parm], k + i + 1)
            run.px4.append((proc, k + i, folder / "arducopter.log"))
        conns = []
        try:
            for i in (0, 1):
                conns.append(apx.connect(k + i))
                apx.wait_ready(conns[i], k + i + 1, run.px4[i][0], READY_TIMEOUT_S)
            for i in (0, 1):
                bad = check_params(_ApParams(conns[i], k + i + 1), params)  # type: ignore[arg-type]
                if bad:
                    raise SitlError(f"ardupilot_{i + 1}: our airframe's parameters did not take: " + "; ".join(bad))
        except (RuntimeError, TimeoutError) as exc:
            raise SitlError(f"ArduCopter not ready: {exc}") from exc
        finally:
            for c in conns:
                c.close()  # SERIAL0 takes one client: the controller's
        urls = [f"tcp:127.0.0.1:{apx.SERIAL0_BASE + 10 * (k + i)}" for i in (0, 1)]
        argv = ycable_argv("px4-position", "--autopilot", "ardupilot", "--scenario", scenario, "--out", str(out_dir),
                           "--vehicle", urls[0], "--vehicle", urls[1], "--sysid", str(k + 1),
                           "--sysid", str(k + 2))  # fmt: skip
        if duration_s is not None:
            argv += ["--duration", repr(duration_s)]
        run.children.append(spawn("offboard1", argv, out_dir))
        _watch(run, (cfgs.scenario.duration_s + START_MARGIN_S) / speed + STOP_GRACE_S)
    except BaseException:
        _stop(run)
        raise
    _stop(run)
    for i in (0, 1):  # ArduPilot's dataflash logs
        for j, src in enumerate(sorted((out_dir / f"ardupilot_{i + 1}" / "logs").glob("*.BIN"))):
            shutil.copyfile(src, out_dir / f"vehicle{i + 1}_{j}.BIN")
    meta["wall_s"] = time.perf_counter() - wall0
    (out_dir / "ardupilot_run.json").write_text(json.dumps(meta, indent=2, default=str))
    _mission_flown(out_dir, True)
    result = offboard_result(out_dir, cfgs, float(meta["wall_s"]), harness="sitl-ardupilot-only", ude=False)
    result.summary["dataflash_logs"] = sorted(p.name for p in out_dir.glob("*.BIN"))
    return result
