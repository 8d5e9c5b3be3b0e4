"""Figures of a run, the analogues of the paper's Figures 6-12, drawn headless (Agg) into PNG files.

Positions are NED; the plots show altitude as -z so "up" is up. Angles are plotted in degrees.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display: runs on CI and over SSH

import matplotlib.pyplot as plt  # noqa: E402  (after the backend choice)
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ycable.outputs.result import RunResult  # noqa: E402

DPI = 110
SIDE_BY_SIDE_FIGSIZE_IN = (14.0, 6.5)
TALL_FIGSIZE_IN = (10.0, 9.0)
UDE_FIGSIZE_IN = (13.0, 9.0)
SWEEP_FIGSIZE_IN = (10.0, 8.0)
LINE_WIDTH = 1.2
REF_STYLE = {"color": "k", "linestyle": "--", "linewidth": 1.0}
WALL_STYLE = {"color": "0.3", "linewidth": 2.0}
Q1_COLOR = "tab:blue"
Q2_COLOR = "tab:orange"
PAYLOAD_COLOR = "tab:green"
SLACK_COLOR = "tab:red"
MARKER_SIZE = 30
SLACK_MARKER_SIZE = 8
LEGEND_FONTSIZE = "small"
TICK_FONTSIZE_3D = "small"
LABEL_PAD_3D = 8

MIN_VIEW_SPAN_M = 1.0  # smallest axis extent of the 3-D and top views
MIN_SPAN_FRACTION = 0.25  # ... and at least this fraction of the longest axis
AXIS_MARGIN = 0.05  # relative padding around the trajectory data
ELONGATED_RATIO = 2.0  # top view wider than this (x/y): stack the panels instead of side by side
STACKED_WIDTH_IN = 12.0
STACKED_3D_HEIGHT_IN = 4.5
STACKED_EXTRA_HEIGHT_IN = 1.2  # title, tick labels and x label of the top view
# smallest y-axis spans: below these a signal is numerical noise, not worth an axis of 1e-15
MIN_SPAN_DEG = 0.5
MIN_SPAN_M = 1e-3
MIN_SPAN_N = 0.05
MIN_SPAN_ACCEL = 0.02  # m/s^2 and rad/s^2

FIG_TRAJECTORY = "fig_trajectory.png"
FIG_FORMATION = "fig_formation.png"
FIG_SWING = "fig_swing.png"
FIG_UDE = "fig_ude.png"
FIG_SWEEP = "fig12_sweep.png"

TRANSLATIONAL_AXES = ("x", "y", "z")
ROTATIONAL_CHANNELS = ("psi", "phi", "theta")
GREEK = {"psi": "ψ", "phi": "φ", "theta": "θ"}


def _deg(values: np.ndarray) -> np.ndarray:
    return np.degrees(values)


def _finish(fig: Figure, path: Path) -> Path:
    """Save and close (pyplot keeps figures alive otherwise and leaks memory in sweeps)."""
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _wall_points(wall: Any) -> np.ndarray:
    """A Wall(name, points), a (name, points) pair or a bare point list -> (n, 2) array."""
    points = getattr(wall, "points", None)
    if points is None:
        points = wall[1] if len(wall) == 2 and isinstance(wall[0], str) else wall
    return np.asarray(points, dtype=float).reshape(-1, 2)


def _wall_name(wall: Any, index: int) -> str:
    name = getattr(wall, "name", None)
    if name is None and len(wall) == 2 and isinstance(wall[0], str):
        name = wall[0]
    return str(name) if name else f"wall {index + 1}"


def vehicle2_reference(res: RunResult) -> np.ndarray:
    """Vehicle 2's global reference (30): xi_1d + Delta_d, from the logged reference, shape (n, 3)."""
    L = res.col("L_d_m")
    d = res.col("ref_yaw_rad")
    return np.stack([res.col("ref_x_m") + L * np.sin(d), res.col("ref_y_m") - L * np.cos(d), res.col("ref_z_m")], 1)


def _xyz(res: RunResult, prefix: str) -> np.ndarray:
    return np.stack([res.col(f"{prefix}_{a}_m") for a in TRANSLATIONAL_AXES], axis=1)


