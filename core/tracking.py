"""How well a tracking trial followed its moving target (issue 26).

- ``rms_error_after_first_cycle``: the RMS of ||e_theta|| (the paper's error norm at the markers)
  over the samples at t >= one cycle, so the start-up transient from rest does not count; NaN
  when the trial is not longer than a cycle.
- ``worst_error``: the largest ||e_theta|| after the first cycle (over the whole trial when
  there is nothing after it).
- ``lag_s``: the delay d in [-cycle/2, cycle/2] that minimises the mean over markers and samples
  of (theta(t) - theta*(t - d))^2, i.e. the shift that best aligns the measured marker angles
  with the target (a cross-correlation with the mean-square mismatch as its measure), refined
  between samples by a parabola through the best shift and its neighbours. Negative: the arm
  runs ahead of its target (a controller that aims ahead can overdo it). None without a cycle
  or with too few samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TrackingSummary", "tracking_summary"]


@dataclass(frozen=True)
class TrackingSummary:
    rms_error_after_first_cycle: float
    worst_error: float
    lag_s: float | None

    def to_json(self) -> dict:
        def num(v):
            return None if v is None or not math.isfinite(v) else round(float(v), 6)

        return {"rms_error_after_first_cycle": num(self.rms_error_after_first_cycle),
                "worst_error": num(self.worst_error), "lag_s": num(self.lag_s)}


def tracking_summary(t_s, error_norms, theta_markers_meas, theta_markers_target,
                     cycle_s: float | None) -> TrackingSummary:
    """``t_s`` (k,) sample times from the trial's start, ``error_norms`` (k,), the measured and
    target marker angles (k, m). Non-finite errors (invalid estimates) are left out."""
    t = np.asarray(t_s, dtype=float)
    err = np.asarray(error_norms, dtype=float)
    meas = np.asarray(theta_markers_meas, dtype=float)
    target = np.asarray(theta_markers_target, dtype=float)
    if t.size == 0:
        return TrackingSummary(float("nan"), float("nan"), None)
    after = t >= (cycle_s if cycle_s is not None else t[-1] + 1.0) - 1e-9
    good = np.isfinite(err)
    sel = after & good
    rms = float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() else float("nan")
    worst_sel = sel if sel.any() else good
    worst = float(np.max(err[worst_sel])) if worst_sel.any() else float("nan")
    return TrackingSummary(rms, worst, _lag(t, meas, target, cycle_s))


def _lag(t: np.ndarray, meas: np.ndarray, target: np.ndarray,
         cycle_s: float | None) -> float | None:
    if cycle_s is None or t.size < 4 or meas.ndim != 2 or meas.shape != target.shape:
        return None
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return None
    max_shift = int(math.floor(0.5 * cycle_s / dt + 1e-9))
    # Compare over the samples after the first cycle when there are enough (the transient from
    # rest would otherwise look like lag), else over all of them.
    start = int(np.searchsorted(t, cycle_s - 1e-9))
    if t.size - start < max(8, 2 * max_shift):
        start = 0
    max_shift = min(max_shift, t.size - start - 2)
    if max_shift < 1:
        return None
    ok = np.all(np.isfinite(meas), axis=1)
    tok = np.all(np.isfinite(target), axis=1)
    shifts = np.arange(-max_shift, max_shift + 1)
    costs = np.full(shifts.size, np.inf)
    for j, k in enumerate(shifts):
        # meas[i] against target[i - k], i over the compared window where both exist.
        i0, i1 = max(start, k), min(t.size, t.size + k)
        if i1 - i0 < 2:
            continue
        m, g = meas[i0:i1], target[i0 - k:i1 - k]
        valid = ok[i0:i1] & tok[i0 - k:i1 - k]
        if valid.sum() >= 2:
            d = m[valid] - g[valid]
            costs[j] = float(np.mean(d * d))
    j = int(np.argmin(costs))
    if not np.isfinite(costs[j]):
        return None
    shift = float(shifts[j])
    if 0 < j < shifts.size - 1 and np.isfinite(costs[j - 1]) and np.isfinite(costs[j + 1]):
        a, b, c = costs[j - 1], costs[j], costs[j + 1]
        den = a - 2 * b + c
        if den > 0:
            shift += 0.5 * (a - c) / den
    return shift * dt
