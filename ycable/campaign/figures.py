"""A campaign's figures: error distributions by case, and error against the drawn wind and mass error.

Read from the table alone (``table.parquet``), so they can be redrawn from any results folder."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ycable.campaign.report import ERRORS, THRESHOLD_M, Table  # noqa: E402

LABELS = {
    "steady_formation_size_error_max_m": "formation-size error, steady max [m]",
    "steady_position_error_max_m": "position error, steady max [m]",
}


def wind_intensity(t: Table) -> tuple[np.ndarray, str] | None:
    """The drawn wind of each run: its mean speed, or the turbulence's W20 when only that is drawn."""
    if t.has("draw.wind.speed_m_s"):
        return t.num("draw.wind.speed_m_s"), "mean wind speed [m/s]"
    mean = [f"draw.wind.mean_ned_m_s[{j}]" for j in range(3)]
    if any(t.has(m) for m in mean):
        speed = np.sqrt(sum(np.nan_to_num(t.num(m, missing_nan=True)) ** 2 for m in mean))
        return speed, "mean wind speed [m/s]"
    if t.has("draw.wind.w20_m_s"):
        return t.num("draw.wind.w20_m_s"), "turbulence W20 [m/s]"
    return None


def plot_campaign(t: Table, out_dir: Path) -> list[Path]:
    paths = [_distributions(t, out_dir)]
    wind = wind_intensity(t)
    if wind is not None:
        paths.append(_against(t, wind[0], wind[1], out_dir / "error_vs_wind.png"))
    if t.has("draw.mismatch.payload_mass"):
        err = t.num("draw.mismatch.payload_mass") - 1.0
        paths.append(_against(t, err * 100, "payload-mass error [%]", out_dir / "error_vs_payload_mass.png"))
    return paths


def _distributions(t: Table, out_dir: Path) -> Path:
    fig, axes = plt.subplots(1, len(ERRORS), figsize=(5 * len(ERRORS), 4), squeeze=False)
    for ax, name in zip(axes[0], ERRORS, strict=True):
        v = t.num(name, missing_nan=True)
        data = [v[(t.case == c) & np.isfinite(v)] for c in t.cases]
        ax.boxplot(data, tick_labels=t.cases, whis=(5, 95), showfliers=True, flierprops={"markersize": 2})
        ax.axhline(THRESHOLD_M, color="r", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(LABELS[name])
        ax.set_title(f"{LABELS[name].split(',')[0]} by case (n = {len(data[0])} seeds)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = out_dir / "errors_by_case.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _against(t: Table, x: np.ndarray, xlabel: str, path: Path) -> Path:
    fig, axes = plt.subplots(1, len(ERRORS), figsize=(5 * len(ERRORS), 4), squeeze=False)
    for ax, name in zip(axes[0], ERRORS, strict=True):
        v = t.num(name, missing_nan=True)
        for c in t.cases:
            m = (t.case == c) & np.isfinite(v)
            ax.scatter(x[m], v[m], s=4, label=c)
        ax.axhline(THRESHOLD_M, color="r", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(LABELS[name])
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7, markerscale=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