def _padded_extent(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (lo, hi) around ``pts`` with a readable minimum span and a margin.

    A hover run has no extent along x; without the floor its axis would collapse to a sliver.
    """
    lo = np.nanmin(pts, axis=0)
    hi = np.nanmax(pts, axis=0)
    span = hi - lo
    span = np.maximum(span, max(float(np.max(span)) * MIN_SPAN_FRACTION, MIN_VIEW_SPAN_M)) * (1 + 2 * AXIS_MARGIN)
    centre = 0.5 * (lo + hi)
    return centre - 0.5 * span, centre + 0.5 * span


def _set_equal_3d(ax: Any, pts: np.ndarray) -> None:
    """Equal scale on all three axes (1 m looks like 1 m everywhere), each axis at least a readable span."""
    lo, hi = _padded_extent(pts)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo))


def _floor_ylim(ax: Any, min_span: float) -> None:
    """Widen a y axis to at least ``min_span`` so rounding noise (1e-15) is drawn as the flat line it is."""
    lo, hi = ax.get_ylim()
    if hi - lo < min_span:
        centre = 0.5 * (lo + hi)
        ax.set_ylim(centre - 0.5 * min_span, centre + 0.5 * min_span)


def fig_trajectory(res: RunResult, path: Path, walls: Iterable[Any] = ()) -> Path:
    """3-D trajectories of both vehicles, the payload and the references, plus a top view with walls."""
    walls_in = list(walls)
    p1, p2, pp = _xyz(res, "q1"), _xyz(res, "q2"), _xyz(res, "payload")
    r1, r2 = _xyz(res, "ref"), vehicle2_reference(res)
    tracks = [
        (p1, "quadrotor 1", {"color": Q1_COLOR}),
        (p2, "quadrotor 2", {"color": Q2_COLOR}),
        (pp, "payload", {"color": PAYLOAD_COLOR}),
        (r1, "reference 1", REF_STYLE),
        (r2, "reference 2", {**REF_STYLE, "color": "0.45"}),
    ]
    wall_pts = [_wall_points(w) for w in walls_in]
    wall_names = [_wall_name(w, i) for i, w in enumerate(walls_in)]
    xy_lo, xy_hi = _padded_extent(np.concatenate([p1[:, :2], p2[:, :2], pp[:, :2], *wall_pts]))
    xy_span = xy_hi - xy_lo
    if xy_span[0] / xy_span[1] > ELONGATED_RATIO:  # a long corridor: 3-D view above a full-width top view
        top_height = STACKED_WIDTH_IN * xy_span[1] / xy_span[0] + STACKED_EXTRA_HEIGHT_IN
        fig = plt.figure(figsize=(STACKED_WIDTH_IN, STACKED_3D_HEIGHT_IN + top_height), layout="constrained")
        grid = fig.add_gridspec(2, 1, height_ratios=(STACKED_3D_HEIGHT_IN, top_height))
    else:
        fig = plt.figure(figsize=SIDE_BY_SIDE_FIGSIZE_IN, layout="constrained")
        grid = fig.add_gridspec(1, 2)
    ax3 = fig.add_subplot(grid[0], projection="3d")
    for pts, label, style in tracks:
        ax3.plot(pts[:, 0], pts[:, 1], -pts[:, 2], label=label, **{"linewidth": LINE_WIDTH, **style})
    for pts, _, style in tracks[:3]:
        ax3.scatter(*pts[0, :2], -pts[0, 2], marker="o", s=MARKER_SIZE, color=style["color"])
        ax3.scatter(*pts[-1, :2], -pts[-1, 2], marker="x", s=MARKER_SIZE, color=style["color"])
    _set_equal_3d(ax3, np.concatenate([p1, p2, pp]) * np.array([1.0, 1.0, -1.0]))
    ax3.invert_yaxis()  # NED seen from above: x north, y east to the right of north
    ax3.set_xlabel("x north [m]", labelpad=LABEL_PAD_3D)
    ax3.set_ylabel("y east [m]", labelpad=LABEL_PAD_3D)
    ax3.set_zlabel("altitude -z [m]", labelpad=LABEL_PAD_3D)
    ax3.tick_params(labelsize=TICK_FONTSIZE_3D)
    ax3.set_title("3-D trajectories (o start, x end)")
    ax3.legend(loc="upper left", fontsize=LEGEND_FONTSIZE)

    ax = fig.add_subplot(grid[1])
    for pts, name in zip(wall_pts, wall_names, strict=True):
        ax.plot(pts[:, 0], pts[:, 1], label=f"wall: {name}", **WALL_STYLE)
    for pts, label, style in tracks:
        ax.plot(pts[:, 0], pts[:, 1], label=label, **{"linewidth": LINE_WIDTH, **style})
    for pts, _, style in tracks[:3]:
        ax.scatter(pts[0, 0], pts[0, 1], marker="o", s=MARKER_SIZE, color=style["color"])
        ax.scatter(pts[-1, 0], pts[-1, 1], marker="x", s=MARKER_SIZE, color=style["color"])
    ax.set_xlim(xy_lo[0], xy_hi[0])
    ax.set_ylim(xy_hi[1], xy_lo[1])  # inverted: looking down on NED, y (east) points down when x (north) points right
    ax.set_aspect(
        "equal", adjustable="box"
    )  # true distances to the walls  # looking down on NED: y (east) points down the page when x (north) points right
    ax.set_xlabel("x north [m]")
    ax.set_ylabel("y east [m]")
    ax.set_title("Top view (from above)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=LEGEND_FONTSIZE, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _finish(fig, path)


def fig_formation(res: RunResult, path: Path) -> Path:
    """Formation size L against L_d, the size error L - L_d and both yaw angles against the reference."""
    t = res.col("t_s")
    fig, axes = plt.subplots(3, 1, figsize=TALL_FIGSIZE_IN, sharex=True, layout="constrained")
    ax = axes[0]
    ax.plot(t, res.col("L_m"), label="L", linewidth=LINE_WIDTH)
    ax.plot(t, res.col("L_d_m"), label="L_d", **REF_STYLE)
    ax.set_ylabel("formation size [m]")
    ax.set_title("Formation size L and desired L_d")
    _floor_ylim(ax, MIN_SPAN_M)
    ax = axes[1]
    ax.plot(t, res.col("L_m") - res.col("L_d_m"), label="L - L_d", linewidth=LINE_WIDTH, color="tab:purple")
    ax.axhline(0.0, **REF_STYLE)
    ax.set_ylabel("size error [m]")
    _floor_ylim(ax, MIN_SPAN_M)
    ax.set_title("Formation size error L - L_d")
    ax = axes[2]
    ax.plot(t, _deg(res.col("q1_yaw_rad")), label="ψ1 (quadrotor 1)", color=Q1_COLOR, linewidth=LINE_WIDTH)
    ax.plot(t, _deg(res.col("q2_yaw_rad")), label="ψ2 (quadrotor 2)", color=Q2_COLOR, linewidth=LINE_WIDTH)
    ax.plot(t, _deg(res.col("ref_yaw_rad")), label="δ_d (reference)", **REF_STYLE)
    ax.set_ylabel("yaw [deg]")
    _floor_ylim(ax, MIN_SPAN_DEG)
    ax.set_title("Yaw angles against the desired formation yaw")
    ax.set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=LEGEND_FONTSIZE, loc="best")
    return _finish(fig, path)


def fig_swing(res: RunResult, path: Path) -> Path:
    """Payload swing angles alpha, beta and cable tension, with slack samples marked."""
    t = res.col("t_s")
    slack = res.col("slack") > 0.5 if "slack" in res.columns else np.zeros(t.shape, bool)
    n_slack = int(np.count_nonzero(slack))
    series = [
        (_deg(res.col("alpha_rad")), "α [deg]", "Forward-backward swing angle α", MIN_SPAN_DEG),
        (_deg(res.col("beta_rad")), "β [deg]", "Lateral swing angle β", MIN_SPAN_DEG),
        (res.col("tension_n"), "tension [N]", "Cable tension T_p", MIN_SPAN_N),
    ]
    fig, axes = plt.subplots(3, 1, figsize=TALL_FIGSIZE_IN, sharex=True, layout="constrained")
    for ax, (y, ylabel, title, min_span) in zip(axes, series, strict=True):
        ax.plot(t, y, linewidth=LINE_WIDTH, label=ylabel.split(" ")[0])
        if n_slack:
            ax.scatter(
                t[slack], y[slack], s=SLACK_MARKER_SIZE, color=SLACK_COLOR, zorder=3, label=f"slack ({n_slack} samples)"
            )
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        _floor_ylim(ax, min_span)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=LEGEND_FONTSIZE, loc="best")
    if n_slack:
        axes[2].axhline(0.0, **REF_STYLE)  # slack is T_p = 0
    else:
        axes[2].set_title("Cable tension T_p (no slack samples)")
    axes[2].set_xlabel("time [s]")
    return _finish(fig, path)


def _fhat_col(columns: Sequence[str], vehicle: int, channel: str) -> str:
    """The estimate column of a channel, whatever its unit suffix."""
    prefix = f"q{vehicle}_fhat_{channel}_"
    for c in columns:
        if c.startswith(prefix):
            return c
    raise KeyError(prefix)


UNIT_LABELS = {"m_s2": "m/s²", "rad_s2": "rad/s²"}


def _unit_label(column: str, channel: str) -> str:
    """``q1_fhat_psi_rad_s2`` -> ``rad/s²``."""
    unit = column.split(f"_{channel}_", 1)[1]
    return UNIT_LABELS.get(unit, unit)


def fig_ude(res: RunResult, path: Path) -> Path:
    """UDE estimates against the true disturbance (x, y, z) and the psi/phi/theta estimates of both vehicles."""
    t = res.col("t_s")
    fig, axes = plt.subplots(3, 2, figsize=UDE_FIGSIZE_IN, sharex=True, layout="constrained")
    for row, axis in enumerate(TRANSLATIONAL_AXES):
        ax = axes[row, 0]
        for v, color in ((1, Q1_COLOR), (2, Q2_COLOR)):
            ax.plot(t, res.col(_fhat_col(res.columns, v, axis)), color=color, linewidth=LINE_WIDTH, label=f"f̂ q{v}")
            ax.plot(
                t,
                res.col(f"q{v}_ftrue_{axis}_m_s2"),
                color=color,
                linestyle=":",
                linewidth=LINE_WIDTH,
                label=f"true q{v}",
            )
        ax.set_ylabel(f"{axis} [m/s²]")
        ax.set_title(f"{axis} channel: UDE estimate vs true (cable + drag)/m")
    for row, channel in enumerate(ROTATIONAL_CHANNELS):
        ax = axes[row, 1]
        col1 = _fhat_col(res.columns, 1, channel)
        for v, color in ((1, Q1_COLOR), (2, Q2_COLOR)):
            ax.plot(t, res.col(_fhat_col(res.columns, v, channel)), color=color, linewidth=LINE_WIDTH, label=f"f̂ q{v}")
        ax.set_ylabel(f"{GREEK[channel]} [{_unit_label(col1, channel)}]")
        ax.set_title(f"{GREEK[channel]} channel: UDE estimate")
    for ax in axes.flat:
        _floor_ylim(ax, MIN_SPAN_ACCEL)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=LEGEND_FONTSIZE, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    return _finish(fig, path)


def draw_all(result: RunResult, out_dir: str | Path, walls: Iterable[Any] = ()) -> list[Path]:
    """Draw the four run figures into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        fig_trajectory(result, out / FIG_TRAJECTORY, walls=list(walls)),
        fig_formation(result, out / FIG_FORMATION),
        fig_swing(result, out / FIG_SWING),
        fig_ude(result, out / FIG_UDE),
    ]


