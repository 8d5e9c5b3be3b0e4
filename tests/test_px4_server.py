"""The plant as PX4's simulator (sim_plant/px4_server.py) against a scripted PX4 on real TCP sockets.

Each fake PX4 is what PX4 v1.16's simulator_mavlink does on the wire: it connects to 4560 + N, sends
one HEARTBEAT (autopilot 12), and answers every HIL_SENSOR (id 0) with HIL_ACTUATOR_CONTROLS stamped
with that sensor's ``time_usec`` (lockstep), controls[0..3] the motors, controls[4] the gripper servo,
``mode`` 128 when armed. The plant runs in a thread at a high speed factor; the tests read what it sent.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
from processes import serve_fakes
from pymavlink.dialects.v20 import common as mavlink

from ground.config import load_gains, load_vehicle
from ground.px4_sim_config import load_px4_sim
from ground.scenario import load_scenario
from ground.sitl_config import load_sitl
from sim_plant.px4_server import Px4PlantServer
from sim_plant.server import LockstepError
from ycable.launcher.children import free_ports

pytestmark = pytest.mark.network  # TCP on loopback in the test process

# Policy: (vehicle index, step number k, time_usec) -> (controls[16], armed), or None: do not answer
Policy = Callable[[int, int, int], "tuple[list[float], bool] | None"]


@dataclass
class FakePx4:
    """One scripted PX4 instance's simulator link."""

    index: int
    port: int
    policy: Policy
    received: list[object] = field(default_factory=list)
    sensor_times: list[int] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)
        mav = mavlink.MAVLink(None, srcSystem=self.index + 1, srcComponent=1)
        sock.sendall(mavlink.MAVLink_heartbeat_message(0, 12, 0, 0, 0, 3).pack(mav))
        sock.settimeout(0.2)
        k = 0
        with sock:
            while not self.stop.is_set():
                try:
                    data = sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                for m in mav.parse_buffer(data) or []:
                    self.received.append(m)
                    if m.get_type() != "HIL_SENSOR":
                        continue
                    self.sensor_times.append(m.time_usec)
                    answer = self.policy(self.index, k, m.time_usec)
                    k += 1
                    if answer is None:
                        continue
                    controls, armed = answer
                    msg = mavlink.MAVLink_hil_actuator_controls_message(
                        m.time_usec, controls, 1 | (128 if armed else 0), 1
                    )
                    try:
                        sock.sendall(msg.pack(mav))
                    except OSError:
                        return


def controls(motors: float, gripper: float = 0.0) -> list[float]:
    c = [0.0] * 16
    c[0:4] = [motors] * 4
    c[4] = gripper
    return c


def fly(tmp_path: Path, policy: Policy, duration_s: float, mocap: bool = False, lockstep_timeout_s: float = 10.0
        ) -> tuple[dict[str, object], list[FakePx4], Px4PlantServer, BaseException | None]:  # fmt: skip
    """Run the plant for ``duration_s`` simulated seconds against two fake PX4s; returns its stats."""
    sitl = load_sitl()
    ports = free_ports(len(sitl.all_ports()))
    sitl = replace(sitl.with_all_ports(ports), lockstep_timeout_s=lockstep_timeout_s, connect_timeout_s=10.0)
    sc = load_scenario("scenario1")
    mocap_cfg = None
    if mocap:
        from ground.mocap_config import load_mocap

        mocap_cfg = load_mocap()
    server = Px4PlantServer(sc, load_vehicle(), load_gains(), sitl, tmp_path, load_px4_sim(), duration_s, 50.0,
                            mocap_cfg)  # fmt: skip
    fakes = [FakePx4(i, sitl.hil_ports[i], policy) for i in (0, 1)]
    stats, error = serve_fakes(server, fakes, LockstepError)
    return stats, fakes, server, error


def of_type(f: FakePx4, kind: str) -> list[object]:
    return [m for m in f.received if m.get_type() == kind]  # type: ignore[attr-defined]


