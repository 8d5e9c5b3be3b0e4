"""Vehicle mode of the plant process: the physics with two PX4-like (or ArduCopter-like) MAVLink vehicles.

Each simulated quadrotor is a :class:`~sim_plant.px4_vehicle.Px4Vehicle` on its own UDP socket (PX4
SITL's ports: it listens on ``api_local_base_port + N`` and sends to ``api_remote_base_port + N``,
where an offboard client such as ``ycable offboard`` or MAVSDK listens). The loop runs at the
attitude rate, paced to the wall clock times ``speed``: per tick each vehicle drains its MAVLink and
sends due telemetry, its onboard controller gives motor commands, the payload physics steps. The
physics is the same :class:`~sim_plant.plant.Plant` as in SITL.

The plant has no ground. Until both vehicles are armed it holds its initial hover state ("on the
stand": telemetry flows, time advances, nothing moves); from then on it integrates. The clock that
stamps telemetry (``time_boot_ms``) and the log rows is the vehicles' boot time, which includes the
time on the stand. An offboard client is not in lockstep with this loop (a real vehicle is not either),
so a run through this path is repeatable in its figures but not bit for bit.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground.config import Gains, VehicleParams
from ground.scenario import Scenario
from ground.sim_estimate_config import SimEstimateConfig
from ground.sitl_config import SitlConfig
from mavlink_bridge.signing import link_signing
from sim_plant.arducopter_vehicle import ArduCopterVehicle
from sim_plant.plant import Plant, PlantFault
from sim_plant.px4_vehicle import Px4Vehicle
from sim_plant.records import PlantRows, write_records
from sim_plant.wall_clock import Lateness

log = logging.getLogger("sim_plant")


@dataclass(frozen=True)
class ArduPilotParams:
    """The simulated ArduCopters' parameters that an offboard attitude controller depends on."""

    guid_options: int = 0  # GUID_OPTIONS (bit 3: SET_ATTITUDE_TARGET thrust is thrust)
    climb_up_m_s: float = 2.5  # WPNAV_SPEED_UP
    climb_down_m_s: float = 1.5  # WPNAV_SPEED_DN


class VehicleModeServer:
    """Runs a scenario's physics behind two PX4-like MAVLink vehicles until stopped."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams,
        gains: Gains,
        sitl: SitlConfig,
        out_dir: Path,
        speed: float = 1.0,
        com_of_loss_t_s: float = 1.0,
        max_duration_s: float | None = None,
        ardupilot: ArduPilotParams | None = None,
        estimate: SimEstimateConfig | None = None,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed}")
        self.scenario = scenario
        self.out_dir = out_dir
        self.speed = float(speed)
        self.max_duration_s = max_duration_s
        self.dt_s = 1.0 / gains.attitude_hz
        ratio = scenario.plant_rate_hz / gains.attitude_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("plant rate must be a multiple of the attitude rate")
        self.substeps = int(round(ratio))
        self.log_every = max(1, int(round(gains.attitude_hz / scenario.log_rate_hz)))
        self.plant = Plant(vehicle, scenario.pos1_ned_m, scenario.pos2_ned_m, scenario.plant_rate_hz)
        host = sitl.hil_host
        self.vehicles: list[Px4Vehicle] = []
        try:
            for i in (0, 1):
                where: dict[str, object] = {"bind": (host, sitl.api_local_ports[i]),
                                            "remote": (host, sitl.api_remote_ports[i])}  # fmt: skip
                where["estimate"] = estimate  # the vehicle's own EKF frame and errors (sim_plant.sim_estimate)
                if i == sitl.release_hook_vehicle - 1:
                    where["release_hook"] = lambda i=i: self._release(i)
                if ardupilot is None:
                    v: Px4Vehicle = Px4Vehicle(self.plant, i, sitl.system_ids[i], vehicle, gains, **where,
                                               com_of_loss_t_s=com_of_loss_t_s)  # fmt: skip
                else:
                    where["signing"] = link_signing(sitl.signing_key_file, 0)  # ArduPilot signs; PX4 v1.16 cannot
                    v = ArduCopterVehicle(self.plant, i, sitl.system_ids[i], vehicle, gains, **where,
                                          guid_options=ardupilot.guid_options, climb_up_m_s=ardupilot.climb_up_m_s,
                                          climb_down_m_s=ardupilot.climb_down_m_s)  # fmt: skip
                self.vehicles.append(v)
                log.info("vehicle %d: %s offboard port udp:%s:%d -> %s:%d", i + 1, type(v).__name__,
                         *v.address, host, sitl.api_remote_ports[i])  # fmt: skip
        except OSError:
            self.close()
            raise
        self.fault: str | None = None
        self.t_boot_s = 0.0
        self.physics_start_s: float | None = None
        self.lateness = Lateness()
        self.release_t_s: float | None = None  # boot time the hook opened

    def _release(self, index: int) -> None:
        """The hook vehicle's gripper output: open the Y cable's release hook (between two steps)."""
        if self.plant.released:
            return
        self.plant.release_payload()
        self.release_t_s = self.t_boot_s
        log.warning("payload released at t = %.3f s (DO_GRIPPER to vehicle %d)", self.t_boot_s, index + 1)

    def run(self) -> dict[str, object]:
        """Loop until SIGTERM/SIGINT, a plant fault or ``max_duration_s``; writes rows and stats."""

        rows = PlantRows()
        wall0 = time.perf_counter()
        k = 0
        try:
            while self.max_duration_s is None or self.t_boot_s < self.max_duration_s:
                t = self.t_boot_s
                for v in self.vehicles:
                    v.service(t)
                if self.physics_start_s is None and all(v.armed for v in self.vehicles):
                    self.physics_start_s = t
                    log.info("both vehicles armed at t=%.3f s: physics runs", t)
                if self.physics_start_s is not None:
                    for i, v in enumerate(self.vehicles):
                        self.plant.set_motor_commands(i, v.control(t))
                    if k % self.log_every == 0:
                        row = rows.append(self.plant)
                        row[0] = t  # boot time: the clock the vehicles' telemetry carries
                    try:
                        self.plant.step(self.substeps)
                    except PlantFault as exc:
                        self.fault = str(exc)
                        log.error("%s", exc)
                        break
                k += 1
                self.t_boot_s = k * self.dt_s
                delay = wall0 + self.t_boot_s / self.speed - time.perf_counter()
                self.lateness.update(-delay, self.t_boot_s)
                if delay > 0:
                    time.sleep(delay)
        finally:
            stats = self._finish(rows.array, time.perf_counter() - wall0)
        return stats

    def _finish(self, rows: np.ndarray, wall_s: float) -> dict[str, object]:
        p = self.plant
        stats: dict[str, object] = {
            "mode": "vehicle",
            "wall_s": wall_s,
            "boot_time_s": self.t_boot_s,
            "physics_start_s": self.physics_start_s,
            "tension_min_n": p.min_tension_n if math.isfinite(p.min_tension_n) else None,  # None: never flew
            "slack_events": p.slack_events,
            "slack_time_s": p.slack_time_s,
            "plant_hz": 1.0 / p.dt_s,
            "plant_fault": self.fault,
            "late_events": self.lateness.events,
            "max_behind_wall_s": self.lateness.max_behind_s,
            "payload_released_s": self.release_t_s,
            "vehicles": [{"sysid": v.sysid, "mode": v.mode_name, "armed": v.armed, **v.stats} for v in self.vehicles],
        }
        write_records(self.out_dir, rows, stats, self.t_boot_s)
        return stats

    def close(self) -> None:
        for v in self.vehicles:
            v.close()
