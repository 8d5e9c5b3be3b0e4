"""The plant as ArduPilot SITL's JSON physics (sim_plant/ardupilot_server.py) against scripted ArduPilots on UDP.

Each fake ArduPilot does what SIM_JSON.cpp does on the wire: one servo packet per step (magic 18458,
frame_rate, frame_count, 16 PWM) to 9002 + 10 N, then it waits for the JSON line that answers it, and sends
the next. The plant runs in a thread at a high speed factor.
"""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from processes import serve_fakes

from ground.ardupilot_sim_config import ArduPilotSimConfig, load_ardupilot_sim
from ground.config import load_vehicle
from ground.scenario import load_scenario
from mavlink_bridge.ardupilot_json import servo_packet
from sim_plant.ardupilot_server import ArduPilotJsonServer, JsonLockstepError
from ycable.launcher.children import free_ports, port_free

pytestmark = pytest.mark.network  # UDP on loopback in the test process

Policy = Callable[[int, int], "list[int] | None"]
DT = 1.0 / ArduPilotSimConfig().rate_hz  # one JSON step  # (vehicle index, frame) -> 16 PWM, or None: stop sending


@dataclass
class FakeArduPilot:
    index: int
    port: int
    policy: Policy
    answers: list[dict[str, object]] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    resend_frame: int | None = None  # lose this frame's answer and send the frame again, as ArduPilot does
    garbage_at: int | None = None  # before this frame, send two datagrams that are no servo packet
    lost: dict[str, object] | None = None  # the answer it "lost"

    def run(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(0.5)
            frame = 0
            while not self.stop.is_set():
                pwm = self.policy(self.index, frame)
                if pwm is None:
                    return
                if frame == self.garbage_at:
                    s.sendto(b"\x00" * 40, ("127.0.0.1", self.port))  # the size of a packet, a wrong magic
                    s.sendto(b"not a packet", ("127.0.0.1", self.port))
                s.sendto(servo_packet(1000, frame, pwm), ("127.0.0.1", self.port))
                try:
                    data = s.recv(65536)
                    if frame == self.resend_frame:
                        self.lost = json.loads(data)  # "lost": ArduPilot never saw it, so it sends the frame again
                        s.sendto(servo_packet(1000, frame, pwm), ("127.0.0.1", self.port))
                        data = s.recv(65536)
                    answer = json.loads(data)
                    while self.answers and answer["timestamp"] <= self.answers[-1]["timestamp"]:
                        # the late answer to a frame re-sent after a timeout: its time does not advance, and
                        # ArduPilot's SIM_JSON steps nothing for it (deltat 0); wait for this frame's answer
                        answer = json.loads(s.recv(65536))
                except (TimeoutError, OSError):
                    continue  # re-send the same frame, as ArduPilot does
                self.answers.append(answer)
                frame += 1


def fly(tmp_path: Path, policy: Policy, duration_s: float, lockstep_timeout_s: float = 5.0,
        resend_frame: int | None = None, garbage_at: int | None = None
        ) -> tuple[dict[str, object], list[FakeArduPilot], ArduPilotJsonServer, BaseException | None]:  # fmt: skip
    base = free_ports(1)[0]
    cfg = ArduPilotSimConfig(base_port=base)
    while any(not port_free(cfg.port(i), socket.SOCK_DGRAM) for i in (0, 1)):
        base = free_ports(1)[0]
        cfg = ArduPilotSimConfig(base_port=base)
    server = ArduPilotJsonServer(load_scenario("scenario1"), load_vehicle(), cfg, (0, 1), tmp_path, speed=50.0,
                                 max_duration_s=duration_s, connect_timeout_s=5.0,
                                 lockstep_timeout_s=lockstep_timeout_s)  # fmt: skip
    fakes = [FakeArduPilot(i, cfg.port(i), policy, resend_frame=resend_frame if i == 0 else None,
                           garbage_at=garbage_at if i == 0 else None) for i in (0, 1)]  # fmt: skip
    stats, err = serve_fakes(server, fakes, JsonLockstepError)
    return stats, fakes, server, err


def pwm(motors: int, gripper: int = 1500) -> list[int]:
    out = [1000] * 16
    out[0:4] = [motors] * 4
    out[8] = gripper  # SERVO9 (configs/ardupilot_sim.toml [gripper] channel)
    return out


def test_each_servo_packet_is_answered_with_the_state_one_step_later(tmp_path: Path) -> None:
    """A JSON line per packet, its timestamp advancing by exactly one step (DT); on the stand: at rest at the
    vehicle's own home (position zero horizontally, 1 m up), the accelerometer reading -g on body z, level."""
    stats, fakes, _, err = fly(tmp_path, lambda i, k: pwm(1000), 0.2)
    assert err is None
    for f in fakes:
        ts = np.array([a["timestamp"] for a in f.answers])
        assert len(ts) == round(0.2 / DT) and np.allclose(np.diff(ts), DT, atol=1e-12) and ts[0] == pytest.approx(DT)
        last = f.answers[-1]
        assert last["position"] == [0.0, 0.0, -1.0] and last["velocity"] == [0.0, 0.0, 0.0]
        assert last["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -9.8])  # type: ignore[index]
        assert last["quaternion"] == [1.0, 0.0, 0.0, 0.0]
    assert [v["packets"] for v in stats["vehicles"]] == [len(f.answers) for f in fakes]  # type: ignore[union-attr]


def test_a_silent_instance_stops_simulated_time(tmp_path: Path) -> None:
    """Lockstep: vehicle 2 stops sending at frame 50; no answer goes beyond that step to vehicle 1 either, and
    the timeout names vehicle 2."""
    _, fakes, _, err = fly(tmp_path, lambda i, k: None if (i == 1 and k >= 50) else pwm(1000), 5.0, 0.5)
    assert isinstance(err, JsonLockstepError) and "[2]" in str(err)
    assert max(a["timestamp"] for a in fakes[0].answers) == pytest.approx(50 * DT)


def test_a_resent_frame_is_answered_but_not_stepped_twice(tmp_path: Path) -> None:
    """ArduPilot re-sends a frame whose answer it did not get (UDP loses datagrams), with the same frame_count:
    the plant sends the same answer again without stepping time for it (the answers the fake kept stay one step
    apart, the re-sent one equals the lost one), and counts it."""
    stats, fakes, _, err = fly(tmp_path, lambda i, k: pwm(1000), 0.1, resend_frame=10)
    assert err is None
    assert stats["vehicles"][0]["resent"] == 1 and stats["vehicles"][1]["resent"] == 0  # type: ignore[index]
    ts = np.array([a["timestamp"] for a in fakes[0].answers])
    assert np.allclose(np.diff(ts), DT, atol=1e-12)
    assert fakes[0].lost == fakes[0].answers[10]


def test_motors_lift_a_vehicle_off_its_stand_and_the_gripper_servo_opens_the_hook(tmp_path: Path) -> None:
    """Vehicle 1 at 1700 us (0.7: 12 N against its 9.8 N and the cable's pull) leaves its stand and climbs;
    vehicle 2 at 1300 us (0.3) stays. Vehicle 1's SERVO9 at the grab PWM, then at the release PWM at frame 100:
    the hook opens at that step; vehicle 2's servo at release opens nothing (it is not the hook vehicle)."""
    cfg = load_ardupilot_sim()

    def policy(i: int, k: int) -> list[int]:
        if i == 1:
            return pwm(1300, cfg.release_pwm)
        return pwm(1700, cfg.grab_pwm if k < 100 else cfg.release_pwm)

    stats, fakes, server, err = fly(tmp_path, policy, 0.3)
    assert err is None
    left = stats["stand_left_s"]
    assert left[0] is not None and left[1] is None  # type: ignore[index]
    assert fakes[0].answers[-1]["position"][2] < -1.0  # type: ignore[index]
    assert fakes[1].answers[-1]["position"] == [0.0, 0.0, -1.0]
    assert server.plant.released and stats["payload_released_s"] == pytest.approx(100 * DT)


def test_datagrams_that_are_no_servo_packet_are_counted_and_ignored(tmp_path: Path) -> None:
    """Garbage on the physics port (a packet-sized datagram with a wrong magic, a short one) is refused and
    counted; the lockstep goes on to the end."""
    stats, fakes, _, err = fly(tmp_path, lambda i, k: pwm(1000), 0.05, garbage_at=5)
    assert err is None
    assert stats["vehicles"][0]["rejected"] == 2 and stats["vehicles"][1]["rejected"] == 0  # type: ignore[index]
    assert fakes[0].answers[-1]["timestamp"] == pytest.approx(0.05)