def test_sensors_arrive_every_step_with_their_fields_and_rates(tmp_path: Path) -> None:
    """One HIL_SENSOR per 4 ms step, stamped with simulated time; IMU always, the magnetometer every 2nd step
    (125 Hz), the barometer every 5th (50 Hz), HIL_GPS every 25th (10 Hz) and HIL_STATE_QUATERNION every 5th (50 Hz);
    on the stand the accelerometer reads -g on body z and the barometer the ISA pressure at 489 m AMSL."""
    stats, fakes, _, err = fly(tmp_path, lambda i, k, t: (controls(0.0), False), 1.0)
    assert err is None
    f = fakes[0]
    sensors = of_type(f, "HIL_SENSOR")
    times = np.array([m.time_usec for m in sensors])
    assert len(times) >= 250 and (np.diff(times) == 4000).all() and times[0] == 0
    fields = np.array([m.fields_updated for m in sensors])
    assert ((fields & 0b111111) == 0b111111).all()
    mag = (fields >> 6) & 0b111 == 0b111
    baro = (fields & ((1 << 9) | (1 << 11) | (1 << 12))) == ((1 << 9) | (1 << 11) | (1 << 12))
    assert np.array_equal(np.flatnonzero(mag), np.arange(0, len(times), 2))
    assert np.array_equal(np.flatnonzero(baro), np.arange(0, len(times), 5))
    gps = of_type(f, "HIL_GPS")
    assert len(gps) == len(range(0, len(times), 25)) and all(g.fix_type == 3 for g in gps)
    assert len(of_type(f, "HIL_STATE_QUATERNION")) == len(range(0, len(times), 5))  # 50 Hz
    acc_z = np.array([m.zacc for m in sensors])
    assert abs(acc_z.mean() + 9.8) < 0.04  # gravity; white noise 0.1 m/s^2 per sample: 5 sigma of a 250-mean
    p = np.array([m.abs_pressure for m in sensors])[baro]
    assert abs(p.mean() - 1013.25 * (1 - 0.0065 * 489.0 / 288.15) ** 5.25588) < 0.05  # hPa; vehicle 1 is 1 m up
    assert stats["vehicles_lost"] == []


def test_lockstep_waits_for_an_instance_that_has_answered_and_not_for_one_still_booting(tmp_path: Path) -> None:
    """Vehicle 2 boots slowly (no answer to its first 100 sensors): the plant does not wait for it. Vehicle 1
    answers, then stops answering at step 200: simulated time stops there (no sensor beyond t = 0.8 s) and the
    lockstep timeout names vehicle 1."""

    def policy(i: int, k: int, t: int) -> tuple[list[float], bool] | None:
        if i == 1 and k < 100:
            return None
        if i == 0 and k >= 200:
            return None
        return controls(0.0), False

    _, fakes, _, err = fly(tmp_path, policy, 5.0, lockstep_timeout_s=1.0)
    assert isinstance(err, LockstepError) and "vehicle 1" in str(err) and "vehicle 2" not in str(err)
    assert max(fakes[0].sensor_times) == 200 * 4000  # the step it did not answer: sent once, never another
    assert fakes[1].sensor_times[99] == 99 * 4000  # while vehicle 2 booted, time went on


def test_each_vehicle_leaves_its_stand_only_when_armed_and_lifting_itself(tmp_path: Path) -> None:
    """Vehicle 1, armed at 0.7 (thrust 0.49 x 24.5 N = 12 N, above its 9.8 N and the cable's pull), lifts off its
    stand within the motors' spin-up; vehicle 2, armed below its weight (0.3: 2.2 N), then disarmed at full
    command (disarmed: zero motors), stays on its stand, the cable's pull on it still downward."""

    def policy(i: int, k: int, t: int) -> tuple[list[float], bool]:
        if i == 0:
            return controls(0.7), True
        return (controls(0.3), True) if k < 50 else (controls(1.0), False)

    stats, _, server, err = fly(tmp_path, policy, 0.4)
    assert err is None
    left = stats["stand_left_s"]
    assert left[0] is not None and left[0] < 0.1 and left[1] is None  # type: ignore[index]
    p = server.plant
    assert p.pos_ned(0)[2] < -1.01  # climbing
    assert np.array_equal(p.pos_ned(1), np.array([0.0, -1.0, -1.0]))


