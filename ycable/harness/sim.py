"""The in-process harness: one plant, two flight stacks and an in-process peer bus in one loop.

Per attitude tick: measurements out of the plant -> each flight stack -> motor commands into the
plant -> the plant sub-steps to the next tick. The SITL harness drives the same classes over
MAVLink and Zenoh; nothing here is law or physics.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from flightstack.peer import InProcessPeerBus
from flightstack.trajectory import mission_trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import Gains, VehicleParams
from ground.disturbances import whole_ticks
from ground.log_rows import PLANT_ROW, STACK_ROW
from ground.scenario import Scenario
from sim_plant.disturbed_plant import build_plant
from sim_plant.plant import PlantFault
from ycable.outputs.result import RunInfo, RunResult, build_result


def _ticks_ratio(fast: float, slow: float, what: str) -> int:
    r = fast / slow
    if abs(r - round(r)) > 1e-9 or round(r) < 1:
        raise ValueError(f"{what}: {fast:g} Hz is not a multiple of {slow:g} Hz")
    return int(round(r))


class Simulation:
    """Scenario + vehicle + gains -> a deterministic in-process run."""

    def __init__(
        self,
        scenario: Scenario,
        vehicle: VehicleParams,
        gains: Gains,
        ude_enabled: bool = True,
        rate_scale: float = 1.0,
    ) -> None:
        self.scenario = scenario
        self.vehicle = vehicle
        if rate_scale != 1.0:  # the discretisation check: every rate times rate_scale
            gains = Gains(
                **{
                    **gains.__dict__,
                    "attitude_hz": gains.attitude_hz * rate_scale,
                    "position_hz": gains.position_hz * rate_scale,
                }
            )
        self.gains = gains
        plant_hz = scenario.plant_rate_hz * rate_scale
        self.substeps = _ticks_ratio(plant_hz, gains.attitude_hz, "plant rate vs attitude rate")
        self.log_every = _ticks_ratio(gains.attitude_hz, scenario.log_rate_hz, "attitude rate vs log rate")
        self.trajectory = mission_trajectory(scenario, vehicle)  # refused before anything is built
        self.disturbed = build_plant(scenario, vehicle, gains.attitude_hz, plant_hz)
        self.plant = self.disturbed.plant
        link = scenario.disturbances.link
        delay = whole_ticks(link.delay_s, gains.position_hz, scenario.source, "link.delay_s")
        self.bus = InProcessPeerBus(link.loss, delay, scenario.disturbances.seed)
        self.stacks = [
            FlightStack(1, vehicle, gains, self.bus.link(1), self.trajectory, ude_enabled),
            FlightStack(2, vehicle, gains, self.bus.link(2), None, ude_enabled),
        ]
        self.meas = [Measurements(), Measurements()]

    def measure(self, i: int) -> Measurements:
        """Vehicle i's (index 0/1) state estimate now, like a mocap/odometry feed: the truth, or with the
        scenario's measurement errors."""
        m = self.meas[i]
        m.t_s = self.plant.t_s
        self.disturbed.estimate(i, m.pos_ned_m, m.vel_ned_m_s, m.euler_rad, m.omega_b_rad_s)
        return m

    def run(self, progress: Callable[[float], None] | None = None) -> RunResult:
        sc = self.scenario
        n_ticks = int(round(sc.duration_s * self.gains.attitude_hz))
        n_log = n_ticks // self.log_every + 1
        plant_rows = np.full((n_log, PLANT_ROW), np.nan)
        stack_rows = [np.full((n_log, STACK_ROW), np.nan) for _ in self.stacks]
        for i, fs in enumerate(self.stacks):
            fs.reset(self.measure(i))
        row = 0
        fault: str | None = None
        release_tick = None if sc.release_s is None else int(round(sc.release_s * self.gains.attitude_hz))
        wall0 = time.perf_counter()
        progress_every = max(1, n_ticks // 100)
        for tick in range(n_ticks + 1):
            for i, fs in enumerate(self.stacks):
                motors = fs.step(self.measure(i))
                self.plant.set_motor_commands(i, motors)
            if tick % self.log_every == 0 and row < n_log:
                self.plant.log_row(plant_rows[row])
                for fs, rows in zip(self.stacks, stack_rows, strict=True):
                    fs.log_row(rows[row])
                row += 1
            if tick == n_ticks:
                break
            if release_tick is not None and tick == release_tick:
                self.plant.release_payload()
            try:
                self.plant.step(self.substeps)
            except PlantFault as exc:
                fault = str(exc)
                break
            if progress is not None and tick % progress_every == 0:
                progress(tick / n_ticks)
        wall = time.perf_counter() - wall0
        p = self.plant
        info = RunInfo(
            scenario=sc,
            vehicle=self.vehicle,
            gains=self.gains,
            ude_enabled=self.stacks[0].ude_enabled,
            plant_hz=1.0 / p.dt_s,
            tension_min_n=p.min_tension_n,
            slack_events=p.slack_events,
            slack_time_s=p.slack_time_s,
            peer_packets_missing=sum(fs.peer_missing for fs in self.stacks),
            nan_rejects=sum(fs.nan_rejects for fs in self.stacks),
            wall_s=wall,
            extra={"plant_fault": fault},
            limit_ticks=self.stacks[0].limits.add(self.stacks[1].limits).as_dict(),
        )
        return build_result(plant_rows[:row], [r[:row] for r in stack_rows], info)