def fig_sweep(cases: Sequence[tuple[str, RunResult]], path: str | Path) -> Path:
    """Figure 12: L against L_d for every case (top), and every case's q1 y-estimate against the truth (bottom)."""
    path = Path(path)
    fig, axes = plt.subplots(2, 1, figsize=SWEEP_FIGSIZE_IN, sharex=True, layout="constrained")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    y_col = "q1_fhat_y_m_s2"
    for k, (label, res) in enumerate(cases):
        color = colors[k % len(colors)]
        t = res.col("t_s")
        axes[0].plot(t, res.col("L_m"), color=color, linewidth=LINE_WIDTH, label=label)
        axes[1].plot(t, res.col(y_col), color=color, linewidth=LINE_WIDTH, label=f"f̂ {label}")
        axes[1].plot(
            t, res.col("q1_ftrue_y_m_s2"), color=color, linestyle=":", linewidth=LINE_WIDTH, label=f"true {label}"
        )
    if cases:
        first = cases[0][1]
        axes[0].plot(first.col("t_s"), first.col("L_d_m"), label="L_d", **REF_STYLE)
    axes[0].set_ylabel("formation size [m]")
    axes[0].set_title("Formation size L against L_d for each case")
    axes[1].set_ylabel("y disturbance [m/s²]")
    axes[1].set_title("Quadrotor 1 y channel: UDE estimate (solid) vs true disturbance (dotted)")
    axes[1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=LEGEND_FONTSIZE, loc="best", ncol=2)
    return _finish(fig, path)
