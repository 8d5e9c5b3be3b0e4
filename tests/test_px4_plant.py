"""Real PX4 v1.16 SITL inside the Y-cable plant (``ycable sitl SCENARIO --px4``): flights and failures.

Skipped, with the reason, where no PX4 build is found (``YCABLE_PX4_DIR``: tests/px4_sitl.py). Each test
starts the plant, two PX4 instances (``none_iris`` with our airframe), and the controllers, all paced to
the wall clock, so each takes about a minute; wall-clock bounds are the launcher's own (generous: boot,
EKF2, take-off on a loaded 2-core host).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from px4_sitl import SKIP_REASON, px4_dir

from ycable.launcher.children import SitlError, port_free
from ycable.launcher.px4_process import instance_running
from ycable.launcher.sitl_px4 import Px4Run, run_sitl_px4

pytestmark = [pytest.mark.processes, pytest.mark.skipif(px4_dir() is None, reason=SKIP_REASON)]
FIRST = 8  # PX4 instances 8 and 9: away from the default 0/1 and the benches' 4/5
SKIP_S = 10.0  # the "after the first 10 s"
NAV_STATE_OFFBOARD = 14


def _nothing_left(run: Px4Run) -> None:
    """Every process stopped, PX4's locks released, the simulator and offboard ports free."""
    for c in run.children:
        assert c.proc.poll() is not None, f"{c.name} still running"
    for proc, inst, _ in run.px4:
        assert proc.poll() is not None, f"PX4 instance {inst} still running"
        with pytest.raises(ProcessLookupError):
            os.killpg(proc.pid, 0)  # its whole process group is gone
        assert not instance_running(inst)
    for port in run.sitl.hil_ports:
        assert port_free(port)
    for port in run.sitl.api_remote_ports:
        assert port_free(port, socket.SOCK_DGRAM)


def test_two_px4_fly_the_formation_in_the_plant_and_leave_their_ulogs(tmp_path: Path) -> None:
    """25 s of scenario 1: both PX4 boot on our airframe (checked against PARAM_VALUE by the launcher), pass
    their checks, arm, take off and fly in OFFBOARD; after the first 10 s the formation-size error against the
    plant's truth stays within 5 cm (the issue's bound); both ULogs parse and show OFFBOARD."""
    pyulog = pytest.importorskip("pyulog")
    handles: list[Px4Run] = []
    result = run_sitl_px4("scenario1", tmp_path, px4_dir(), duration_s=25.0, first_instance=FIRST,
                          on_started=handles.append)  # fmt: skip
    _nothing_left(handles[0])
    t = result.col("t_s")
    err = np.abs(result.col("L_m") - result.col("L_d_m"))[t >= SKIP_S]
    assert t[-1] >= 24.0 and np.isfinite(err).all() and err.size > 1000
    assert err.max() <= 0.05, f"formation error {err.max():.3f} m after {SKIP_S} s"
    meta = json.loads((tmp_path / "px4_run.json").read_text())
    assert meta["sysids"] == [FIRST + 1, FIRST + 2]
    assert len(result.summary["ulogs"]) == 2
    for name in result.summary["ulogs"]:
        ulog = pyulog.ULog(str(tmp_path / name), ["vehicle_status"])
        nav = ulog.get_dataset("vehicle_status").data["nav_state"]
        assert (nav == NAV_STATE_OFFBOARD).any()
    for s in result.summary["px4_ulogs"]:  # type: ignore[union-attr]
        states = [n for _, n in s["nav_states"]]
        assert states[-2:] == ["OFFBOARD", "AUTO.LOITER"] and not s["failsafe_ever"]  # flown, then handed back
        assert s["estimate_error_m"]["max"] < 0.05  # EKF2 on the plant's motion capture, against the plant's truth
        assert abs(s["hover_thrust_estimate"]["offboard_end"] - 0.41) < 0.03  # MPC_THR_HOVER: half the payload


def test_the_px4_only_baseline_flies_the_references_with_px4s_own_position_control(tmp_path: Path) -> None:
    """--px4-only: no cooperative controller (the run says so: UDE off, harness sitl-px4-only); both vehicles
    fly OFFBOARD position setpoints; the result is built from the plant's truth like the cooperative run's."""
    handles: list[Px4Run] = []
    result = run_sitl_px4("scenario1", tmp_path, px4_dir(), px4_only=True, duration_s=20.0, first_instance=FIRST,
                          on_started=handles.append)  # fmt: skip
    _nothing_left(handles[0])
    assert result.summary["harness"] == "sitl-px4-only" and result.summary["ude"] is False
    t = result.col("t_s")
    assert t[-1] >= 19.0 and np.isfinite(result.col("L_m")).all()
    for s in result.summary["px4_ulogs"]:  # type: ignore[union-attr]
        assert "OFFBOARD" in [n for _, n in s["nav_states"]]


@pytest.mark.parametrize("victim", ["px4_2", "offboard2", "plant"])
def test_a_process_that_dies_is_named_and_nothing_is_left(tmp_path: Path, victim: str) -> None:
    """Killed (SIGKILL) 3 s into the mission: the launcher raises naming that process first, and stops every
    other process; no PX4 lock, no port is left behind."""
    handles: list[Px4Run] = []
    done = threading.Event()  # the run is over: the killer must not fire into a later test's processes

    def killer(run: Px4Run) -> None:
        handles.append(run)

        def go() -> None:
            log = run.out_dir / "offboard1.stderr.log"
            deadline = time.monotonic() + 180.0
            while time.monotonic() < deadline and "mission clock started" not in log.read_text(errors="replace"):
                if done.wait(0.2):
                    return
            if done.wait(3.0):
                return
            if victim == "px4_2":
                os.killpg(run.px4[1][0].pid, signal.SIGKILL)
            else:
                run.child(victim).proc.kill()

        threading.Thread(target=go, daemon=True).start()

    try:
        with pytest.raises(SitlError) as err:
            run_sitl_px4("scenario1", tmp_path, px4_dir(), duration_s=40.0, first_instance=FIRST, on_started=killer)
    finally:
        done.set()
    assert str(err.value).startswith(f"{victim} "), str(err.value)[:300]
    _nothing_left(handles[0])
