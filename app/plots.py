"""Figures made by the CLI (matplotlib, headless). Kept out of core/: core has no I/O."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_shapes(shapes: Sequence, labels: Sequence[str], path: str,
                title: str = "Static shapes") -> None:
    """Centrelines in the rod frame (y right, z down from the clamp), markers dotted."""
    fig, ax = plt.subplots(figsize=(5, 5), dpi=120)
    for shape, label in zip(shapes, labels, strict=True):
        pts = shape.points_m
        (line,) = ax.plot(pts[:, 0], pts[:, 1], lw=2, label=label)
    ax.plot([-0.03, 0.03], [0, 0], color="k", lw=4)
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("y [m] (toward muscle 1)")
    ax.set_ylabel("z [m] (down)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def mean_std_band(ax, t: np.ndarray, series: Sequence[np.ndarray], color, label: str) -> None:
    arr = np.vstack(series)
    mean, std = np.nanmean(arr, axis=0), np.nanstd(arr, axis=0)
    ax.plot(t, mean, color=color, lw=2, label=label)
    ax.fill_between(t, mean - std, mean + std, color=color, alpha=0.25, lw=0)
