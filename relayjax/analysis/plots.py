"""Plotting helpers shared by the analysis tools (matplotlib, Agg backend, PNG output).

What already exists elsewhere and is not repeated here: the failure-matrix heatmap
(`relayjax.relay_matrix.plot_heatmap`) and training curves (`relayjax.train.plot_learning_curve`).
Everything here takes numpy arrays and a path, draws one figure, saves it and closes it, so that
scripts, tests and notebooks never leak figures or depend on a display.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# A qualitative palette with enough distinct colours for the paper's six agents plus extras
# (tab10, then tab20's lighter shades); agents beyond it cycle.
_PALETTE = (
    "#d62728",
    "#1f77b4",
    "#2ca02c",
    "#ff7f0e",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
)
PASS_COLOR = "#2ca02c"
FAIL_COLOR = "#d62728"
POOL_COLOR = "#000000"


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def color(i: int) -> str:
    """The i-th colour of the palette (cycling)."""
    return _PALETTE[i % len(_PALETTE)]


def save(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a figure as PNG (parents created), close it, return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def scatter_groups(
    xy: np.ndarray,
    groups: np.ndarray,
    names: Sequence[str],
    path: str | os.PathLike,
    *,
    title: str = "",
    colors: Sequence[str] | None = None,
    sizes: Sequence[float] | None = None,
    order: Sequence[int] | None = None,
    legend_title: str | None = None,
) -> Path:
    """A 2-D scatter of points xy [N, 2], coloured by group index groups [N] (0..G-1, names [G]).

    `order` is the drawing order of the groups (later ones on top); `sizes` a relative marker
    size per group (1 = the default for N points). Groups with no points are left out of the
    legend.
    """
    xy = np.asarray(xy)
    groups = np.asarray(groups)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] != groups.shape[0]:
        raise ValueError(f"xy must be [N, 2] and groups [N]; got {xy.shape} and {groups.shape}")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    colors = list(colors) if colors is not None else [color(i) for i in range(len(names))]
    # markers sized for the number of points: dots for the paper's 30000, discs for a handful
    base = float(np.clip(3000.0 / max(len(groups), 1), 2.0, 40.0))
    for g in order if order is not None else range(len(names)):
        m = groups == g
        if not np.any(m):
            continue
        s = base * (sizes[g] if sizes is not None else 1.0)
        ax.scatter(
            xy[m, 0],
            xy[m, 1],
            s=s,
            c=colors[g],
            label=f"{names[g]} ({int(m.sum())})",
            alpha=0.8,
            linewidths=0,
            rasterized=True,
        )
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=10)
    leg = ax.legend(fontsize=7, markerscale=3, loc="best", title=legend_title, framealpha=0.8)
    if leg is not None and legend_title:
        leg.get_title().set_fontsize(7)
    fig.tight_layout()
    return save(fig, path)


def scatter_xy(
    x: np.ndarray,
    y: np.ndarray,
    groups: np.ndarray,
    names: Sequence[str],
    path: str | os.PathLike,
    *,
    xlabel: str,
    ylabel: str,
    title: str = "",
    limits: tuple[float, float] = (0.0, 100.0),
) -> Path:
    """Points (x [N], y [N]) on labelled axes, coloured by group index groups [N] (names [G]),
    with the diagonal y = x dashed: e.g. per agent, a rate measured two ways. NaN points are
    left out (and out of the legend's counts)."""
    x, y, groups = np.asarray(x, float), np.asarray(y, float), np.asarray(groups)
    if not x.shape == y.shape == groups.shape or x.ndim != 1:
        raise ValueError(f"x, y and groups must be [N]; got {x.shape}, {y.shape}, {groups.shape}")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 5.0))
    ok = np.isfinite(x) & np.isfinite(y)
    for g, name in enumerate(names):
        m = ok & (groups == g)
        if np.any(m):
            ax.scatter(x[m], y[m], s=36, c=color(g), label=f"{name} ({int(m.sum())})", alpha=0.85)
    ax.plot(limits, limits, "--", color="#7f7f7f", lw=1)
    pad = 0.03 * (limits[1] - limits[0])
    ax.set_xlim(limits[0] - pad, limits[1] + pad)
    ax.set_ylim(limits[0] - pad, limits[1] + pad)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="best", framealpha=0.8)
    fig.tight_layout()
    return save(fig, path)


def histograms(
    panels: Mapping[str, Mapping[str, np.ndarray]],
    path: str | os.PathLike,
    *,
    xlabel: str = "",
    title: str = "",
    bins: int = 30,
    colors: Mapping[str, str] | None = None,
) -> Path:
    """One panel per entry of `panels` ({panel title: {series name: values [n]}}), the series of a
    panel overlaid as density histograms on shared bins. Empty series are skipped."""
    if not panels:
        raise ValueError("no panels to plot")
    plt = pyplot()
    n = len(panels)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, (name, series) in zip(axes.flat, panels.items(), strict=False):
        vals = [np.asarray(v, float) for v in series.values()]
        vals = [v[np.isfinite(v)] for v in vals]
        allv = np.concatenate([v for v in vals if v.size] or [np.zeros(1)])
        lo, hi = float(allv.min()), float(allv.max())
        edges = np.linspace(lo, hi if hi > lo else lo + 1.0, bins + 1)
        for i, (label, v) in enumerate(zip(series, vals, strict=True)):
            if not v.size:
                continue
            c = (colors or {}).get(label, color(i))
            ax.hist(v, bins=edges, density=True, alpha=0.45, color=c, label=f"{label} ({v.size})")
            ax.axvline(float(np.mean(v)), color=c, lw=1.2, ls="--")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save(fig, path)


def grouped_bars(
    rows: Sequence[str],
    cols: Sequence[str],
    mean: np.ndarray,
    std: np.ndarray,
    path: str | os.PathLike,
    *,
    ylabel: str = "",
    title: str = "",
) -> Path:
    """Grouped bar chart: one group of bars per row (e.g. stranger algorithm), one bar per column
    (e.g. ablation setting), mean [R, C] with error bars std [R, C]. NaN cells are left empty."""
    mean, std = np.asarray(mean, float), np.asarray(std, float)
    if mean.shape != (len(rows), len(cols)) or std.shape != mean.shape:
        raise ValueError(f"mean/std must be [{len(rows)}, {len(cols)}]; got {mean.shape}")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(1.5 + 0.5 * len(rows) * len(cols), 3.6))
    width = 0.8 / max(len(cols), 1)
    x = np.arange(len(rows))
    for j, c in enumerate(cols):
        ok = np.isfinite(mean[:, j])
        ax.bar(
            x[ok] + (j - (len(cols) - 1) / 2) * width,
            mean[ok, j],
            width,
            yerr=np.nan_to_num(std[ok, j]),
            capsize=2,
            color=color(j),
            label=c,
        )
    ax.set_xticks(x, rows)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return save(fig, path)


def check_png(path: str | os.PathLike) -> tuple[int, int]:
    """(height, width) of a PNG file; raises ValueError if it is missing, empty or not a PNG
    (used by tests and notebooks to make sure a figure was really drawn)."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        raise ValueError(f"{path}: missing or empty")
    img = pyplot().imread(path)
    if img.ndim < 2 or img.shape[0] < 2 or img.shape[1] < 2:
        raise ValueError(f"{path}: not an image (shape {img.shape})")
    return int(img.shape[0]), int(img.shape[1])
