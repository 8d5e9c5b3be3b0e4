"""What PX4's own logs say about a ``ycable sitl --px4`` run: a summary for summary.json and one figure.

Each PX4 instance writes a ULog (SDLOG_MODE 1: from arming to disarming or shutdown) in its rootfs; the
launcher copies them to ``vehicle<N>_<k>.ulg``. They are read with pyulog. Their timestamps are PX4's
lockstep clock, which is the plant's simulated time (HIL_SENSOR ``time_usec``): the same clock as the
plant's rows, so PX4's view and the plant's truth line up without any mapping.

The summary per vehicle: the logged span, the navigation states PX4 went through (with the time it
entered each), whether a failsafe was ever active, PX4's hover-thrust estimate at the start and at the end
of OFFBOARD (the payload's share shows in it), and PX4's own position estimate's error against the plant's
truth (``vehicle_local_position`` minus the plant's rows, same clock; in the motion-capture frame the two
frames are one, with GPS the EKF's origin is its first fix, so there the offset at the first sample is
removed and what remains is the estimate's drift). PX4's own ``vehicle_local_position_groundtruth`` is not
used: simulator_mavlink projects it about the vehicle's first position, not about the plant's origin.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

TOPICS = ["vehicle_status", "hover_thrust_estimate", "vehicle_local_position", "vehicle_thrust_setpoint"]
NAV_STATES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO.MISSION", 4: "AUTO.LOITER", 5: "AUTO.RTL",
              10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STAB", 17: "AUTO.TAKEOFF",
              18: "AUTO.LAND", 19: "AUTO.FOLLOW_TARGET", 20: "AUTO.PRECLAND", 21: "ORBIT"}  # fmt: skip
NAV_OFFBOARD = 14


def _data(ulog: Any, name: str) -> dict[str, np.ndarray] | None:
    try:
        return ulog.get_dataset(name).data
    except (KeyError, IndexError, ValueError):
        return None


def read(path: Path) -> Any:
    from pyulog import ULog  # imported here: only PX4 runs need it

    return ULog(str(path), TOPICS)


Truth = tuple[np.ndarray, np.ndarray]  # plant times [s], positions (n, 3) NED [m]


def estimate_error(ulog: Any, truth: Truth, same_frame: bool) -> tuple[np.ndarray, np.ndarray] | None:
    """Times [s] and |PX4's local position - the plant's truth| [m] at PX4's estimate's samples (module
    docstring: without ``same_frame`` the offset at the first sample is removed)."""
    est = _data(ulog, "vehicle_local_position")
    tt, pos = truth
    if est is None or tt.size < 2:
        return None
    t = est["timestamp"] * 1e-6
    valid = (est["xy_valid"] > 0) & (est["z_valid"] > 0)  # before EKF2 has a position its output is not one
    keep = (t >= tt[0]) & (t <= tt[-1]) & valid
    if not keep.any():
        return None
    d = np.stack([est[a][keep] - np.interp(t[keep], tt, pos[:, k]) for k, a in enumerate("xyz")], axis=1)
    if not same_frame:
        d -= d[0]
    return t[keep], np.linalg.norm(d, axis=1)


def summary(path: Path, truth: Truth | None = None, same_frame: bool = True) -> dict[str, object]:
    """The per-vehicle summary of the module docstring (JSON-ready)."""
    ulog = read(path)
    out: dict[str, object] = {
        "file": path.name,
        "span_s": round((ulog.last_timestamp - ulog.start_timestamp) * 1e-6, 3),
    }
    vs = _data(ulog, "vehicle_status")
    if vs is not None:
        nav, t = vs["nav_state"], vs["timestamp"] * 1e-6
        changes = [0, *np.flatnonzero(np.diff(nav)) + 1]
        out["nav_states"] = [[round(float(t[i]), 3), NAV_STATES.get(int(nav[i]), str(int(nav[i])))] for i in changes]
        out["failsafe_ever"] = bool(vs["failsafe"].any())
        offboard = nav == NAV_OFFBOARD
        h = _data(ulog, "hover_thrust_estimate")
        if h is not None and offboard.any():
            t0, t1 = float(t[offboard][0]), float(t[offboard][-1])
            ht, hv = h["timestamp"] * 1e-6, h["hover_thrust"]
            out["hover_thrust_estimate"] = {"offboard_start": round(float(np.interp(t0, ht, hv)), 4),
                                            "offboard_end": round(float(np.interp(t1, ht, hv)), 4)}  # fmt: skip
    err = None if truth is None else estimate_error(ulog, truth, same_frame)
    if err is not None:
        out["estimate_error_m"] = {
            "max": round(float(err[1].max()), 4),
            "rms": round(float(np.sqrt(np.mean(err[1] ** 2))), 4),
        }
    return out


def fig_px4(ulogs: list[Path], path: Path, truths: list[Truth] | None = None, same_frame: bool = True) -> Path:
    """PX4's own view of the flight, per vehicle: its navigation state, its collective thrust setpoint with its
    hover-thrust estimate, and its position estimate's error against the simulator's truth."""
    from ycable.outputs import plots

    fig, axes = plots.plt.subplots(3, 1, figsize=plots.TALL_FIGSIZE_IN, sharex=True)
    for i, p in enumerate(ulogs):
        ulog = read(p)
        color = (plots.Q1_COLOR, plots.Q2_COLOR)[i % 2]
        label = f"vehicle {i + 1}"
        vs = _data(ulog, "vehicle_status")
        if vs is not None:
            axes[0].step(vs["timestamp"] * 1e-6, vs["nav_state"], where="post", color=color, label=label)
        ts = _data(ulog, "vehicle_thrust_setpoint")
        if ts is not None:
            axes[1].plot(ts["timestamp"] * 1e-6, -ts["xyz[2]"], color=color, lw=0.6, label=f"{label}: thrust setpoint")
        h = _data(ulog, "hover_thrust_estimate")
        if h is not None:
            axes[1].plot(
                h["timestamp"] * 1e-6, h["hover_thrust"], color=color, ls="--", label=f"{label}: hover estimate"
            )
        err = None if truths is None else estimate_error(ulog, truths[i], same_frame)
        if err is not None:
            axes[2].plot(err[0], err[1] * 100.0, color=color, lw=0.8, label=label)
    axes[0].set_ylabel("nav_state")
    axes[0].set_yticks(sorted(NAV_STATES), [NAV_STATES[k] for k in sorted(NAV_STATES)], fontsize="x-small")
    axes[0].set_ylim(2.5, 18.5)
    axes[1].set_ylabel("collective thrust [-]")
    axes[2].set_ylabel("|EKF2 - plant truth| [cm]")
    axes[2].set_xlabel("PX4 time = simulated time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=plots.LEGEND_FONTSIZE, loc="upper right")
    fig.suptitle("PX4's own logs (ULog)")
    return plots._finish(fig, path)  # noqa: SLF001  (the shared save of every figure)


def run_ulogs(run_dir: Path) -> list[Path]:
    """A ``--px4`` run folder's ULogs, one per vehicle (its first: PX4 starts a new one at each arming)."""
    found = []
    for i in (1, 2):
        logs = sorted(run_dir.glob(f"vehicle{i}_*.ulg"))
        if logs:
            found.append(logs[0])
    return found


def plant_truths(run_dir: Path) -> list[Truth] | None:
    """Both vehicles' true positions from the plant's rows (PX4's clock), or None without them."""
    path = run_dir / "plant_rows.npy"
    if not path.exists():
        return None
    rows = np.load(path)
    return [(rows[:, 0], rows[:, 1:4]), (rows[:, 0], rows[:, 4:7])]  # ground.log_rows: t, pos1, pos2, ...


def draw_run(run_dir: Path, same_frame: bool = True) -> Path | None:
    """fig_px4.png of a ``--px4`` run folder; None if it holds no ULog."""
    ulogs = run_ulogs(run_dir)
    if not ulogs:
        return None
    return fig_px4(ulogs, run_dir / "fig_px4.png", plant_truths(run_dir), same_frame)
