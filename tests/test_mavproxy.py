"""MAVProxy, the ground station of ArduPilot's SITL, against a running SITL: both vehicles on one UDP link.

MAVProxy runs as its own process, non-interactively, listening on the SITL's GCS port (both flight stacks
send there, each from its own port; pymavlink's ``udpin`` answers every peer it has heard). What it saw is
read from the files it writes under ``--state-basedir``: ``mav.tlog`` (every message on the link) and one
``.parm`` file per vehicle, written by its param module when it holds that vehicle's whole list
(``mav.parm`` for system 1, ``mav_2_1.parm`` for system 2).

Parameter download. MAVProxy's param module stores the PARAM_VALUEs of every system, but by itself
fetches only its target vehicle (the first whose HEARTBEAT it sees). Fetching the other one by
``vehicle 2`` + ``param fetch`` has no right moment when non-interactive: ``--cmd`` runs before any
HEARTBEAT, and pymavlink sends at most one PARAM_REQUEST_LIST per link every 2 s, so ``alllinks param
fetch`` reaches only the first vehicle each time. So MAVProxy's ``message`` module broadcasts
PARAM_REQUEST_LIST (target system 0, all systems) once a second, and each flight stack answers it.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from ground.config import load_gains
from mavlink_bridge.params import FORM_L, ParamTable
from ycable.launcher.children import stop_group
from ycable.launcher.sitl import SitlRun, run_sitl

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"  # installed by the Makefile (pip --no-deps MAVProxy)
DURATION_S = 40.0  # simulated; at SPEED that is 10 s of wall time, MAVProxy needs a few after the first HEARTBEAT
SPEED = 4.0
STOP_GRACE_S = 5.0  # SIGTERM -> SIGKILL
PARM_FILES = {1: "mav.parm", 2: "mav_2_1.parm"}  # MAVProxy's names for (system, component) (1, 1) and (2, 1)
MAVPROXY_CMDS = "; ".join(
    (
        "module load param",
        "module load cmdlong",
        "module load message",
        "module load misc",  # for repeat
        "set param_ftp 0",  # the stacks have no MAVLink FTP; without the ftp module the first fetch is lost
        "set flushlogs 1",  # the tlog on disk is complete even if MAVProxy has to be killed
        "repeat add 1 message PARAM_REQUEST_LIST 0 0",
    )
)

pytestmark = pytest.mark.processes  # SITL and MAVProxy as real processes


def start_mavproxy(port: int, work: Path, first_cmds: str = "") -> subprocess.Popen[bytes]:
    """MAVProxy on udpin:127.0.0.1:port in its own session; stdout and stderr go to work/mavproxy.out.
    ``first_cmds`` run before the usual set-up (e.g. the signing module and its key)."""
    assert MAVPROXY.is_file(), f"{MAVPROXY} missing: MAVProxy is installed by `make` (see the Makefile)"
    argv = [
        sys.executable,
        str(MAVPROXY),
        f"--master=udpin:127.0.0.1:{port}",
        "--non-interactive",
        f"--state-basedir={work / 'state'}",
        "--default-modules=",
        f"--cmd={first_cmds}{MAVPROXY_CMDS}",
    ]
    # HOME: no ~/.mavinit.scr or ~/.mavproxy of the user's; unbuffered: the test reads its output while it runs
    env = {**os.environ, "HOME": str(work), "PYTHONUNBUFFERED": "1"}
    with (work / "mavproxy.out").open("wb") as out:
        return subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=work,
            env=env,
            start_new_session=True,
        )


def stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (MAVProxy shuts down cleanly), then SIGKILL; to its process group, so nothing is left behind."""
    stop_group(proc, STOP_GRACE_S)


def saved_parm_files(work: Path) -> set[str]:
    """The .parm files MAVProxy says it has written (its "Saved N parameters to PATH" lines)."""
    text = (work / "mavproxy.out").read_text(errors="replace")
    return {Path(p).name for p in re.findall(r"^Saved \d+ parameters to (\S+)$", text, re.MULTILINE)}


def read_parm(path: Path) -> dict[str, float]:
    """A MAVProxy .parm file: one "NAME VALUE" per line."""
    params = {}
    for line in path.read_text().splitlines():
        if line.strip():
            name, value = line.split()
            params[name] = float(value)
    return params


def heartbeats(tlog: Path) -> dict[int, mavlink.MAVLink_heartbeat_message]:
    """The last HEARTBEAT of each system in a tlog, MAVProxy's own (system 255) excluded."""
    log = mavutil.mavlink_connection(str(tlog))
    beats = {}
    while (m := log.recv_match(type="HEARTBEAT")) is not None:
        if m.type != mavlink.MAV_TYPE_GCS:
            beats[m.get_srcSystem()] = m
    log.close()
    return beats


def test_mavproxy_sees_both_vehicles_and_loads_their_parameters(tmp_path: Path) -> None:
    """MAVProxy on the SITL's GCS port sees the HEARTBEATs of systems 1 and 2 and saves both full parameter lists."""
    work = tmp_path / "mavproxy"
    work.mkdir()
    procs: list[subprocess.Popen[bytes]] = []

    def watch(proc: subprocess.Popen[bytes]) -> None:
        """Stop MAVProxy once both lists are saved: it no longer competes with the SITL for the CPUs."""
        deadline = time.monotonic() + DURATION_S / SPEED + 30.0
        while proc.poll() is None and time.monotonic() < deadline:
            if saved_parm_files(work) >= set(PARM_FILES.values()):
                break
            time.sleep(0.1)
        stop(proc)

    def on_started(run: SitlRun) -> None:
        procs.append(start_mavproxy(run.sitl.gcs_port, work))
        watcher = threading.Thread(target=watch, args=(procs[0],), daemon=True)
        threads.append(watcher)
        watcher.start()

    threads: list[threading.Thread] = []
    t0 = time.monotonic()
    try:
        run_sitl(
            "scenario4", tmp_path / "run", duration_s=DURATION_S, realtime=True, speed=SPEED, on_started=on_started
        )
        for t in threads:
            t.join(STOP_GRACE_S)
    finally:
        for p in procs:
            stop(p)
    wall_s = time.monotonic() - t0
    out = (work / "mavproxy.out").read_text(errors="replace")
    assert procs and procs[0].returncode is not None, "MAVProxy still running"
    for sysid in (1, 2):
        assert f"Detected vehicle {sysid}:1 on link 0" in out, out[-2000:]

    beats = heartbeats(work / "state" / "mav.tlog")
    assert set(beats) == {1, 2}, f"HEARTBEATs from {sorted(beats)} ({wall_s:.1f} s)"
    for hb in beats.values():
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
        assert hb.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1

    assert saved_parm_files(work) == set(PARM_FILES.values()), out[-2000:]
    gains = load_gains()
    counts = {}
    for sysid, fname in PARM_FILES.items():
        table = ParamTable(gains, sysid)
        got = read_parm(work / "state" / fname)
        assert sorted(got) == sorted(table.names()), f"vehicle {sysid}"
        assert f"Received {len(table)} parameters" in out
        for name, value in got.items():
            if name != FORM_L:  # the scenario's L_d, not a gain
                assert math.isclose(value, table.get(name), rel_tol=1e-6, abs_tol=1e-6), (sysid, name, value)
        counts[sysid] = len(got)
    assert counts[1] == counts[2] + 1  # vehicle 1 also has FORM_L
