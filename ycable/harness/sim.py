"""The in-process harness: one plant, two flight stacks and an in-process peer bus in one loop.

Per attitude tick: measurements out of the plant -> each flight stack -> motor commands into the
plant -> the plant sub-steps to the next tick. The SITL harness drives the same classes over
MAVLink and Zenoh; nothing here is law or physics.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from flightstack.peer import InProcessPeerBus, InProcessPeerLink
from flightstack.trajectory import Trajectory, mission_trajectory
from flightstack.vehicle import FlightStack, Measurements
from ground.config import Gains, VehicleParams
from ground.disturbances import whole_ticks
from ground.log_rows import PLANT_ROW, STACK_ROW
from ground.scenario import Scenario
from sim_plant.disturbed_plant import build_plant
from sim_plant.plant import FAULT_REASONS, PlantFault
from ycable.harness import sim_loop
from ycable.outputs.result import RunInfo, RunResult, build_result


def _ticks_ratio(fast: float, slow: float, what: str) -> int:
    r = fast / slow
    if abs(r - round(r)) > 1e-9 or round(r) < 1:
        raise ValueError(f"{what}: {fast:g} Hz is not a multiple of {slow:g} Hz")
    return int(round(r))


_kernels_loaded = False  # whether this process has loaded the compiled loop's kernels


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

    def run(self, progress: Callable[[float], None] | None = None, compiled: bool = True) -> RunResult:
        """Run the scenario; ``progress`` is told the share done about every 1 %.

        ``compiled``: the tick loop as one compiled function (:mod:`ycable.harness.sim_loop`), made of the
        same compiled calls as the per-tick Python loop (``compiled=False``: each stack's ``FlightStack.step``,
        the plant's ``step``, as the SITL processes call them), which stays the reference; the two runs are
        bit-identical. A harness the compiled loop does not cover (a stack given a lag-aware autopilot model,
        a peer link that is not this bus) runs the per-tick loop."""
        sc = self.scenario
        n_ticks = int(round(sc.duration_s * self.gains.attitude_hz))
        n_log = n_ticks // self.log_every + 1
        plant_rows = np.full((n_log, PLANT_ROW), np.nan)
        stack_rows = [np.full((n_log, STACK_ROW), np.nan) for _ in self.stacks]
        for i, fs in enumerate(self.stacks):
            fs.reset(self.measure(i))
        release_tick = None if sc.release_s is None else int(round(sc.release_s * self.gains.attitude_hz))
        use_compiled = compiled and self._compiled_loop_applies()
        if use_compiled:
            self._load_kernels()
        wall0 = time.perf_counter()
        progress_every = max(1, n_ticks // 100)
        if use_compiled:
            row, fault = self._run_compiled(n_ticks, plant_rows, stack_rows, release_tick, progress, progress_every)
        else:
            row, fault = self._run_per_tick(n_ticks, plant_rows, stack_rows, release_tick, progress, progress_every)
        wall = time.perf_counter() - wall0
        return self._result(plant_rows[:row], [r[:row] for r in stack_rows], wall, fault)

    def _load_kernels(self) -> None:
        """Compile the loop's kernels, or load them from numba's cache, before the timed loop (once per
        process): a one-tick run of a copy of this harness, its own plant, stacks and bus (this run's state
        is untouched). Loading them is start-up; the loop's wall time is the run's."""
        global _kernels_loaded
        if _kernels_loaded:
            return
        _kernels_loaded = True
        one_tick = self.scenario.with_duration(1.0 / self.gains.attitude_hz)
        Simulation(one_tick, self.vehicle, self.gains, self.stacks[0].ude_enabled).run(compiled=True)

    def _run_per_tick(
        self,
        n_ticks: int,
        plant_rows: np.ndarray,
        stack_rows: list[np.ndarray],
        release_tick: int | None,
        progress: Callable[[float], None] | None,
        progress_every: int,
    ) -> tuple[int, str | None]:
        """The tick loop in Python, each stack's FlightStack.step as the SITL calls it (the reference);
        returns (log rows written, plant fault)."""
        row = 0
        for tick in range(n_ticks + 1):
            for i, fs in enumerate(self.stacks):
                motors = fs.step(self.measure(i))
                self.plant.set_motor_commands(i, motors)
            if tick % self.log_every == 0 and row < plant_rows.shape[0]:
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
                return row, str(exc)
            if progress is not None and tick % progress_every == 0:
                progress(tick / n_ticks)
        return row, None

    def _compiled_loop_applies(self) -> bool:
        """Whether the compiled loop covers this harness: the in-process stacks as built here (this bus,
        vehicle 1 on its Trajectory, no autopilot model, the in-process packets' zero status and frame)."""
        for fs in self.stacks:
            pkt = fs.packet
            if not (isinstance(fs.peer, InProcessPeerLink) and fs.peer.bus is self.bus) or fs.response is not None:
                return False
            if pkt.status or pkt.frame_kind or pkt.frame_origin.any() or pkt.frame_accuracy_m.any():
                return False
        return isinstance(self.stacks[0].trajectory, Trajectory)

    def _run_compiled(
        self,
        n_ticks: int,
        plant_rows: np.ndarray,
        stack_rows: list[np.ndarray],
        release_tick: int | None,
        progress: Callable[[float], None] | None,
        progress_every: int,
    ) -> tuple[int, str | None]:
        """The tick loop through sim_loop.run_ticks, chunk by chunk; returns (log rows written, plant fault)."""
        p, dp, bus, traj = self.plant, self.disturbed, self.bus, self.trajectory
        ctl = np.zeros(sim_loop.K_SIZE, dtype=np.int64)
        ctl[sim_loop.K_N_TICKS], ctl[sim_loop.K_N_LOG] = n_ticks, plant_rows.shape[0]
        ctl[sim_loop.K_LOG_EVERY], ctl[sim_loop.K_SUBSTEPS] = self.log_every, self.substeps
        ctl[sim_loop.K_RELEASE_TICK] = -1 if release_tick is None else release_tick
        ctl[sim_loop.K_PROGRESS_EVERY] = 0 if progress is None else progress_every
        stacks = [(fs._s, fs._p, fs._n) for fs in self.stacks]
        traj_arrays = (traj._initial, traj._table, float(traj.spec.orbit_radius_m), traj.out, np.zeros((5, 3)))
        plant = (p.y, p.w_cmd, p.prm, p.diag, p._cmd_ring, p._w_applied, p.clock, p.accum)
        errors = dp.measurement is not None
        me = [m.arrays() for m in dp.measurement] if dp.measurement is not None else [sim_loop.no_errors()] * 2
        bus_arrays = (bus.slots_f, bus.slots_i, bus.draws, bus.draw_next, bus.lost_counts)
        meas, event_t = np.zeros((2, 12)), np.zeros(1)
        wind_block = np.zeros((1, 3))
        while True:
            tick = int(ctl[sim_loop.K_TICK])
            if p.wind is not None and tick < n_ticks:  # the blocks of draws the next ticks read
                wind_block, ctl[sim_loop.K_WIND_K0] = p.wind.block(p.ticks)
            if dp.measurement is not None:
                for m in dp.measurement:
                    m.draw_block(p.ticks)
                ctl[sim_loop.K_MEAS_K0] = dp.measurement[0].block_start
            bus.refill_draws()
            sim_loop.run_ticks(
                ctl, stacks[0], stacks[1], traj_arrays, plant, p.dt_s, p._w_max, p._ideal, wind_block,
                p.wind is not None, meas, errors, dp._truth, me[0], me[1], bus_arrays, bus.delay,
                float(bus.loss), plant_rows, stack_rows[0], stack_rows[1], event_t,
            )  # fmt: skip
            reason = int(ctl[sim_loop.K_REASON])
            if reason & sim_loop.R_EVENTS:
                for i, fs in enumerate(self.stacks):
                    fs._log_events(int(ctl[sim_loop.K_EVENTS1 + i]), float(event_t[0]))
            if reason & sim_loop.R_FAULT:
                return int(ctl[sim_loop.K_ROW]), str(PlantFault(FAULT_REASONS[int(ctl[sim_loop.K_STATUS])], p.t_s))
            if reason & sim_loop.R_DONE:
                return int(ctl[sim_loop.K_ROW]), None
            if reason & sim_loop.R_PROGRESS and progress is not None:
                progress((int(ctl[sim_loop.K_TICK]) - 1) / n_ticks)

    def _result(
        self, plant_rows: np.ndarray, stack_rows: list[np.ndarray], wall: float, fault: str | None
    ) -> RunResult:
        sc = self.scenario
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
        return build_result(plant_rows, stack_rows, info)
