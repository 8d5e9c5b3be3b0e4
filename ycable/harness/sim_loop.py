"""The in-process harness's tick loop compiled: the plant, both flight stacks and the peer bus in one call.

:class:`ycable.harness.sim.Simulation` runs a scenario through :func:`run_ticks` in chunks: a call runs
ticks until Python has something to do (a block of seeded draws to draw: wind, measurement noise, link
loss; a progress report; a stack event to log; a plant fault; the end of the run). A tick here is the
per-tick Python path (``Simulation.run(compiled=False)``, the reference) made of the same compiled calls:

* the measurement: ``dynamics.read_vehicle``, or the truth through ``measurement_errors.tick_estimate``;
* each flight stack: ``stack_tick.ingest`` and ``stack_tick.tick_body``, the functions
  ``FlightStack.step`` calls (no second copy of the law), vehicle 1's reference by
  ``trajectory.evaluate`` (what ``Trajectory.sample`` calls), the peer's packet through the
  :class:`~flightstack.peer.InProcessPeerBus`'s own slots and rule (``bus_slot``, ``slot_valid``,
  ``bus_publish``);
* the plant: ``dynamics.commands_to_speeds``, the release, ``plant.advance`` (what ``Plant.step`` calls)
  and ``plant.plant_log_row``.

So a run is bit for bit the per-tick path's (tests/test_sim_loop.py runs both). All state stays in the
objects' own arrays (the stacks' buffers, the plant's state, clock and accumulators, the bus slots, the
measurement histories), so between two calls Python sees a consistent harness.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from flightstack import stack_tick as st
from flightstack.peer import F_SIZE, F_U_T, F_XI, F_XI_DOT, bus_publish, bus_slot, slot_valid
from flightstack.trajectory import evaluate
from ground.kernel_cache import invalidate_on_change
from sim_plant import dynamics as dyn
from sim_plant.measurement_errors import BLOCK_TICKS as MEAS_BLOCK
from sim_plant.measurement_errors import tick_estimate
from sim_plant.plant import A_T, C_TICKS, advance, plant_log_row
from sim_plant.wind import BLOCK_TICKS as WIND_BLOCK

# the control array of run_ticks: its inputs, then what it reports
K_TICK = 0  # in and out: the next tick to run
K_N_TICKS = 1  # the run's last tick (the loop runs ticks 0 .. n_ticks; the last one does not step the plant)
K_ROW = 2  # in and out: the next log row
K_N_LOG = 3
K_LOG_EVERY = 4
K_RELEASE_TICK = 5  # -1: no release
K_SUBSTEPS = 6
K_PROGRESS_EVERY = 7  # 0: no progress report
K_WIND_K0 = 8  # the first tick of the wind block given
K_MEAS_K0 = 9  # the first tick of the measurement draws given (the same for both vehicles)
K_REASON = 10  # out: R_* bits
K_EVENTS1 = 11  # out: vehicle 1's stack_tick.EV_* of the last tick run
K_EVENTS2 = 12
K_STATUS = 13  # out: the plant's dynamics status at a fault
K_SIZE = 14
# why run_ticks returned (bits)
R_DRAWS = 1  # a block of draws is used up: draw the next one before the next tick
R_EVENTS = 2  # the last tick's stacks reported something to log (K_EVENTS*)
R_PROGRESS = 4  # the last tick is a progress tick
R_FAULT = 8  # the plant left the model's domain (K_STATUS); the run ends
R_DONE = 16  # the run's last tick ran


def no_errors() -> tuple:
    """A vehicle's measurement-error arrays when the measurement is perfect (never read: run_ticks' errors=False)."""
    z = np.zeros(12)
    return (np.zeros((1, 12)), np.zeros(1, dtype=np.int64), z, z, z, np.zeros((1, 12)), z, z, 0.0, 0.0)


@njit(cache=True)
def _stack(
    i: int,
    s: np.ndarray,
    p: np.ndarray,
    n: np.ndarray,
    t_s: float,
    meas: np.ndarray,
    ref: np.ndarray,
    no_ref: np.ndarray,
    traj_initial: np.ndarray,
    traj_table: np.ndarray,
    orbit_radius: float,
    slots_f: np.ndarray,
    slots_i: np.ndarray,
    delay: int,
    loss: float,
    draws: np.ndarray,
    draw_next: np.ndarray,
    lost: np.ndarray,
) -> int:
    """Vehicle index i's flight-stack tick on measurement row ``meas`` (FlightStack.step's sequence): a
    non-finite measurement rejected, else the reference (vehicle 1) and the peer's packet on a position
    tick, tick_body, and this tick's packet onto the bus. Returns the tick's EV_* flags."""
    if not (math.isfinite(t_s) and st.ingest(s, meas[0:3], meas[3:6], meas[6:9], meas[9:12])):
        n[st.N_NAN_REJECTS] += 1
        n[st.N_TICK] += 1
        return st.EV_MEAS_REJECTED
    vid = i + 1
    peer = 2 - i
    r = no_ref
    ok = False
    j = 0
    k = 0
    if n[st.N_TICK] % n[st.N_RATIO] == 0:
        k = n[st.N_TICK] // n[st.N_RATIO]
        if vid == 1:
            evaluate(t_s, traj_initial, traj_table, orbit_radius, ref)
            r = ref
        j = bus_slot(slots_i, peer, k - 1, delay)
        ok = j >= 0 and slot_valid(slots_f[peer - 1, j], slots_i[peer - 1, j])
        if j < 0:
            j = 0
    f = slots_f[peer - 1, j]
    flags = st.tick_body(s, p, n, r, ok, f[F_XI : F_XI + 4], f[F_XI_DOT : F_XI_DOT + 4], f[F_U_T : F_U_T + 4],
                         f[F_SIZE : F_SIZE + 3])  # fmt: skip
    if flags & st.EV_POSITION:
        bus_publish(slots_f, slots_i, vid, k, t_s, s[st.S_XI : st.S_XI + 4], s[st.S_XI_DOT : st.S_XI_DOT + 4],
                    s[st.S_U_T : st.S_U_T + 4], s[st.S_FORMATION_SIZE : st.S_FORMATION_SIZE + 3], loss, draws,
                    draw_next, lost)  # fmt: skip
    return flags & ~st.EV_POSITION


@njit(cache=True)
def run_ticks(
    ctl: np.ndarray,
    stack1: tuple[np.ndarray, np.ndarray, np.ndarray],
    stack2: tuple[np.ndarray, np.ndarray, np.ndarray],
    traj: tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray],
    plant: tuple[np.ndarray, ...],
    plant_dt: float,
    w_max: float,
    ideal: bool,
    wind_block: np.ndarray,
    has_wind: bool,
    meas: np.ndarray,
    errors: bool,
    truth: np.ndarray,
    errors1: tuple,
    errors2: tuple,
    bus: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    delay: int,
    loss: float,
    plant_rows: np.ndarray,
    rows1: np.ndarray,
    rows2: np.ndarray,
    event_t: np.ndarray,
) -> None:
    """Run ticks from ctl[K_TICK] until a reason to return (R_* bits in ctl[K_REASON]); see the module.

    ``plant``: y, w_cmd, prm, diag, cmd_ring, w_applied, clock, accum (Plant's arrays); ``traj``: vehicle 1's
    reference table (Trajectory's initial, table, orbit radius) and two (5, 3) buffers (its sample, zeros);
    ``errors1/2``: each vehicle's MeasurementErrors arrays (history, last, bias, noise, sigma, draws, zero,
    out) and its a, b; ``bus``: the bus's slots_f, slots_i, draws, draw_next, lost_counts. ``event_t[0]``:
    the measurement time of the last tick (the time a rejected measurement is logged with)."""
    y, w_cmd, prm, diag, cmd_ring, w_applied, clock, accum = plant
    traj_initial, traj_table, orbit_radius, ref, no_ref = traj
    slots_f, slots_i, draws, draw_next, lost = bus
    n_ticks = ctl[K_N_TICKS]
    ctl[K_REASON] = 0
    while True:
        tick = ctl[K_TICK]
        # the draws this tick uses must be there (Python draws them, in the order the per-tick path does)
        need = has_wind and tick < n_ticks and tick >= ctl[K_WIND_K0] + WIND_BLOCK
        need = need or (errors and tick > 0 and tick >= ctl[K_MEAS_K0] + MEAS_BLOCK)
        need = need or (loss > 0 and (draw_next[0] == draws.shape[1] or draw_next[1] == draws.shape[1]))
        if need:
            ctl[K_REASON] = R_DRAWS
            return
        t_s = accum[A_T]
        event_t[0] = t_s
        for i in range(2):
            s, p, n = stack1 if i == 0 else stack2
            m = meas[i]
            if errors:
                dyn.read_vehicle(y, i, truth[0:3], truth[3:6], truth[6:9], truth[9:12])
                history, last, bias, noise, sigma, mdraws, zero, out, a, b = errors1 if i == 0 else errors2
                tick_estimate(history, last, clock[C_TICKS], ctl[K_MEAS_K0], truth, bias, noise, a, b, sigma, mdraws,
                              zero, out)  # fmt: skip
                m[:] = out
            else:
                dyn.read_vehicle(y, i, m[0:3], m[3:6], m[6:9], m[9:12])
            ev = _stack(i, s, p, n, t_s, m, ref, no_ref, traj_initial, traj_table, orbit_radius, slots_f, slots_i,
                        delay, loss, draws, draw_next, lost)  # fmt: skip
            ctl[K_EVENTS1 + i] = ev
            if ev:
                ctl[K_REASON] |= R_EVENTS
            dyn.commands_to_speeds(s[st.S_MOTORS : st.S_MOTORS + 4], w_cmd, i, w_max, ideal)
        row = ctl[K_ROW]
        if tick % ctl[K_LOG_EVERY] == 0 and row < ctl[K_N_LOG]:
            plant_log_row(y, diag, prm, accum, plant_rows[row])
            st.log_row(stack1[0], rows1[row])
            st.log_row(stack2[0], rows2[row])
            ctl[K_ROW] = row + 1
        if tick == n_ticks:
            ctl[K_REASON] |= R_DONE
            return
        if tick == ctl[K_RELEASE_TICK]:  # Plant.release_payload
            prm[dyn.P_RELEASED] = 1.0
            dyn.rk4_steps(y, w_cmd, prm, plant_dt, 0, diag)
        wind = wind_block[clock[C_TICKS] - ctl[K_WIND_K0]] if has_wind else wind_block[0]
        status = advance(y, w_cmd, prm, plant_dt, ctl[K_SUBSTEPS], diag, cmd_ring, w_applied, wind, has_wind, clock,
                         accum)  # fmt: skip
        if status != dyn.STATUS_OK:
            ctl[K_STATUS] = status
            ctl[K_REASON] |= R_FAULT
            return
        ctl[K_TICK] = tick + 1
        every = ctl[K_PROGRESS_EVERY]
        if every > 0 and tick % every == 0:
            ctl[K_REASON] |= R_PROGRESS
        if ctl[K_REASON] != 0:
            return


invalidate_on_change(__name__)  # the njit functions above compile in other modules: see ground.kernel_cache
