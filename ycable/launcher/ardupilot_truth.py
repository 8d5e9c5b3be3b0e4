"""The truth of a flight on ArduCopter SITL's own physics, from its dataflash logs, against the controllers' rows.

SITL logs its simulated state at loop rate as ``SIM2`` (libraries/SITL/SIM_Aircraft.cpp: PN, PE, PD, doubles,
metres from the instance's own home; TimeUS on the instance's boot clock). The two instances boot at different
times, so their clocks are joined through the one clock both controllers share (one ``ycable offboard``
process): each controller row holds the boot time of the position it used and the controller time it used it
at; ``controller time - boot time`` is the clock offset plus a latency, and its minimum over the rows is the
offset with the least latency (the same bias for both vehicles: it cancels in the relative position).
Vehicle 2's positions are moved into vehicle 1's home frame by its home's offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink import DFReader

from flightstack.offboard_supervisor import Phase
from flightstack.trajectory import Trajectory
from ground.geodesy import ned_from_geodetic
from ground.reference import CH_L
from ycable.offboard.recorder import PHASES, load_rows

ENGAGED = PHASES.index(Phase.ENGAGED)


@dataclass
class SimTrack:
    boot_s: np.ndarray  # the instance's boot clock
    pos_ned_m: np.ndarray  # (n, 3) about its own home


def sim_track(logs: list[Path]) -> SimTrack:
    """Every SIM2 sample of an instance's dataflash logs (one boot: the logs of that run), in time order."""
    t, p = [], []
    for path in logs:
        log = DFReader.DFReader_binary(str(path))
        while (m := log.recv_match(type="SIM2")) is not None:
            t.append(m.TimeUS * 1e-6)
            p.append((m.PN, m.PE, m.PD))
    if not t:
        raise ValueError(f"no SIM2 samples in {', '.join(map(str, logs)) or 'no logs'}")
    order = np.argsort(t)
    return SimTrack(np.asarray(t)[order], np.asarray(p)[order])


def clock_offset_s(rows: np.ndarray) -> float:
    """Controller time minus the vehicle's boot time, at the least latency over the rows (module docstring)."""
    ok = np.isfinite(rows[:, 0]) & np.isfinite(rows[:, 1])
    return float(np.min(rows[ok, 1] - rows[ok, 0]))


@dataclass
class TruthFigures:
    t_mission_s: np.ndarray
    L_true_m: np.ndarray
    L_d_m: np.ndarray
    height_m: np.ndarray  # (n, 2) each vehicle's height above its home
    figures: dict[str, float]


def formation_truth(
    out: Path, tracks: list[SimTrack], homes: list[tuple[float, float, float]], reference: Trajectory,
    after_s: float = 10.0,
) -> TruthFigures:  # fmt: skip
    """Formation size from the simulator's truth over vehicle 1's mission, against L_d; figures after ``after_s``."""
    rows = [load_rows(out, i) for i in (1, 2)]
    off = [clock_offset_s(r) for r in rows]
    lead = rows[0]
    flying = (lead[:, 3] == ENGAGED) & (lead[:, 2] > 0) & np.isfinite(lead[:, 0])
    if not flying.any():
        raise ValueError("vehicle 1 never flew the mission")
    t_ctl = lead[flying, 1]
    mission = lead[flying, 2]
    p = []
    for i, tr in enumerate(tracks):
        boot = t_ctl - off[i]
        if boot[0] < tr.boot_s[0] or boot[-1] > tr.boot_s[-1]:
            raise ValueError(f"vehicle {i + 1}'s SIM2 samples do not cover the mission")
        pos = np.stack([np.interp(boot, tr.boot_s, tr.pos_ned_m[:, a]) for a in range(3)], axis=1)
        pos += np.asarray(ned_from_geodetic(*homes[i], *homes[0]))
        p.append(pos)
    L = np.linalg.norm(p[0] - p[1], axis=1)
    L_d = np.array([float(reference.sample(float(t))[CH_L, 0]) for t in mission])
    height = np.stack([-(p[i][:, 2] - ned_from_geodetic(*homes[i], *homes[0])[2]) for i in (0, 1)], axis=1)
    late = mission >= after_s
    err = np.abs(L - L_d)
    figures = {
        "formation_size_error_max_after_m": float(err[late].max()) if late.any() else float("nan"),
        "formation_size_error_mean_after_m": float(err[late].mean()) if late.any() else float("nan"),
        "mission_flown_s": float(mission[-1]),
        "min_height_m": float(height.min()),
        "clock_offsets_s": off,  # type: ignore[dict-item]
    }
    return TruthFigures(mission, L, L_d, height, figures)


def hold_after(track: SimTrack, from_boot_s: float, seconds: float) -> dict[str, float]:
    """How the vehicle's height changed over ``seconds`` after ``from_boot_s`` (the hand-back): min, max, drop."""
    keep = (track.boot_s >= from_boot_s) & (track.boot_s <= from_boot_s + seconds)
    if not keep.any():
        raise ValueError("no SIM2 samples after the hand-back")
    h = -track.pos_ned_m[keep, 2]
    return {"height_at_hand_back_m": float(h[0]), "height_min_m": float(h.min()), "height_max_m": float(h.max()),
            "height_change_m": float(h[-1] - h[0]), "seconds": float(track.boot_s[keep][-1] - from_boot_s)}  # fmt: skip
