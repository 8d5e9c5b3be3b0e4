"""``ycable offboard --autopilot ardupilot`` on real ArduCopter SITL (its own physics, ``--model +``).

Skipped, with the reason, where no build is found (``YCABLE_ARDUPILOT_DIR``). The reference vehicles are
ycable/launcher/ardupilot_reference.py's: homes 1 m apart as scenario 1 places the vehicles, default
parameters, one shared frame (SITL's simulated motion capture). The flights are bench/ardupilot_offboard_flight.py
run as a process, its figures against the simulator's truth (SIM2 in the dataflash logs). Real time: about a
minute per flight.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink import mavutil

from ground.geodesy import ned_from_geodetic
from sim_plant.arducopter_vehicle import PILOT_SPEED_UP_M_S
from ycable.launcher import ardupilot_process as apx
from ycable.launcher import ardupilot_reference as ref
from ycable.launcher.children import port_free

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [
    pytest.mark.processes,
    pytest.mark.skipif(
        apx.ardupilot_dir() is None,
        reason=f"real ArduCopter SITL not available: set {apx.ARDUPILOT_DIR_ENV} to an ArduPilot checkout built "
        "with `./waf configure --board sitl && ./waf copter` (it must contain build/sitl/bin/arducopter)",
    ),
]
FIRST = 10  # instances 10 and 11: MAVLink TCP 5860 / 5870 (test_ardupilot_plant uses 6 and 7)
HOME1 = (-35.363261, 149.165230, 584.0)


@pytest.fixture
def reference_pair(tmp_path: Path) -> Iterator[list[ref.ReferenceCopter]]:
    """Two reference ArduCopters (system ids 1, 2; homes 1 m apart east-west), stopped by their own ids after."""
    root = apx.ardupilot_dir()
    assert root is not None
    if not ref.instance_ports_free(FIRST, 2):
        pytest.skip(f"ArduPilot instances {FIRST}, {FIRST + 1} are in use by someone else")
    homes = ref.homes_apart(HOME1, [(0.0, 0.0), (0.0, -1.0)])
    copters = ref.start_reference_copters(root, tmp_path, homes, FIRST, [1, 2])  # type: ignore[arg-type]
    try:
        yield copters
    finally:
        ref.stop_reference_copters(copters)


def test_the_reference_pair_has_its_ids_homes_and_one_frame(reference_pair: list[ref.ReferenceCopter]) -> None:
    """Each instance answers as its own system id, in its own folder; both local frames are vehicle 1's home
    frame (vehicle 2 at 0, -1 m), and its global position is its own home, 1 m west; stopped, nothing remains."""
    for c in reference_pair:
        assert c.folder.is_dir() and (c.folder / "ID.parm").read_text().strip() == f"MAV_SYSID {c.sysid}"
        conn = apx.connect(c.instance)
        try:
            conn.mav.request_data_stream_send(c.sysid, 1, mavutil.mavlink.MAV_DATA_STREAM_ALL, 10, 1)
            local = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=10.0)
            glob = conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=10.0)
        finally:
            conn.close()
        assert local is not None and glob is not None and local.get_srcSystem() == c.sysid
        n, e, _ = ned_from_geodetic(glob.lat * 1e-7, glob.lon * 1e-7, HOME1[2], *HOME1)
        want_e = -1.0 * c.index
        assert abs(local.x) < 0.05 and abs(local.y - want_e) < 0.05, (local.x, local.y)
        assert abs(n) < 0.05 and abs(e - want_e) < 0.05, (n, e)  # degE7: 1.1 cm steps
    ref.stop_reference_copters(reference_pair)
    for c in reference_pair:
        assert c.proc.poll() is not None
        assert port_free(apx.SERIAL0_BASE + 10 * c.instance)


def _fly(out: Path, *args: str, timeout_s: float = 400.0) -> dict[str, object]:
    if not ref.instance_ports_free(FIRST, 2):
        pytest.skip(f"ArduPilot instances {FIRST}, {FIRST + 1} are in use by someone else")
    argv = [sys.executable, str(ROOT / "bench" / "ardupilot_offboard_flight.py"), "--out", str(out),
            "--first-instance", str(FIRST), *args]  # fmt: skip
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "figures.json").read_text())


@pytest.mark.parametrize("meaning", ["climb_rate", "thrust"])
def test_scenario1_through_ycable_offboard_on_real_arducopter(tmp_path: Path, meaning: str) -> None:
    """30 s of scenario 1 with each thrust meaning (climb rate; real thrust with GUID_OPTIONS 8): GUIDED take-off,
    the formation in GUIDED_NOGPS, BRAKE at the end. Against the simulator's truth after 10 s: within 5 cm; no
    vehicle below 1.5 m once the formation flies (it takes off to 2.5 m); BRAKE holds the height within 0.2 m
    for 7 s without a pilot (LOITER fell 2.44 m/s: issue 15)."""
    t0 = time.monotonic()
    f = _fly(tmp_path / "run", "--duration", "30", "--thrust-meaning", meaning)
    print(f"{meaning}: {json.dumps({k: f[k] for k in ('formation_size_error_max_after_m', 'min_height_m')})} "
          f"in {time.monotonic() - t0:.0f} s")  # fmt: skip
    assert f["offboard_exit_code"] == 0
    assert f["handed_back_because"] == ["mission complete", "peer handed its vehicle back"]
    assert f["final_mode"] == ["BRAKE", "BRAKE"]
    assert f["mission_flown_s"] >= 29.0  # type: ignore[operator]
    assert f["formation_size_error_max_after_m"] <= 0.05  # type: ignore[operator]
    assert f["min_height_m"] >= 1.5  # type: ignore[operator]
    holds = f["hold_after_hand_back"]
    assert len(holds) == 2  # type: ignore[arg-type]
    for h in holds:  # type: ignore[union-attr]
        assert h["seconds"] >= 6.0 and abs(h["height_min_m"] - h["height_at_hand_back_m"]) <= 0.2  # type: ignore[index]


def test_a_disarm_mid_mission_ends_the_formation_within_one_setpoint_period(tmp_path: Path) -> None:
    """A ground station force-disarms vehicle 1 (in the air) 8 s into the mission: the controller's tlog shows
    no SET_ATTITUDE_TARGET after the first HEARTBEAT that says disarmed (our control ended in the tick that saw
    it), vehicle 1's reason is the disarm, vehicle 2 hands back to BRAKE, and the process exits 1 (not
    "mission complete" and 0, as before issue 15)."""
    f = _fly(tmp_path / "run", "--duration", "30", "--disarm-at", "8")
    d = f["event"]
    assert math.isfinite(d["first_event_heartbeat_wall_s"])  # type: ignore[index]
    assert d["setpoints_after_it"] == 0 and d["commands_after_it"] == 0  # type: ignore[index]
    assert f["offboard_exit_code"] == 1
    assert f["handed_back_because"][0] == "the autopilot disarmed"  # type: ignore[index]
    assert f["final_mode"][1] == "BRAKE"  # type: ignore[index]
    assert f["mission_flown_s"] < 12.0  # type: ignore[operator]


def test_an_autopilot_side_mode_change_hands_the_formation_back(tmp_path: Path) -> None:
    """What a failsafe does (here a second ground station switches vehicle 1 to LAND 8 s in): the controller
    sends no setpoint and no command after the HEARTBEAT that shows LAND (it never commands over the
    autopilot), vehicle 1's reason is "the autopilot left OFFBOARD", it lands, vehicle 2 holds in BRAKE, exit 1."""
    f = _fly(tmp_path / "run", "--duration", "30", "--mode-change-at", "8", "--mode", "9")
    d = f["event"]
    assert math.isfinite(d["first_event_heartbeat_wall_s"])  # type: ignore[index]
    assert d["setpoints_after_it"] == 0 and d["commands_after_it"] == 0  # type: ignore[index]
    assert f["offboard_exit_code"] == 1
    assert f["handed_back_because"] == ["the autopilot left OFFBOARD", "peer handed its vehicle back"]
    assert f["final_mode"] == ["LAND", "BRAKE"]


