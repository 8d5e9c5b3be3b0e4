"""A campaign's figures: error distributions by case, and error against the drawn wind and mass error.

Read from the table alone (``table.parquet``), so they can be redrawn from any results folder."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

ERRORS = (
    ("steady_formation_size_error_max_m", "formation-size error, steady max [m]"),
    ("steady_position_error_max_m", "position error, steady max [m]"),
)
THRESHOLD_M = 0.05  # the 5 cm line of the campaign's questions (docs/robustness.md)


def _col(t: pa.Table, name: str) -> np.ndarray:
    if name not in t.column_names:
        return np.full(t.num_rows, math.nan)
    return np.array([math.nan if v is None else v for v in t.column(name).to_pylist()], dtype=float)


def _cases(t: pa.Table) -> list[str]:
    seen: list[str] = []
    for c in t.column("case").to_pylist():
        if c not in seen:
            seen.append(c)
    return seen


def wind_intensity(t: pa.Table) -> tuple[np.ndarray, str] | None:
    """The drawn wind of each run: |mean| + the turbulence's sigma_u scale (W20 / 10 is sigma_w)."""
    if "draw.wind.speed_m_s" in t.column_names:
        return _col(t, "draw.wind.speed_m_s"), "mean wind speed [m/s]"
    mean = [f"draw.wind.mean_ned_m_s[{j}]" for j in range(3)]
    if any(m in t.column_names for m in mean):
        speed = np.sqrt(sum(np.nan_to_num(_col(t, m)) ** 2 for m in mean))
        return speed, "mean wind speed [m/s]"
    if "draw.wind.w20_m_s" in t.column_names:
        return _col(t, "draw.wind.w20_m_s"), "turbulence W20 [m/s]"
    return None


def plot_campaign(t: pa.Table, out_dir: Path) -> list[Path]:
    paths = [_distributions(t, out_dir)]
    wind = wind_intensity(t)
    if wind is not None:
        paths.append(_against(t, wind[0], wind[1], out_dir / "error_vs_wind.png"))
    if "draw.mismatch.payload_mass" in t.column_names:
        err = _col(t, "draw.mismatch.payload_mass") - 1.0
        paths.append(_against(t, err * 100, "payload-mass error [%]", out_dir / "error_vs_payload_mass.png"))
    return paths


def _distributions(t: pa.Table, out_dir: Path) -> Path:
    cases = _cases(t)
    case = np.array(t.column("case").to_pylist())
    fig, axes = plt.subplots(1, len(ERRORS), figsize=(5 * len(ERRORS), 4), squeeze=False)
    for ax, (name, label) in zip(axes[0], ERRORS, strict=True):
        v = _col(t, name)
        data = [v[(case == c) & np.isfinite(v)] for c in cases]
        ax.boxplot(data, tick_labels=cases, whis=(5, 95), showfliers=True, flierprops={"markersize": 2})
        ax.axhline(THRESHOLD_M, color="r", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.set_title(f"{label.split(',')[0]} by case (n = {len(data[0])} seeds)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = out_dir / "errors_by_case.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _against(t: pa.Table, x: np.ndarray, xlabel: str, path: Path) -> Path:
    cases = _cases(t)
    case = np.array(t.column("case").to_pylist())
    fig, axes = plt.subplots(1, len(ERRORS), figsize=(5 * len(ERRORS), 4), squeeze=False)
    for ax, (name, label) in zip(axes[0], ERRORS, strict=True):
        v = _col(t, name)
        for c in cases:
            m = (case == c) & np.isfinite(v)
            ax.scatter(x[m], v[m], s=4, label=c)
        ax.axhline(THRESHOLD_M, color="r", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7, markerscale=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
