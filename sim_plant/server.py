"""The plant as its own process: one physics instance, one HIL TCP endpoint per vehicle, lockstep.

Per step k (t_k = k / exchange rate): send HIL_SENSOR + ODOMETRY (+ HIL_STATE_QUATERNION at the
ground-truth rate) to every connected flight stack, wait until each has answered
HIL_ACTUATOR_CONTROLS stamped t_k, apply them, sub-step the physics to t_{k+1}. A slow flight stack
slows simulated time and never changes the result. In real-time mode the loop is also paced to the
wall clock (times a speed factor, like PX4_SIM_SPEED_FACTOR).
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground.config import Gains, VehicleParams
from ground.kinematics import rot_body_to_ned
from ground.log_rows import PLANT_ROW
from ground.scenario import Scenario
from ground.sitl_config import SitlConfig
from mavlink_bridge import hil
from mavlink_bridge.hil import MavlinkStream
from mavlink_bridge.hil_codec import HilFrames
from sim_plant.disturbed_plant import build_plant
from sim_plant.plant import PlantFault

log = logging.getLogger("sim_plant")


class LockstepError(RuntimeError):
    """A flight stack did not connect or answer in time."""


@dataclass
class VehicleLink:
    """The plant's view of one flight stack's HIL connection."""

    index: int
    listener: socket.socket
    stream: MavlinkStream | None = None
    others: list[MavlinkStream] = field(default_factory=list)  # extra connections: ignored, counted
    connected: bool = False
    lost: bool = False
    answered_us: int = -1
    rejected: int = 0  # actuator messages that are stale, malformed or from a non-owner
    # the motor commands of each accepted answer, reused (Plant.set_motor_commands copies them into the plant)
    commands: np.ndarray = field(default_factory=lambda: np.zeros(4))


class PlantServer:
    """Runs a scenario's physics against two flight-stack processes over MAVLink."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams,
        gains: Gains,
        sitl: SitlConfig,
        out_dir: Path,
        realtime: bool = False,
        speed: float = 1.0,
    ) -> None:
        self.scenario = scenario
        self.sitl = sitl
        self.out_dir = out_dir
        self.realtime = realtime
        self.speed = speed
        self.exchange_hz = gains.attitude_hz
        self.dt_us = 1e6 / self.exchange_hz
        if abs(self.dt_us - round(self.dt_us)) > 1e-9:
            raise ValueError(f"the HIL exchange period must be whole microseconds, got {self.dt_us} us")
        self.dt_us = int(round(self.dt_us))
        ratio = scenario.plant_rate_hz / self.exchange_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("plant rate must be a multiple of the attitude (HIL exchange) rate")
        self.substeps = int(round(ratio))
        self.log_every = int(round(self.exchange_hz / scenario.log_rate_hz))
        self.gt_every = max(1, int(round(self.exchange_hz / sitl.ground_truth_rate_hz)))
        self.vehicle = vehicle
        self.disturbed = build_plant(scenario, vehicle, gains.attitude_hz, scenario.plant_rate_hz)
        self.plant = self.disturbed.plant
        self.sel = selectors.DefaultSelector()
        self.links = [VehicleLink(i, self._listen(i)) for i in range(len(sitl.hil_ports))]
        self.fault: str | None = None
        self.release_t_s: float | None = None
        self._event: tuple[int, str] | None = None  # a STATUSTEXT for the stacks with the next sensors
        self._truth_now = False
        self.t_physics_s = 0.0
        self.t_sensors_s = 0.0
        self.t_answers_s = 0.0
        self._scratch = np.zeros((6, 3))
        self._rot = np.zeros((3, 3))

    # -- sockets ----------------------------------------------------------------------------------
    def _listen(self, instance: int) -> socket.socket:
        family, address = self.sitl.hil_address(instance)
        s = socket.socket(family, socket.SOCK_STREAM)
        if family != socket.AF_UNIX:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(address)
        s.listen(4)
        s.setblocking(False)
        log.info("HIL endpoint listening on %s", self.sitl.hil_endpoint(instance))
        return s

    def _accept(self, link: VehicleLink) -> None:
        conn, addr = link.listener.accept()
        conn.setblocking(True)
        stream = MavlinkStream(conn, self.sitl.plant_system_id, 0, None, self._clock_us)
        if link.stream is None or (link.stream.closed and not link.connected):
            link.stream = stream  # the first connection that says hello is the flight stack's
            link.lost = False
        else:
            link.others.append(stream)
        self.sel.register(conn, selectors.EVENT_READ, (link, stream))
        log.info(
            "vehicle %d: HIL connection from %s", link.index + 1, ":".join(map(str, addr)) if addr else "a local peer"
        )

    def _clock_us(self) -> int:
        return int(round(self.plant.t_s * 1e6))

    def _service(self, timeout_s: float) -> None:
        """Handle whatever arrived within timeout_s: new connections, heartbeats, actuator answers."""
        for key, _ in self.sel.select(timeout_s):
            link, stream = key.data
            if stream is None:
                self._accept(link)
                continue
            msgs = stream.poll(0.0)
            if stream.closed:
                self.sel.unregister(stream.sock)
                stream.close()
                if stream is link.stream:
                    link.lost = True
                    self.plant.set_motor_commands(link.index, np.zeros(4))
                    log.warning(
                        "vehicle %d: HIL link lost at t = %.3f s; its motors stop", link.index + 1, self.plant.t_s
                    )
                else:
                    link.others.remove(stream)
                continue
            for m in msgs:
                self._handle(link, stream, m)

    def _handle(self, link: VehicleLink, stream: MavlinkStream, m: object) -> None:
        mtype = m.get_type()  # type: ignore[attr-defined]
        if stream is not link.stream:
            link.rejected += 1  # only the first connection of an instance is its flight stack
            return
        if mtype == "HEARTBEAT":
            if not link.connected:
                link.connected = True
                log.info("vehicle %d: flight stack sysid %d online", link.index + 1, m.get_srcSystem())  # type: ignore[attr-defined]
            return
        if mtype == "COMMAND_LONG" and m.command == hil.mavlink.MAV_CMD_DO_GRIPPER:  # type: ignore[attr-defined]
            self._gripper(link, stream, m)
            return
        if mtype != "HIL_ACTUATOR_CONTROLS":
            return
        t_us = int(m.time_usec)  # type: ignore[attr-defined]
        c0, c1, c2, c3 = m.controls[:4]  # type: ignore[attr-defined]
        finite = math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2) and math.isfinite(c3)
        if t_us != self._clock_us() or not finite:  # stale or not finite (even when disarmed): rejected, counted
            link.rejected += 1
            return
        commands = link.commands  # no array per answer: set_motor_commands copies the four values
        if m.mode & hil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED:  # type: ignore[attr-defined]
            commands[0], commands[1], commands[2], commands[3] = c0, c1, c2, c3
        else:
            commands[0] = commands[1] = commands[2] = commands[3] = 0.0
        self.plant.set_motor_commands(link.index, commands)
        link.answered_us = t_us

    def _gripper(self, link: VehicleLink, stream: MavlinkStream, m: object) -> None:
        """The release hook of the Y cable, forwarded by a flight stack: applied at this step boundary."""
        release = m.param2 == hil.GRIPPER_RELEASE  # type: ignore[attr-defined]
        if release and not self.plant.released:
            self.plant.release_payload()
            self.release_t_s = self.plant.t_s
            self._truth_now = True  # tell both stacks at once that the hook is open
            result = hil.mavlink.MAV_RESULT_ACCEPTED
            log.warning("payload released at t = %.3f s (requested by vehicle %d)", self.plant.t_s, link.index + 1)
        else:
            result = hil.mavlink.MAV_RESULT_DENIED  # already released, or "grab": the hook cannot re-attach
        stream.send(hil.mavlink.MAVLink_command_ack_message(hil.mavlink.MAV_CMD_DO_GRIPPER, result))

    # -- the run ----------------------------------------------------------------------------------
    def wait_for_vehicles(self) -> None:
        for link in self.links:
            self.sel.register(link.listener, selectors.EVENT_READ, (link, None))
        deadline = time.monotonic() + self.sitl.connect_timeout_s
        while not all(link.connected for link in self.links):
            if time.monotonic() > deadline:
                missing = [link.index + 1 for link in self.links if not link.connected]
                raise LockstepError(f"no flight stack for vehicle(s) {missing} within {self.sitl.connect_timeout_s} s")
            self._service(0.1)

    def _send_sensors(self, k: int) -> None:
        t_us = self._clock_us()
        p = self.plant
        pos, vel_ned, eul, om, acc_b, vel_b = self._scratch
        for link in reversed(self.links):  # vehicle 2 first: the launcher pins its stack to the other CPU
            if link.lost or link.stream is None:
                continue
            i = link.index
            self.disturbed.estimate(i, pos, vel_ned, eul, om)  # what the flight stack measures: ODOMETRY, gyro
            errors = self.disturbed.measurement is not None
            t_pos, t_vel, t_eul, t_om = self.disturbed.truth_parts if errors else (pos, vel_ned, eul, om)
            R = self._rot
            rot_body_to_ned(t_eul[0], t_eul[1], t_eul[2], R)
            specific = p.accel_ned(i).copy()
            specific[2] -= p.vehicle.gravity_m_s2
            np.dot(R.T, specific, out=acc_b)
            if errors:  # the velocity in the estimate's body axes
                rot_body_to_ned(eul[0], eul[1], eul[2], R)
            np.dot(R.T, vel_ned, out=vel_b)
            # in sending order: [STATUSTEXT], HIL_SENSOR, [HIL_STATE_QUATERNION, payload truth], ODOMETRY last
            # (the flight stack ticks on it)
            frames = link.stream.frames
            frames.reset()
            if self._event is not None:
                frames.append_message(hil.statustext(*self._event))
            frames.hil_sensor(t_us, acc_b, om)
            if k % self.gt_every == 0 or self._truth_now:
                frames.hil_state_quaternion(t_us, t_pos, t_eul, t_om, t_vel, acc_b)
                self._payload_truth(frames, t_us)
            frames.odometry(t_us, pos, eul, vel_b, om)
            try:
                link.stream.send_frames(frames)
            except OSError:
                link.lost = True

    def _payload_truth(self, frames: HilFrames, t_us: int) -> None:
        """Ground truth of the formation for the stacks to relay to ground stations: five NAMED_VALUE_FLOATs
        encoded into ``frames`` (the bytes of ``hil.named_value(...)`` packed by pymavlink, without its cost)."""
        p = self.plant
        ms = t_us // 1000
        frames.named_value(ms, "L", p.formation_size_m)
        frames.named_value(ms, "ALPHA", p.alpha)
        frames.named_value(ms, "BETA", p.beta)
        frames.named_value(ms, "TENSION", p.tension_n)
        frames.named_value(ms, hil.RELEASED_NAME, 1.0 if p.released else 0.0)

    def run(self) -> dict[str, object]:
        """Lockstep until the scenario's end; returns the plant's statistics."""
        sc = self.scenario
        n_steps = int(round(sc.duration_s * self.exchange_hz))

        rows = np.full((n_steps // self.log_every + 1, PLANT_ROW), np.nan)
        # the scenario's scheduled release, at the same step boundary as the in-process harness's
        release_k = None if sc.release_s is None else int(round(sc.release_s * self.exchange_hz))
        self._compile_kernels()
        self.wait_for_vehicles()
        wall0 = time.perf_counter()
        row = 0
        for k in range(n_steps + 1):
            t0 = time.perf_counter()
            self._send_sensors(k)
            self.t_sensors_s += time.perf_counter() - t0
            if k % self.log_every == 0:
                self.plant.log_row(rows[row])
                row += 1
            t0 = time.perf_counter()
            self._event = None
            self._truth_now = False
            self._await_answers(k)  # also for the last step: the stacks finish their tick before we close
            t1 = time.perf_counter()
            self.t_answers_s += t1 - t0
            if k == n_steps:
                break
            if k == release_k and not self.plant.released:
                self.plant.release_payload()
                self.release_t_s = self.plant.t_s
                self._truth_now = True  # tell both stacks at once that the hook is open
                log.warning("payload released at t = %.3f s (scenario release_s)", self.plant.t_s)
            slack_before = self.plant.slack_events
            try:
                self.plant.step(self.substeps)
                self.t_physics_s += time.perf_counter() - t1
                if self.plant.slack_events > slack_before:
                    self._event = (hil.mavlink.MAV_SEVERITY_WARNING, f"Cable slack at t={self.plant.t_s:.2f} s")
            except PlantFault as exc:
                self.fault = str(exc)
                log.error("%s", exc)
                break
            if self.realtime:
                delay = wall0 + self.plant.t_s / self.speed - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
        wall = time.perf_counter() - wall0
        np.save(self.out_dir / "plant_rows.npy", rows[:row])
        stats: dict[str, object] = {
            "wall_s": wall,
            "steps": k,
            "tension_min_n": self.plant.min_tension_n,
            "slack_events": self.plant.slack_events,
            "slack_time_s": self.plant.slack_time_s,
            "plant_hz": 1.0 / self.plant.dt_s,
            "plant_fault": self.fault,
            "hil_rejected": [link.rejected for link in self.links],
            "hil_bad_data": [
                (link.stream.bad_data if link.stream else 0) + sum(o.bad_data for o in link.others)
                for link in self.links
            ],
            "vehicles_lost": [link.index + 1 for link in self.links if link.lost],
            "payload_released_s": self.release_t_s,
            "timing_s": {
                "physics": self.t_physics_s,
                "sensors_encode_send": self.t_sensors_s,
                "await_answers": self.t_answers_s,
                "answers_parse": sum(link.stream.t_parse_s for link in self.links if link.stream),
            },
        }
        (self.out_dir / "plant_stats.json").write_text(json.dumps(stats, indent=2))
        return stats

    def _compile_kernels(self) -> None:
        """Compile the physics and measurement kernels, or load them from numba's cache, on a throwaway plant
        of the same scenario while the stacks start: compiling is start-up, not the first lockstep step."""
        warm = build_plant(self.scenario, self.vehicle, self.exchange_hz, self.scenario.plant_rate_hz)
        pos, vel, eul, om, _, _ = self._scratch.copy()
        warm.estimate(0, pos, vel, eul, om)
        warm.plant.accel_ned(0)
        warm.plant.log_row(np.zeros(PLANT_ROW))
        rot_body_to_ned(0.0, 0.0, 0.0, np.zeros((3, 3)))
        try:
            warm.plant.step(self.substeps)
        except PlantFault:
            pass  # the run will meet it, and report it, itself

    def _await_answers(self, k: int) -> None:
        t_us = self._clock_us()
        deadline = time.monotonic() + self.sitl.lockstep_timeout_s
        while True:
            waiting = [link for link in self.links if not link.lost and link.answered_us != t_us]
            if not waiting:
                return
            if time.monotonic() > deadline:
                names = ", ".join(f"vehicle {link.index + 1}" for link in waiting)
                raise LockstepError(f"no actuator answer from {names} for t = {t_us} us within the lockstep timeout")
            self._service(0.5)

    def close(self) -> None:
        for link in self.links:
            for s in [link.stream, *link.others]:
                if s is not None and not s.closed:
                    s.close()
            link.listener.close()
        self.sel.close()