def _heartbeat(conn: object, sysid: int, timeout_s: float = 5.0) -> object:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)  # type: ignore[attr-defined]
        if m is not None and m.get_srcSystem() == sysid:
            return m
    raise TimeoutError("no HEARTBEAT")


def test_what_the_stand_in_copies_from_real_arducopter(reference_pair: list[ref.ReferenceCopter]) -> None:
    """The stand-in's (sim_plant/arducopter_vehicle.py) pilot-free behaviours, measured on the real firmware:

    * landed auto-disarm: armed in GUIDED on the ground with nothing asking it to climb, vehicle 1 disarms
      itself after DISARM_DELAY (the issue's "disarmed 8.4 s in"); the stand-in has no ground, so none;
    * LOITER without a pilot: vehicle 2, taken off in GUIDED to 10 m, switched to LOITER, sinks: the
      stand-in sinks at PILOT_SPEED_UP (2.5 m/s, PILOT_SPEED_DN 0); real, averaged from 2 s to 3 s after the
      switch (PILOT_ACCEL_Z shapes the first second: 1.90 m/s averaged over 0.5-1.5 s), within 0.25 m/s;
    * GUIDED takes SET_ATTITUDE_TARGET: a 10 degree roll target in GUIDED is flown (the stand-in now does too).
    """
    m = mavutil.mavlink
    v1, v2 = reference_pair
    c1, c2 = apx.connect(v1.instance), apx.connect(v2.instance)
    try:
        for c, v in ((c1, v1), (c2, v2)):
            c.mav.request_data_stream_send(v.sysid, 1, m.MAV_DATA_STREAM_ALL, 20, 1)
        delay_s = apx.read_param(c1, v1.sysid, "DISARM_DELAY")
        assert apx.command(c1, v1.sysid, m.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == m.MAV_RESULT_ACCEPTED
        assert apx.command(c1, v1.sysid, m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == m.MAV_RESULT_ACCEPTED
        t_armed = time.monotonic()
        # vehicle 2 meanwhile: GUIDED take-off to 10 m
        assert apx.command(c2, v2.sysid, m.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == m.MAV_RESULT_ACCEPTED
        assert apx.command(c2, v2.sysid, m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == m.MAV_RESULT_ACCEPTED
        assert apx.command(c2, v2.sysid, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0) == m.MAV_RESULT_ACCEPTED
        disarmed_after = None
        while time.monotonic() - t_armed < delay_s + 10.0:
            hb = _heartbeat(c1, v1.sysid)
            if not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED:  # type: ignore[attr-defined]
                disarmed_after = time.monotonic() - t_armed
                break
        assert disarmed_after is not None, "vehicle 1 never disarmed itself on the ground"
        assert abs(disarmed_after - delay_s) <= 1.5, (disarmed_after, delay_s)
        z = None
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            p = c2.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if p is not None and p.get_srcSystem() == v2.sysid and p.z < -9.7:
                z = p.z
                break
        assert z is not None, "vehicle 2 did not reach 10 m"
        time.sleep(2.0)
        assert apx.command(c2, v2.sysid, m.MAV_CMD_DO_SET_MODE, 1.0, 5.0) == m.MAV_RESULT_ACCEPTED  # LOITER
        t_loiter = time.monotonic()
        samples = []
        while time.monotonic() - t_loiter < 3.1:
            p = c2.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if p is not None and p.get_srcSystem() == v2.sysid:
                samples.append((time.monotonic() - t_loiter, p.z))
        late = [(t, zz) for t, zz in samples if 2.0 <= t <= 3.0]
        rate = (late[-1][1] - late[0][1]) / (late[-1][0] - late[0][0])
        print(
            f"landed auto-disarm after {disarmed_after:.2f} s (DISARM_DELAY {delay_s:g} s); LOITER without a "
            f"pilot sinks at {rate:.2f} m/s (2-3 s after the switch; the stand-in: {PILOT_SPEED_UP_M_S:g})"
        )
        assert abs(rate - PILOT_SPEED_UP_M_S) <= 0.25
        # GUIDED flies attitude targets: back to GUIDED, then a 10 degree roll target at hover climb rate
        assert apx.command(c2, v2.sysid, m.MAV_CMD_DO_SET_MODE, 1.0, 4.0) == m.MAV_RESULT_ACCEPTED
        q = (math.cos(math.radians(5.0)), math.sin(math.radians(5.0)), 0.0, 0.0)
        rolls = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            c2.mav.set_attitude_target_send(0, v2.sysid, 1, 7, q, 0, 0, 0, 0.5)
            a = c2.recv_match(type="ATTITUDE", blocking=True, timeout=0.05)
            if a is not None and a.get_srcSystem() == v2.sysid and time.monotonic() - t0 > 1.0:
                rolls.append(math.degrees(a.roll))
        hb = _heartbeat(c2, v2.sysid)
        mean_roll = sum(rolls) / len(rolls) if rolls else math.nan
        assert hb.custom_mode == 4 and abs(mean_roll - 10.0) < 2.0, rolls  # type: ignore[attr-defined]
        apx.command(c2, v2.sysid, m.MAV_CMD_DO_SET_MODE, 1.0, 17.0)  # BRAKE before the instances are stopped
    finally:
        c1.close()
        c2.close()
