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
    # Floored above zero: the error axes are logarithmic (a band to 0 would vanish there).
    ax.fill_between(t, np.maximum(mean - std, 1e-4), mean + std, color=color, alpha=0.25, lw=0)


_COLOURS = ["tab:blue", "tab:green", "tab:red", "tab:purple", "tab:orange", "tab:brown"]


def plot_convergence(results: dict, stop_error: float, path, title: str) -> None:
    """Mean +- 1 std of the error norm against time per target pressure (paper Fig. 6)."""
    fig, ax = plt.subplots(figsize=(6.5, 4), dpi=120)
    for colour, (p, rs) in zip(_COLOURS, results.items(), strict=False):
        label = (",".join(f"{v / 1e3:g}" for v in p) if isinstance(p, tuple)
                 else f"{p / 1e3:g}")
        mean_std_band(ax, rs[0].t_s, [r.error for r in rs], colour, f"{label} kPa")
    ax.axhline(stop_error, color="k", ls="--", lw=1, label=f"stop {stop_error:g}")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\|e_\theta\|$ over the 10 markers [rad]")
    ax.set_title(title)
    # Log: the paper's convergence spans two decades; linear hides the approach to 0.15.
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_gain_sweep(results: dict, stop_error: float, path) -> None:
    """Error against time per k_bar (left) and convergence time / overshoot (right)."""
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4), dpi=120)
    kbs, times, overs, fails = [], [], [], []
    for colour, (kb, rs) in zip(_COLOURS, results.items(), strict=False):
        mean_std_band(ax, rs[0].t_s, [r.error for r in rs], colour, f"k̄ = {kb:g}")
        kbs.append(kb)
        conv = [r.time_to_converge_s for r in rs if r.converged]
        times.append(np.mean(conv) if conv else np.nan)
        overs.append(np.mean([r.overshoot_rad for r in rs]))
        fails.append(sum(not r.converged for r in rs))
    ax.axhline(stop_error, color="k", ls="--", lw=1)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(r"$\|e_\theta\|$ [rad]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax2.semilogx(kbs, times, "o-", label="time to 0.15 [s]")
    ax2.semilogx(kbs, overs, "s-", label="tip overshoot [rad]")
    for kb, f, t in zip(kbs, fails, times, strict=True):
        if f:
            ax2.annotate(f"{f} failed", (kb, np.nan_to_num(t, nan=0.0)), fontsize=8,
                         color="tab:red")
    ax2.set_xlabel("gain lower bound k̄")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_replication(rig, results, path) -> None:
    """Target and reached shapes per known pressure (paper Fig. 7)."""
    from core.kinematics import make_grid
    from core.loop import target_from_markers

    grid = make_grid(rig)
    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    for colour, r in zip(_COLOURS, results, strict=False):
        from core.kinematics import centreline

        tgt = centreline(grid, r.target.theta_grid_rad)
        got = centreline(grid, target_from_markers(grid, r.theta_final_markers_rad).theta_grid_rad)
        p = r.target.pressures_pa[0] / 1e3
        ax.plot(tgt[:, 0], tgt[:, 1], color=colour, lw=3, alpha=0.35)
        ax.plot(got[:, 0], got[:, 1], color=colour, lw=1.5, ls="--",
                label=f"{p:g} kPa → {np.mean(r.command_pa[-30:, 0]) / 1e3:.1f} kPa")
    ax.plot([-0.03, 0.03], [0, 0], color="k", lw=4)
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m] (down)")
    ax.set_title("Shape replication: target (thick) vs reached (dashed)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_tracking(results: dict, stop_error: float, path, title: str) -> None:
    """Per frequency, ||e_theta|| against time in cycles (mean +- 1 std over seeds), so the
    frequencies share an axis; the tip's measured and target angle below (the first seed)."""
    fig, (ax, tip) = plt.subplots(2, 1, figsize=(6.5, 6), dpi=120, sharex=True)
    for colour, (f, rs) in zip(_COLOURS, results.items(), strict=False):
        n = min(len(r.t_s) for r in rs)
        cycles = rs[0].t_s[:n] * f
        mean_std_band(ax, cycles, [r.error[:n] for r in rs], colour, f"{f:g} Hz")
        tip.plot(cycles, rs[0].theta_markers_rad[:n, -1], color=colour, lw=1.5)
        tip.plot(cycles, rs[0].target_markers_rad[:n, -1], color=colour, lw=1, ls="--")
    ax.axhline(stop_error, color="k", ls="--", lw=1, label=f"{stop_error:g}")
    ax.set_ylabel(r"$\|e_\theta\|$ [rad]")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    tip.set_xlabel("time [cycles]")
    tip.set_ylabel("tip angle [rad] (dashed: target)")
    tip.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
