"""``ycable sitl SCENARIO --ardupilot DIR``: real ArduCopter SITL flying the Y-cable plant, ``ycable offboard`` on top.

The plant is ArduPilot's JSON physics (``ycable plant --ardupilot-sim K K+1``, sim_plant/ardupilot_server.py);
ArduCopter instances K and K + 1 (``--model JSON``, system ids K + 1 and K + 2), each in ``ardupilot_N/`` of the
run folder with ArduPilot's SITL copter defaults and our airframe (:mod:`ground.ardupilot_airframe`, read back
and compared before anything flies), ``--home`` the ground below its start point. The hook vehicle's gripper is
closed on the payload (MAV_CMD_DO_GRIPPER grab: ArduPilot boots its gripper servo at neutral, and the plant
opens the hook only on a grab followed by a release).

* Cooperative (the default): both EKFs navigate on SITL's simulated motion capture of the plant's truth
  (``--serial5=sim:vicon:``), shifted into vehicle 1's home frame, with vehicle 1's home as every EKF origin
  (:mod:`ycable.launcher.ardupilot_reference`): one shared frame, ``[frame] source = "mocap"``. Then one
  ``ycable offboard --autopilot ardupilot --takeoff`` per vehicle: GUIDED take-off from the launch stand,
  GUIDED_NOGPS for the formation, BRAKE at the end.
* ``ardupilot_only``: the vehicles navigate on their simulated GPS and ``ycable px4-position --autopilot
  ardupilot`` flies each reference with ArduCopter's own position control in GUIDED (the baseline).

The run folder is the ``--px4`` one's, with ArduPilot's dataflash logs (``vehicle<N>_<k>.BIN``) instead of ULogs.
"""

from __future__ import annotations

import json
import shutil
import socket
import time
from pathlib import Path

import numpy as np

from ground.ardupilot_airframe import ardupilot_airframe_params
from ground.ardupilot_sim_config import load_ardupilot_sim
from ground.config_file import CONFIG_DIR
from ground.geodesy import geodetic_from_ned
from ground.offboard_config import load_offboard
from ground.px4_sim_config import load_px4_sim
from ground.runconfig import load_run_configs
from ground.signing_key import load_key
from ycable.launcher import ardupilot_process as apx
from ycable.launcher.ardupilot_reference import VICON_ARGS, frame_params, set_origins
from ycable.launcher.children import STOP_GRACE_S, SitlError, free_ports, offboard_argv, port_free, spawn, ycable_argv
from ycable.launcher.offboard_result import offboard_result
from ycable.launcher.sitl_px4 import (
    START_MARGIN_S,
    Px4Run,
    _mission_flown,
    _stop,
    _watch,
    check_params,
    offboard_config_for,
)  # fmt: skip
from ycable.outputs.result import RunResult