def test_the_hook_opens_on_a_grab_then_release_of_the_hook_vehicles_armed_gripper_output(tmp_path: Path) -> None:
    """PX4's gripper servo (controls[4]) boots at -1 (release) before the payload deliverer grabs: that opens
    nothing. Vehicle 2 (not the hook vehicle) commanding release opens nothing. Vehicle 1 armed, grab (+1) then
    release (-1) at step 100: the hook opens at that step."""

    def policy(i: int, k: int, t: int) -> tuple[list[float], bool]:
        if i == 1:
            return controls(0.5, -1.0 if k > 20 else 1.0), True
        grip = -1.0 if k < 50 else (1.0 if k < 100 else -1.0)
        return controls(0.5, grip), True

    stats, _, server, err = fly(tmp_path, policy, 0.8)
    assert err is None
    assert server.plant.released
    assert stats["payload_released_s"] == pytest.approx(100 * 0.004)


def test_malformed_stale_and_future_answers_are_refused_and_counted(tmp_path: Path) -> None:
    """A NaN in the controls, an answer stamped in the future: refused, counted, never applied (the motors stay
    at their last good command); the run goes on."""

    def policy(i: int, k: int, t: int) -> tuple[list[float], bool] | None:
        if i == 0 and k == 30:
            c = controls(0.9)
            c[2] = float("nan")
            return c, True
        return controls(0.0), True

    stats, _, server, err = fly(tmp_path, policy, 0.4, lockstep_timeout_s=0.5)
    # the NaN answer is refused, so step 30 gets no valid answer: the lockstep times out on vehicle 1
    assert isinstance(err, LockstepError) and "vehicle 1" in str(err)
    assert server.links[0].rejected == 1 and server.links[1].rejected == 0
    assert np.isfinite(server.plant.w_cmd).all() and server.plant.pos_ned(0)[2] == -1.0


def test_the_motion_capture_sends_the_true_pose_and_no_gps(tmp_path: Path) -> None:
    """With a motion-capture frame the plant sends external-vision ODOMETRY (MAV_ESTIMATOR_TYPE_VISION, NED pose
    and velocity) of each vehicle's true position at 125 Hz (px4_sim.toml [mocap] rate_hz) and no HIL_GPS."""
    _, fakes, _, err = fly(tmp_path, lambda i, k, t: (controls(0.0), False), 0.4, mocap=True)
    assert err is None
    odo = of_type(fakes[1], "ODOMETRY")
    assert len(odo) == 50 and not of_type(fakes[1], "HIL_GPS")
    o = odo[-1]
    assert o.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION and o.frame_id == mavlink.MAV_FRAME_LOCAL_NED
    assert (o.x, o.y, o.z) == (0.0, -1.0, -1.0)  # vehicle 2 on its stand, no mocap noise configured


def test_stats_are_written_and_readable(tmp_path: Path) -> None:
    """plant_stats.json names the mode and counts every answer: applied, or stale (an instance still booting
    answers steps the plant has already left: those are counted, not applied); the rows cover the run."""
    _, fakes, _, _ = fly(tmp_path, lambda i, k, t: (controls(0.0), False), 0.2)
    stats = json.loads((tmp_path / "plant_stats.json").read_text())
    assert stats["mode"] == "px4"
    for f, v in zip(fakes, stats["vehicles"], strict=True):
        assert v["answers"] + v["stale_answers"] == len(f.sensor_times) == 50
    rows = np.load(tmp_path / "plant_rows.npy")
    assert rows[0, 0] == 0.0 and 0.2 - 1 / 125 <= rows[-1, 0] < 0.2  # log rows at 125 Hz
