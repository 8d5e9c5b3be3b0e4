"""The plant as ArduPilot SITL's physics: two ArduCopter SITL instances (``--model JSON``) fly the Y-cable plant.

Each ArduCopter instance N sends, every physics step, a servo packet to UDP ``base_port + 10 N`` and waits
for the state (mavlink_bridge/ardupilot_json.py). The plant serves both in lockstep: once both instances
have sent their first packet, each step waits for one new packet from each (a re-sent packet, same
frame_count, is answered again and not applied twice), applies the motor outputs (PWM between MOT_PWM_MIN and
MOT_PWM_MAX -> command 0..1, ArduCopter's quad-X motor order being the plant's), steps the physics by
1 / ``rate_hz`` and answers each with its state at the new time. ArduPilot's clock follows the answers'
timestamps, so a slow instance slows simulated time and never changes it; the loop is also paced to the
wall clock times ``speed``, because what flies ArduPilot over MAVLink runs on the wall clock.

The state sent: IMU (specific force and rates, body FRD), position and velocity NED about the vehicle's own
start (its ``--home``: the ground below its start point), attitude quaternion. ArduPilot makes its GPS,
barometer and compass from it (its SIM_* parameters). The launch stands and the release hook are the PX4
plant's (:mod:`sim_plant.px4_server`): a vehicle leaves its stand when its thrust lifts it; the hook opens when
the hook vehicle's gripper servo goes from the grab to the release PWM.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground.ardupilot_sim_config import ArduPilotSimConfig
from ground.config import VehicleParams
from ground.kinematics import quat_from_euler, rot_body_to_ned
from ground.scenario import Scenario
from mavlink_bridge.ardupilot_json import parse_servo_packet, sensor_line
from sim_plant.plant import Plant, PlantFault
from sim_plant.records import PlantRows, server_stats, write_records
from sim_plant.wall_clock import Lateness

log = logging.getLogger("sim_plant")


class JsonLockstepError(RuntimeError):
    """An ArduPilot instance did not connect or answer in time."""


@dataclass
class JsonLink:
    """The plant's view of one ArduPilot instance's physics link."""

    index: int
    sock: socket.socket
    addr: tuple[str, int] | None = None  # where its packets come from: the answers go there
    frame_count: int = -1
    frame_rate_hz: int = 0
    pwm: tuple[int, ...] = ()
    packets: int = 0
    resent: int = 0  # packets with a frame_count already answered (ArduPilot re-sends after 1 s)
    rejected: int = 0  # datagrams that are no servo packet
    pending: bool = False  # a new packet waits for its answer
    last_line: bytes = b""  # the last answer, sent again when ArduPilot re-sends the frame it answered
    grabbed: bool = False
    grab_s: list[float] = field(default_factory=list)


class ArduPilotJsonServer:
    """Runs a scenario's physics as the JSON simulator of two ArduCopter SITL instances, until stopped."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams,
        cfg: ArduPilotSimConfig,
        instances: tuple[int, int],
        out_dir: Path,
        host: str = "127.0.0.1",
        hook_vehicle: int = 1,
        speed: float = 1.0,
        max_duration_s: float | None = None,
        connect_timeout_s: float = 60.0,
        lockstep_timeout_s: float = 10.0,
    ) -> None:
        ratio = scenario.plant_rate_hz / cfg.rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"the plant rate {scenario.plant_rate_hz:g} Hz must be a multiple of the JSON step "
                             f"rate {cfg.rate_hz:g} Hz")  # fmt: skip
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed}")
        self.cfg = cfg
        self.out_dir = out_dir
        self.speed = speed
        self.max_duration_s = max_duration_s
        self.connect_timeout_s = connect_timeout_s
        self.lockstep_timeout_s = lockstep_timeout_s
        self.substeps = int(round(ratio))
        self.log_every = max(1, int(round(cfg.rate_hz / scenario.log_rate_hz)))
        self.plant = Plant(vehicle, scenario.pos1_ned_m, scenario.pos2_ned_m, scenario.plant_rate_hz)
        self.plant.enter_stand()
        for i in (0, 1):
            self.plant.set_motor_commands(i, np.zeros(4))
        # each vehicle's --home is the ground below its start: its JSON position is relative to that point
        self.home_ned_m = [np.array([p[0], p[1], 0.0]) for p in (scenario.pos1_ned_m, scenario.pos2_ned_m)]
        self._hook = hook_vehicle - 1
        self.links: list[JsonLink] = []
        try:
            for i, inst in enumerate(instances):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind((host, cfg.port(inst)))
                s.setblocking(False)
                self.links.append(JsonLink(i, s))
                log.info("vehicle %d: JSON physics for ArduPilot instance %d on udp:%s:%d", i + 1, inst, host,
                         cfg.port(inst))  # fmt: skip
        except OSError:
            self.close()
            raise
        self.fault: str | None = None
        self.release_t_s: float | None = None
        self.lateness = Lateness()
        self._cmd = np.zeros(4)
        self._scratch = np.zeros((4, 3))
        self._rot = np.zeros((3, 3))

    # -- the link ----------------------------------------------------------------------------------
    def _receive(self, timeout_s: float) -> None:
        """Take in what arrived within ``timeout_s``: the newest servo packet of each instance."""
        ready, _, _ = select.select([lk.sock for lk in self.links], [], [], max(0.0, timeout_s))
        for lk in self.links:
            if lk.sock not in ready:
                continue
            while True:
                try:
                    data, addr = lk.sock.recvfrom(2048)
                except BlockingIOError:
                    break
                pkt = parse_servo_packet(data)
                if pkt is None:
                    lk.rejected += 1
                    continue
                if lk.addr is None:
                    log.info("vehicle %d: ArduPilot connected from %s:%d (%d Hz asked)", lk.index + 1, *addr,
                             pkt.frame_rate_hz)  # fmt: skip
                lk.addr = addr
                if pkt.frame_count == lk.frame_count:
                    lk.resent += 1  # ArduPilot got no answer (lost): the same answer again, no new step
                    if not lk.pending and lk.last_line and lk.addr is not None:
                        lk.sock.sendto(lk.last_line, lk.addr)
                    continue
                lk.frame_count, lk.frame_rate_hz, lk.pwm = pkt.frame_count, pkt.frame_rate_hz, pkt.pwm_us
                lk.packets += 1
                lk.pending = True  # type: ignore[attr-defined]

    def _await_packets(self, deadline_s: float) -> None:
        for lk in self.links:
            lk.pending = False
        while not all(lk.pending for lk in self.links):
            now = time.monotonic()
            if now > deadline_s:
                missing = [lk.index + 1 for lk in self.links if not lk.pending]
                raise JsonLockstepError(f"no servo packet from vehicle(s) {missing} at t = {self.plant.t_s:.3f} s")
            self._receive(min(0.2, deadline_s - now))

    def _apply(self, lk: JsonLink) -> None:
        span = self.cfg.pwm_max - self.cfg.pwm_min
        for j in range(4):
            self._cmd[j] = min(1.0, max(0.0, (lk.pwm[j] - self.cfg.pwm_min) / span))
        self.plant.set_motor_commands(lk.index, self._cmd)
        if lk.index != self._hook or len(lk.pwm) < self.cfg.gripper_channel:
            return
        pwm = lk.pwm[self.cfg.gripper_channel - 1]
        mid = 0.5 * (self.cfg.grab_pwm + self.cfg.release_pwm)
        side = (pwm - mid) / (self.cfg.grab_pwm - mid)  # +1 at the grab PWM, -1 at the release PWM
        grab, release = side > 0.5, side < -0.5
        if grab and not lk.grabbed:
            lk.grabbed = True
            lk.grab_s.append(self.plant.t_s)
        elif release and lk.grabbed and not self.plant.released:
            self.plant.release_payload()
            self.release_t_s = self.plant.t_s
            log.warning("payload released at t = %.3f s (ArduPilot vehicle %d's gripper servo)", self.plant.t_s,
                        lk.index + 1)  # fmt: skip

    def _answer(self, lk: JsonLink) -> None:
        p = self.plant
        pos, vel, eul, om = self._scratch
        p.read_vehicle(lk.index, pos, vel, eul, om)
        rot_body_to_ned(eul[0], eul[1], eul[2], self._rot)
        specific = p.accel_ned(lk.index).copy()
        specific[2] -= p.vehicle.gravity_m_s2
        line = sensor_line(p.t_s, om, self._rot.T @ specific, pos - self.home_ned_m[lk.index], vel,
                           quat_from_euler(*map(float, eul)))  # fmt: skip
        lk.last_line = line
        if lk.addr is not None:
            lk.sock.sendto(line, lk.addr)

    # -- the run -----------------------------------------------------------------------------------
    def run(self) -> dict[str, object]:
        """Serve until SIGINT/SIGTERM (KeyboardInterrupt), a plant fault or the duration; writes rows and stats."""
        rows = PlantRows()
        self._await_packets(time.monotonic() + self.connect_timeout_s)
        wall0 = time.perf_counter()
        k = 0
        try:
            while True:
                for lk in self.links:
                    self._apply(lk)
                if k % self.log_every == 0:
                    rows.append(self.plant)
                self.plant.release_stands()  # ArduCopter spins its motors only when armed
                try:
                    self.plant.step(self.substeps)
                except PlantFault as exc:
                    self.fault = str(exc)
                    log.error("%s", exc)
                    break
                k += 1
                for lk in self.links:
                    self._answer(lk)
                behind = time.perf_counter() - (wall0 + self.plant.t_s / self.speed)
                self.lateness.update(behind, self.plant.t_s)
                if behind < 0:
                    time.sleep(-behind)
                if self.max_duration_s is not None and self.plant.t_s >= self.max_duration_s - 1e-9:
                    break  # every packet taken in has been answered
                self._await_packets(time.monotonic() + self.lockstep_timeout_s)
        finally:
            stats = self._finish(rows.array, time.perf_counter() - wall0, k)
        return stats

    def _finish(self, rows: np.ndarray, wall_s: float, steps: int) -> dict[str, object]:
        p = self.plant
        stats: dict[str, object] = {
            **server_stats("ardupilot", p, wall_s, steps, self.lateness, self.fault, self.release_t_s),
            "vehicles": [
                {
                    "packets": lk.packets,
                    "resent": lk.resent,
                    "rejected": lk.rejected,
                    "frame_rate_hz": lk.frame_rate_hz,
                    "gripper_grab_s": lk.grab_s,
                }
                for lk in self.links
            ],  # fmt: skip
        }
        write_records(self.out_dir, rows, stats, p.t_s)
        return stats

    def close(self) -> None:
        for lk in self.links:
            lk.sock.close()