READY_TIMEOUT_S = 120.0
FRAME_TOLERANCE_M = 0.05  # an EKF on the plant's motion capture, at rest on its stand, against the plant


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
    ardupilot_only: bool = False,
) -> RunResult:
    """Fly one scenario on two real ArduCopter instances inside the plant (module docstring); its RunResult."""
    binary = apx.arducopter_binary(root)
    cfgs = load_run_configs(scenario, config_dir, duration_s)
    cdir = config_dir or CONFIG_DIR
    sim = load_ardupilot_sim(cdir / "ardupilot_sim.toml")
    params = ardupilot_airframe_params(cfgs.vehicle, sim, load_offboard(cdir / "offboard.toml"))
    home = load_px4_sim(cdir / "px4_sim.toml").home  # the plant frame's geodetic origin
    k = free_first_instance(sim.base_port) if first_instance is None else first_instance
    out_dir.mkdir(parents=True, exist_ok=True)
    parm = apx.write_parm(out_dir / "ycable_airframe.parm", params)
    zenoh = free_ports(2, cfgs.sitl.hil_host)
    ports = cfgs.sitl.all_ports()
    ports[2:4] = zenoh  # the controllers' Zenoh link on free ports; nothing else of sitl.toml is used here
    common = ["--out", str(out_dir), "--speed", repr(speed), "--ports", ",".join(map(str, ports))]
    if config_dir is not None:
        common += ["--config-dir", str(config_dir)]
    run = Px4Run(out_dir, cfgs.sitl, k, label="ardupilot", kind="ArduCopter", stop_autopilot=_stop_arducopter)
    wall0 = time.perf_counter()
    meta: dict[str, object] = {"binary": str(binary), "instances": [k, k + 1], "sysids": [k + 1, k + 2],
                               "params": params, "ardupilot_only": ardupilot_only,
                               "frame": "gps" if ardupilot_only else "mocap"}  # fmt: skip
    try:
        argv = ycable_argv("plant", scenario, "--ardupilot-sim", str(k), str(k + 1), *common)
        run.children.append(spawn("plant", argv, out_dir))
        deadline = time.monotonic() + 60.0
        while any(port_free(sim.port(k + i), socket.SOCK_DGRAM) for i in (0, 1)):
            if run.child("plant").proc.poll() is not None or time.monotonic() > deadline:
                raise SitlError(f"plant did not start:\n{run.child('plant').tail()}")
            time.sleep(0.1)
        starts = (cfgs.scenario.pos1_ned_m, cfgs.scenario.pos2_ned_m)
        grounds = [geodetic_from_ned(starts[i][0], starts[i][1], 0.0, *home) for i in (0, 1)]
        for i in (0, 1):
            folder = out_dir / f"ardupilot_{i + 1}"
            parms, extra = [parm], ()
            if not ardupilot_only:  # one shared frame: the plant's motion capture in vehicle 1's home frame
                frame = frame_params("mocap", grounds[i], grounds[0])
                parms.append(apx.write_parm(out_dir / f"frame_{i + 1}.parm", frame))
                extra = VICON_ARGS
            proc = apx.start_arducopter(binary, k + i, folder, grounds[i], parms, k + i + 1, extra_args=extra)
            run.px4.append((proc, k + i, folder / "arducopter.log"))
        expect = None if ardupilot_only else [np.asarray(starts[i]) - (starts[0][0], starts[0][1], 0.0) for i in (0, 1)]
        ocfg_src = load_offboard(cdir / "offboard.toml")
        key = load_key(ocfg_src.autopilot_key_file) if ocfg_src.autopilot_key_file else None
        meta["ready_wall_s"] = _boot(run, params, grounds[0], expect, cfgs.sitl.release_hook_vehicle, key)
        meta["signing"] = key is not None
        urls = [f"tcp:127.0.0.1:{apx.SERIAL0_BASE + 10 * (k + i)}" for i in (0, 1)]
        if ardupilot_only:
            argv = ycable_argv("px4-position", "--autopilot", "ardupilot", "--scenario", scenario, "--out",
                               str(out_dir), "--vehicle", urls[0], "--vehicle", urls[1], "--sysid", str(k + 1),
                               "--sysid", str(k + 2))  # fmt: skip
            if duration_s is not None:
                argv += ["--duration", repr(duration_s)]
            run.children.append(spawn("offboard1", argv, out_dir))
        else:
            ocfg = offboard_config_for(out_dir, "mocap", cdir / "offboard.toml")
            for i in (0, 1):
                argv = offboard_argv(i, ["--scenario", scenario, "--vehicle", urls[i], "--sysid", str(k + i + 1),
                                         "--autopilot", "ardupilot", "--takeoff", "--offboard-config", str(ocfg),
                                         *common], duration_s)  # fmt: skip
                run.children.append(spawn(f"offboard{i + 1}", argv, out_dir))
        _watch(run, (cfgs.scenario.duration_s + START_MARGIN_S) / speed + STOP_GRACE_S)
    except BaseException:
        _stop(run)
        raise
    _stop(run)
    for i in (0, 1):  # ArduPilot's dataflash logs
        for j, src in enumerate(sorted((out_dir / f"ardupilot_{i + 1}").glob("logs/*.BIN"))):
            shutil.copyfile(src, out_dir / f"vehicle{i + 1}_{j}.BIN")
    meta["wall_s"] = time.perf_counter() - wall0
    (out_dir / "ardupilot_run.json").write_text(json.dumps(meta, indent=2, default=str))
    _mission_flown(out_dir, ardupilot_only)
    harness = "sitl-ardupilot-only" if ardupilot_only else "sitl-ardupilot"
    result = offboard_result(out_dir, cfgs, float(meta["wall_s"]), harness=harness, ude=not ardupilot_only)
    result.summary["ardupilot"] = {k: meta[k] for k in ("instances", "sysids", "ardupilot_only", "frame",
                                                        "ready_wall_s")}  # fmt: skip
    result.summary["dataflash_logs"] = sorted(p.name for p in out_dir.glob("*.BIN"))
    return result


def _boot(run: Px4Run, params: dict[str, float], origin: tuple[float, ...], expect: list[np.ndarray] | None,
          hook_vehicle: int, key: bytes | None = None) -> list[float]:  # fmt: skip
    """Both instances ready, our airframe read back, the hook vehicle's gripper closed on the payload; returns
    each one's seconds to ready. In the shared frame (``expect``: each vehicle's start in it) the EKF origins are
    set first, all at once, and each EKF's position on its stand is checked against where the plant put it.
    ``key``: the signing key the controllers' autopilot links use, stored in each ArduCopter (SETUP_SIGNING)."""
    k = run.first_instance
    conns, ready = [], []
    try:
        for i in (0, 1):
            conns.append(apx.connect(k + i))
        if expect is not None:
            set_origins(conns, [k + 1, k + 2], [run.px4[i][0] for i in (0, 1)], (origin[0], origin[1], origin[2]))
        for i in (0, 1):
            ready.append(round(apx.wait_ready(conns[i], k + i + 1, run.px4[i][0], READY_TIMEOUT_S), 2))
        for i in (0, 1):
            bad = check_params(_ApParams(conns[i], k + i + 1), params)  # type: ignore[arg-type]
            if bad:
                raise SitlError(f"ardupilot_{i + 1}: our airframe's parameters did not take: " + "; ".join(bad))
            if expect is not None:
                _check_frame(conns[i], k + i + 1, expect[i])
        apx.close_gripper(conns[hook_vehicle - 1], k + hook_vehicle)
        if key is not None:
            for i in (0, 1):
                apx.setup_signing(conns[i], k + i + 1, key)
    except (RuntimeError, TimeoutError) as exc:
        raise SitlError(f"ArduCopter not ready: {exc}") from exc
    finally:
        for c in conns:
            c.close()  # SERIAL0 takes one client: the controller's
    return ready


def _check_frame(conn: object, sysid: int, expect_ned_m: np.ndarray, tolerance_m: float = FRAME_TOLERANCE_M) -> None:
    """The EKF's position on its stand (LOCAL_POSITION_NED) where the plant put it in the shared frame."""
    got = apx.local_position(conn, sysid)
    err = float(np.linalg.norm(np.asarray(got) - expect_ned_m))
    if err > tolerance_m:
        raise SitlError(f"ArduCopter system {sysid}: its EKF puts it at {np.round(got, 3).tolist()} m, the plant at "
                        f"{np.round(expect_ned_m, 3).tolist()} m ({err:.3f} m off): not one shared frame")  # fmt: skip
