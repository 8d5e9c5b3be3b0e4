"""Real ArduCopter SITL (``--model JSON``) inside the Y-cable plant: ``ycable sitl --ardupilot [--ardupilot-only]``.

Skipped, with the reason, where no build is found: ``YCABLE_ARDUPILOT_DIR`` must name an ArduPilot checkout
built with ``./waf configure --board sitl && ./waf copter``. Paced to the wall clock: about a minute and a
half (ArduCopter's EKF and GPS need about 50 s of simulated time before it arms).
"""

from __future__ import annotations

import json
import re
import shutil
import socket
from pathlib import Path

import numpy as np
import pytest

from ground.config_file import CONFIG_DIR
from ycable.launcher.ardupilot_process import ARDUPILOT_DIR_ENV, SERIAL0_BASE, ardupilot_dir
from ycable.launcher.children import port_free
from ycable.launcher.secure_configs import secure_configs
from ycable.launcher.sitl_ardupilot import run_sitl_ardupilot

pytestmark = [
    pytest.mark.processes,
    pytest.mark.skipif(
        ardupilot_dir() is None,
        reason=f"real ArduCopter SITL not available: set {ARDUPILOT_DIR_ENV} to an ArduPilot checkout built with "
        "`./waf configure --board sitl && ./waf copter` (it must contain build/sitl/bin/arducopter)",
    ),
]
FIRST = 6  # instances 6 and 7: MAVLink 5820/5830, physics 9062/9072


def test_two_arducopters_carry_the_payload_with_their_own_position_control(tmp_path: Path) -> None:
    """25 s of scenario 1: both ArduCopters boot on our airframe (read back and compared by the launcher), arm
    in GUIDED, take off from their stands and fly their references; the payload hangs taut (no slack), the
    formation-size error after 10 s stays within 5 cm, and both dataflash logs are in the run folder;
    nothing is left running or bound."""
    result = run_sitl_ardupilot("scenario1", tmp_path, ardupilot_dir(), duration_s=25.0, first_instance=FIRST,
                                ardupilot_only=True)  # fmt: skip
    t = result.col("t_s")
    err = np.abs(result.col("L_m") - result.col("L_d_m"))[t >= 10.0]
    # the baseline keeps its mission clock on the wall clock: a host that falls behind real time shortens the
    # mission in simulated time (once 25 s of wall time were 23.7 s simulated), so the bound is loose
    assert t[-1] >= 15.0 and err.size > 600 and result.summary["all_finite"]
    assert err.max() <= 0.05, f"formation error {err.max():.3f} m"
    assert result.summary["slack_events"] == 0
    assert len(result.summary["dataflash_logs"]) >= 2  # type: ignore[arg-type]
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    assert all(s is not None for s in stats["stand_left_s"])
    for i in (0, 1):
        assert port_free(SERIAL0_BASE + 10 * (FIRST + i))
        assert port_free(9002 + 10 * (FIRST + i), socket.SOCK_DGRAM)


def test_ycable_offboard_on_two_arducopters_carries_the_payload(tmp_path: Path) -> None:
    """The cooperative path: both EKFs on the plant's motion capture in one frame, the hook vehicle's gripper
    closed at boot, GUIDED take-off from the stands, the formation in GUIDED_NOGPS under ``ycable offboard``,
    BRAKE at the end. Against the plant's truth after 10 s: within 5 cm, no slack, all finite; both controllers
    end cleanly (vehicle 1: the mission flown) and hand back to BRAKE; nothing is left running or bound."""
    # at 0.6 x real time: at 1.0 the plant (1000 Hz lockstep with two ArduCopters, beside two controllers at
    # 100 Hz, on 2 cores) fell up to 1.2 s behind the wall clock twice in three runs, ArduCopter's telemetry in
    # wall time dropped below 60 % of its rate and the controllers rightly handed back
    # with issue 13's security on: the launcher stores the signing key in each ArduCopter (SETUP_SIGNING on
    # SERIAL0), the controllers check what it sends with it, and their Zenoh link runs over mutual TLS
    cfg = tmp_path / "configs"
    shutil.copytree(CONFIG_DIR, cfg)
    secure_configs(cfg, sitl_key=False, offboard_keys=("autopilot_key_file",))
    run = tmp_path / "run"
    result = run_sitl_ardupilot("scenario1", run, ardupilot_dir(), duration_s=25.0, first_instance=FIRST,
                                speed=0.6, config_dir=cfg)  # fmt: skip
    t = result.col("t_s")
    err = np.abs(result.col("L_m") - result.col("L_d_m"))[t >= 10.0]
    assert t[-1] >= 20.0 and result.summary["all_finite"] and result.summary["slack_events"] == 0
    assert err.max() <= 0.05, f"formation error {err.max():.3f} m"
    assert result.summary["handed_back_because"] == ["mission complete", "peer handed its vehicle back"]
    stats = [json.loads((run / f"offboard{i}_stats.json").read_text()) for i in (1, 2)]
    assert [s["final_mode"] for s in stats] == ["BRAKE", "BRAKE"]
    for i, s in enumerate(stats, start=1):  # ArduCopter signed what it sent with the stored key
        counts = {k: v for k, v in s.items() if k.startswith("signing_")}
        assert counts["signing_accepted"] > 1000 and counts["signing_bad_signature"] == 0, counts
        assert counts["signing_replayed"] == 0 and counts["signing_too_old"] == 0, counts
        log = (run / f"offboard{i}.stderr.log").read_text()
        assert "mutual TLS, access control" in log
        # the only unsigned frames: what ArduPilot forwards of SITL's motion capture (it cannot sign)
        refused = re.findall(r"refused (\w+) from (\d+)/(\d+) on the autopilot link: unsigned", log)
        assert len(refused) == (1 if counts["signing_unsigned"] else 0), (refused, counts)  # logged once
        assert all(r[0] == "VISION_POSITION_ESTIMATE" for r in refused), refused
    assert all(s["frame"]["engaged_on"]["source"] == "mocap" for s in stats)  # type: ignore[index]
    plant = json.loads((run / "plant_stats.json").read_text())
    assert plant["vehicles"][0]["gripper_grab_s"], "the launcher closed the hook vehicle's gripper"
    for i in (0, 1):
        assert port_free(SERIAL0_BASE + 10 * (FIRST + i))
        assert port_free(9002 + 10 * (FIRST + i), socket.SOCK_DGRAM)
