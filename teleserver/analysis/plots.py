"""Figures of the analyses: per-finger box plots and bar charts with significance marks (the paper's Figures 5
and 6(b)) and mean force curves over the grasp (Figure 4).

Figures are drawn on matplotlib's Agg canvas directly (no pyplot, no global backend state), so plotting works
headless and from any thread. Every function writes a PNG and returns its path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from teleserver.analysis.stats import Comparison
from teleserver.robot.inspire_hand import FINGERS

_COLORS = ("#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B3", "#937860", "#DA8BC3", "#8C8C8C")


def _as_groups(groups: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not groups:
        raise ValueError("no groups to plot")
    out = {}
    for name, v in groups.items():
        a = np.asarray(v, dtype=float)
        if a.ndim == 1 and a.size == 0:
            a = a.reshape(0, len(FINGERS))
        if a.ndim != 2 or a.shape[1] != len(FINGERS):
            raise ValueError(f"group {name!r}: values must be (n, {len(FINGERS)}) in FINGERS order, got {a.shape}")
        out[name] = a
    return out


def _legend_below(ax, n: int) -> None:
    """Legend under the axes, so it never hides boxes or significance marks."""
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=max(1, n), frameon=False)


def _positions(n_groups: int) -> tuple[np.ndarray, float]:
    """x offsets of each group's box inside a finger's slot (slot width 1) and the box width."""
    width = 0.8 / n_groups
    return (np.arange(n_groups) - (n_groups - 1) / 2) * width, width * 0.85


def _save(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def _draw_marks(ax, names: Sequence[str], offsets: np.ndarray, tops: np.ndarray,
                comparisons: dict[tuple[str, str], list[Comparison]] | None) -> None:
    """Brackets with significance marks between compared groups, per finger; tops: (groups, fingers) data max."""
    if not comparisons:
        return
    idx = {n: i for i, n in enumerate(names)}
    finite = tops[np.isfinite(tops)]
    span = float(finite.max() - min(0.0, finite.min())) if finite.size else 1.0
    step = 0.07 * (span or 1.0)
    level = np.where(np.isfinite(tops), tops, 0.0).max(axis=0) + step * 0.5  # per finger
    for (a, b), per_finger in comparisons.items():
        if a not in idx or b not in idx:
            raise ValueError(f"comparison ({a!r}, {b!r}) names a group that is not plotted: {list(names)}")
        if len(per_finger) != len(FINGERS):
            raise ValueError(f"comparison ({a!r}, {b!r}) needs one Comparison per finger ({len(FINGERS)})")
        for fi, c in enumerate(per_finger):
            x0, x1 = fi + offsets[idx[a]], fi + offsets[idx[b]]
            y = level[fi]
            ax.plot([x0, x0, x1, x1], [y, y + step * 0.3, y + step * 0.3, y], color="k", lw=0.8)
            ax.text((x0 + x1) / 2, y + step * 0.35, c.marks(), ha="center", va="bottom", fontsize=8)
            level[fi] = y + step * 1.3
    ax.set_ylim(top=max(ax.get_ylim()[1], float(level.max()) + step * 0.3))


def box_plot_per_finger(groups: dict[str, np.ndarray], path, title: str = "", ylabel: str = "force [N]",
                        comparisons: dict[tuple[str, str], list[Comparison]] | None = None) -> Path:
    """One box per group per finger (fingers on x); groups: name -> (n, 5) values; marks between compared pairs."""
    g = _as_groups(groups)
    names = list(g)
    offsets, width = _positions(len(names))
    fig = Figure(figsize=(1.6 + 1.4 * len(FINGERS) * max(1, len(names)) / 2, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    tops = np.full((len(names), len(FINGERS)), np.nan)
    for gi, name in enumerate(names):
        data = [col[np.isfinite(col)] for col in g[name].T]
        pos = [fi + offsets[gi] for fi, d in enumerate(data) if d.size]
        kept = [d for d in data if d.size]
        if kept:
            bp = ax.boxplot(kept, positions=pos, widths=width, patch_artist=True, manage_ticks=False,
                            medianprops={"color": "k"}, flierprops={"markersize": 3})
            for box in bp["boxes"]:
                box.set_facecolor(_COLORS[gi % len(_COLORS)])
                box.set_alpha(0.8)
        for fi, d in enumerate(data):
            if d.size:
                tops[gi, fi] = d.max()
        ax.plot([], [], "s", color=_COLORS[gi % len(_COLORS)], label=f"{name} (n={len(g[name])})")
    _draw_marks(ax, names, offsets, tops, comparisons)
    ax.set_xticks(range(len(FINGERS)), list(FINGERS))
    ax.set_xlim(-0.6, len(FINGERS) - 0.4)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    _legend_below(ax, len(names))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def bar_chart(groups: dict[str, np.ndarray], path, title: str = "", ylabel: str = "mean force [N]",
              comparisons: dict[tuple[str, str], list[Comparison]] | None = None) -> Path:
    """Mean +- sem bars per finger per group (groups: name -> (n, 5)), with the same significance marks."""
    g = _as_groups(groups)
    names = list(g)
    offsets, width = _positions(len(names))
    fig = Figure(figsize=(1.6 + 1.4 * len(FINGERS) * max(1, len(names)) / 2, 4.2))
    ax = fig.add_subplot(1, 1, 1)
    tops = np.full((len(names), len(FINGERS)), np.nan)
    x = np.arange(len(FINGERS))
    for gi, name in enumerate(names):
        a = g[name]
        n = np.sum(np.isfinite(a), axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.array([np.nanmean(c) if k else np.nan for c, k in zip(a.T, n)])
            sem = np.array([np.nanstd(c, ddof=1) / np.sqrt(k) if k > 1 else 0.0 for c, k in zip(a.T, n)])
        ax.bar(x + offsets[gi], np.nan_to_num(mean), width, yerr=sem, capsize=3,
               color=_COLORS[gi % len(_COLORS)], alpha=0.85, label=f"{name} (n={len(a)})")
        tops[gi] = mean + sem
    _draw_marks(ax, names, offsets, tops, comparisons)
    ax.set_xticks(x, list(FINGERS))
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    _legend_below(ax, len(names))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def align_curves(curves: Sequence[np.ndarray]) -> np.ndarray:
    """(E, T_max, 5): episodes aligned at their first sample, padded with NaN at the end."""
    arrs = [np.asarray(c, dtype=float).reshape(-1, len(FINGERS)) for c in curves]
    t_max = max((a.shape[0] for a in arrs), default=0)
    out = np.full((len(arrs), t_max, len(FINGERS)), np.nan)
    for i, a in enumerate(arrs):
        out[i, :a.shape[0]] = a
    return out


def mean_force_curves(curves: dict[str, list[np.ndarray]], path, t_label: str = "time in grasp [s]",
                      dt_s: float = 0.02, title: str = "") -> Path:
    """One subplot per finger: per group, the mean over episodes (and a +- sem band) of (T_i, 5) force curves,
    aligned at the start of each curve and padded with NaN; x = sample index * dt_s."""
    if not curves:
        raise ValueError("no curves to plot")
    if not dt_s > 0:
        raise ValueError("dt_s must be > 0")
    fig = Figure(figsize=(3.0 * len(FINGERS), 3.2))
    axes = [fig.add_subplot(1, len(FINGERS), i + 1) for i in range(len(FINGERS))]
    for gi, (name, eps) in enumerate(curves.items()):
        stack = align_curves(eps)
        if stack.shape[1] == 0:
            continue
        t = np.arange(stack.shape[1]) * dt_s
        n = np.sum(np.isfinite(stack), axis=0)  # (T, 5)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.nanmean(np.where(n[None] > 0, stack, 0.0), axis=0)
            mean = np.where(n > 0, mean, np.nan)
            sd = np.nanstd(np.where(n[None] > 0, stack, 0.0), axis=0, ddof=0)
            sem = np.where(n > 1, sd * np.sqrt(n / np.maximum(n - 1, 1)) / np.sqrt(np.maximum(n, 1)), 0.0)
        color = _COLORS[gi % len(_COLORS)]
        for fi, ax in enumerate(axes):
            ax.plot(t, mean[:, fi], color=color, lw=1.2, label=f"{name} (n={len(eps)})")
            ax.fill_between(t, mean[:, fi] - sem[:, fi], mean[:, fi] + sem[:, fi], color=color, alpha=0.25, lw=0)
    for fi, ax in enumerate(axes):
        ax.set_title(FINGERS[fi])
        ax.set_xlabel(t_label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("force [N]")
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
