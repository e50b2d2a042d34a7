"""PNG figures of an evaluation (matplotlib, Agg backend; no display needed).

- `heatmaps`: the three adjacent-goal grids of `continuity_metrics` (KL, return
  gap, success) like the paper's Fig. 1, axes in goal units of the two grid dims.
- `training_curves`: columns of a run's `metrics.csv` against env steps.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import EngFormatter, MaxNLocator

_PANELS = (
    ("kl", r"$D_{KL}(\pi_{g+\epsilon}, \pi_g)$", "viridis"),
    ("return_gap", r"$J(\pi_{g+\epsilon}) - J(\pi_g)$", "RdBu"),
    ("success", r"success on $g+\epsilon$", "Greens"),
)


def _axes_of(offsets, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Axis offsets of the two grid dims from `[2, size]` axes or `[size*size, 2]` cell offsets."""
    o = np.asarray(offsets, np.float64)
    if o.shape == (2, size):
        return o[0], o[1]
    if o.shape == (size * size, 2):
        return o[:: size, 0], o[:size, 1]  # cell (i, j) at row i*size + j
    raise ValueError(f"offsets: expected [2, {size}] or [{size * size}, 2], got {o.shape}")


def _edges(x: np.ndarray) -> np.ndarray:
    if len(x) == 1:
        return np.array([x[0] - 0.5, x[0] + 0.5])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.concatenate([[2 * x[0] - mid[0]], mid, [2 * x[-1] - mid[-1]]])


def heatmaps(
    grids: dict,
    offsets,
    path: str | os.PathLike,
    title: str | None = None,
    dim_names: Sequence[str] = ("Δ goal[0]", "Δ goal[1]"),
    worst=None,
) -> str:
    """Write a 3-panel PNG of the adjacent-goal grids.

    Args:
      grids: `{"kl", "return_gap", "success"}` `[size, size]` arrays, index
        [i, j] = offset i on the first grid dim (x axis) and j on the second
        (y axis) — `continuity_metrics(...)["grids"]` (its whole result works too).
      offsets: `continuity_metrics(...)["axes"]` `[2, size]`, or the cell
        offsets `[size*size, 2]` of `adjacent_grid`, in goal units.
      dim_names: axis labels of the two grid dims.
      worst: optional `[n, 2]` worst-case offsets ε* of the goals the grids average over, on the
        two grid dims, marked on every panel (a neighbour off the grid's points, or outside it).
    """
    if "grids" in grids:
        grids = grids["grids"]
    size = np.asarray(grids["kl"]).shape[0]
    x, y = _axes_of(offsets, size)
    fig, axs = plt.subplots(1, 3, figsize=(13.5, 4.2), constrained_layout=True)
    for ax, (name, label, cmap) in zip(axs, _PANELS):
        z = np.asarray(grids[name], np.float64)
        kw = {}
        if name == "success":
            kw = {"vmin": 0.0, "vmax": 1.0}
        elif name == "return_gap":
            lim = np.nanmax(np.abs(z)) if np.isfinite(z).any() else 1.0
            lim = lim if lim > 0 else 1.0
            kw = {"vmin": -lim, "vmax": lim}
        mesh = ax.pcolormesh(_edges(x), _edges(y), z.T, cmap=cmap, shading="flat", **kw)
        fig.colorbar(mesh, ax=ax, shrink=0.9)
        ax.plot([0.0], [0.0], marker="+", color="k", markersize=10)  # the goal g itself
        if worst is not None and len(worst):
            w = np.asarray(worst, np.float64).reshape(-1, 2)
            ax.scatter(w[:, 0], w[:, 1], marker="x", s=14, c="red", linewidths=0.8, label="worst-case ε*")
        ax.set_title(label)
        ax.set_xlabel(dim_names[0])
        ax.set_ylabel(dim_names[1])
        ax.set_aspect("auto")
        mean = np.nanmean(z) if np.isfinite(z).any() else float("nan")
        ax.text(0.02, 0.98, f"mean {mean:.3g}", transform=ax.transAxes, va="top", ha="left", fontsize=9,
                bbox={"facecolor": "white", "alpha": 0.7, "edgecolor": "none"})
    return _save(fig, path, title)


def _save(fig, path, title=None) -> str:
    if title:
        fig.suptitle(title)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def read_csv_columns(path) -> dict[str, np.ndarray]:
    """Each column of a metrics.csv as floats (NaN where empty); ValueError if it has no rows."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no rows")

    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    return {k: np.array([num(r.get(k)) for r in rows]) for k in rows[0]}


def training_curves(
    metrics_csv_path: str | os.PathLike,
    path: str | os.PathLike,
    columns: Sequence[str] = ("return_mean", "success_rate", "msr_kl"),
    x: str = "env_steps",
    title: str | None = None,
) -> str:
    """Write a PNG with one panel per column of `metrics.csv` against `x`.

    `x` falls back to `chunk` when the CSV has no such column; a `<column>_std`
    column (spread over seeds) is drawn as a band; absent columns are skipped
    (a ValueError if none is present), and so is one that is 0 or NaN throughout.
    """
    data = read_csv_columns(metrics_csv_path)
    if x not in data:
        x = "chunk" if "chunk" in data else next(iter(data))
    # A column that never moved from 0 (msr_kl with MSR off) or holds no number says nothing.
    cols = [c for c in columns if c in data and np.isfinite(data[c]).any() and np.nanmax(np.abs(data[c])) > 0]
    if not cols:
        raise ValueError(f"{metrics_csv_path}: none of the columns {tuple(columns)} (has {tuple(data)})")
    xs = data[x]
    fig, axs = plt.subplots(1, len(cols), figsize=(4.5 * len(cols), 3.6), constrained_layout=True, squeeze=False)
    for ax, c in zip(axs[0], cols):
        ys = data[c]
        ax.plot(xs, ys, marker="." if len(xs) < 50 else None)
        if c + "_std" in data:
            sd = data[c + "_std"]
            ax.fill_between(xs, ys - sd, ys + sd, alpha=0.25)
        ax.set_xlabel(x)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=4))  # few, short ticks: 1.2M, not 1200000
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.set_title(c)
        ax.grid(alpha=0.3)
    return _save(fig, path, title)
