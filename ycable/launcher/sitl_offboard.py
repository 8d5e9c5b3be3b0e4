"""``ycable sitl SCENARIO --offboard``: the plant in vehicle mode and one ``ycable offboard`` per vehicle.

``autopilot="ardupilot"`` makes the simulated vehicles ArduCopters (GUIDED_NOGPS, LOITER, the
thrust meaning of offboard.toml [ardupilot]) and the controllers talk ArduPilot to them.

The drop-in path of a real PX4 pair, simulated: each quadrotor is a PX4-like MAVLink vehicle on its
offboard port (:mod:`sim_plant.vehicle_mode`), each controller a separate ``ycable offboard``
process that arms it, streams setpoints, switches it to OFFBOARD and flies the formation with the
peer over Zenoh. Vehicle 1 hands back to hold when the mission has been flown and exits; vehicle 2
then holds too (its peer handed back) and is stopped with Ctrl-C (SIGINT, its clean exit), then
the plant. Wall-clock paced (``speed`` times real time), so not bit-for-bit repeatable.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from ground.runconfig import load_run_configs
from ycable.launcher.children import (
    FAIL_GRACE_S,
    STOP_GRACE_S,
    SitlError,
    free_ports,
    interrupt,
    offboard_argv,
    retry_on_port_clash,
    spawn,
    stop_all,
    ycable_argv,
)
from ycable.launcher.offboard_result import offboard_result
from ycable.launcher.sitl import SitlRun
from ycable.outputs.result import RunResult

START_MARGIN_S = 30.0  # arming, the 1.5 s pre-offboard stream, the switch: generous bound, in simulated s
PLANT_MARGIN_S = 60.0  # the plant's own bound on the run (it is normally stopped long before)


def run_sitl_offboard(
    scenario: str,
    out_dir: Path,
    *,
    duration_s: float | None = None,
    config_dir: Path | None = None,
    speed: float = 1.0,
    free: bool = True,
    com_of_loss_t_s: float = 1.0,
    autopilot: str = "px4",
    on_started: Callable[[SitlRun], None] | None = None,
) -> RunResult:
    """Run one scenario through the offboard path and return its RunResult (mission time)."""
    cfgs = load_run_configs(scenario, config_dir, duration_s)

    def once() -> RunResult:
        """One launch (on fresh ports when ``free``)."""
        sitl = (
            cfgs.sitl.with_all_ports(free_ports(len(cfgs.sitl.all_ports()), cfgs.sitl.hil_host)) if free else cfgs.sitl
        )
        out_dir.mkdir(parents=True, exist_ok=True)
        ports = ",".join(str(p) for p in sitl.all_ports())
        mission_s = cfgs.scenario.duration_s
        common = ["--out", str(out_dir), "--ports", ports, "--speed", repr(speed), "--autopilot", autopilot]
        if config_dir is not None:
            common += ["--config-dir", str(config_dir)]
        plant_argv = [*ycable_argv("plant", scenario, "--vehicle-mode", *common),
                      "--duration", repr(mission_s + START_MARGIN_S + PLANT_MARGIN_S),
                      "--com-of-loss-t", repr(com_of_loss_t_s)]  # fmt: skip
        run = SitlRun(out_dir, sitl)
        wall0 = time.perf_counter()
        try:
            run.children.append(spawn("plant", plant_argv, out_dir))
            for i in (0, 1):
                argv = offboard_argv(i, ["--vehicle", f"udpin:{sitl.hil_host}:{sitl.api_remote_ports[i]}", "--arm",
                                         "--gcs", f"udpout:{sitl.hil_host}:{sitl.gcs_port}", "--scenario", scenario,
                                         *common], duration_s)  # fmt: skip
                run.children.append(spawn(f"offboard{i + 1}", argv, out_dir))
            if on_started is not None:
                on_started(run)
            _watch(run, (mission_s + START_MARGIN_S) / speed + STOP_GRACE_S)
        except BaseException:
            stop_all(run.children)
            raise
        stop_all(run.children)
        return offboard_result(out_dir, cfgs, time.perf_counter() - wall0)

    return retry_on_port_clash(once) if free else once()


def _watch(run: SitlRun, mission_wall_s: float) -> None:
    """Wait for vehicle 1 to fly its mission and exit, then stop vehicle 2 and the plant cleanly."""
    plant, v1, v2 = (run.child(n) for n in ("plant", "offboard1", "offboard2"))
    deadline = time.monotonic() + mission_wall_s
    while v1.proc.poll() is None:
        for c in (plant, v2):
            if c.proc.poll() is not None:
                time.sleep(FAIL_GRACE_S)
                stop_all(run.children)
                raise SitlError(f"{c.name} exited early (code {c.proc.returncode}); its last stderr lines:\n{c.tail()}")
        if time.monotonic() > deadline:
            stop_all(run.children)
            raise SitlError(f"offboard1 did not finish the mission in {mission_wall_s:.0f} s:\n{v1.tail()}")
        time.sleep(0.05)
    v1.returncode = v1.proc.returncode
    interrupt(v2, 15.0)
    interrupt(plant, 10.0)
    for c in (v1, v2, plant):
        if c.returncode != 0:
            raise SitlError(f"{c.name} failed (exit code {c.returncode}); its last stderr lines:\n{c.tail()}")
