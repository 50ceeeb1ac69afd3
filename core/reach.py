"""The nearest shape the arm can hold to a target given as marker angles.

The QP's realizability residual (core.controller) answers "can the controller's model hold
this shape exactly?" with the controller's slack muscle law. On a sectioned arm that law has no
force where the kink between two sections bent opposite ways contracts a muscle past eps_max,
so reachable S shapes measure 12..17 there, 50..88 given as marker angles, and a residual
alone would call them unreachable. This is the second opinion: search the in-range pressure
vectors for the static shape (the arm's muscle law, as targets from pressures are made) closest
to the target, in the paper's error measure (core.loop.error_norm). A target is out of reach
when that distance is above the loop's stopping error: the loop would stop nowhere.

Bounded least squares over the N pressures (scipy's trust-region reflective method), each
residual evaluation one statics solve by continuation from the hanging rod (not from the last
solve: the shape at a pressure must not depend on the search's path), cached per point. The
problem is not convex; it starts from the given pressures (the QP's answer at the target) and
from each muscle alone at half its maximum, and keeps the best. A local search can only
over-report the distance, so a reachable target may still be called out of reach, never the
other way round.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from core.statics import StaticsError, StaticsSolver

__all__ = ["NearestShape", "nearest_static_shape"]


@dataclass(frozen=True)
class NearestShape:
    pressures_pa: tuple[float, ...]  # one per muscle, channel order
    theta_markers_rad: np.ndarray  # (m,) the shape the arm holds there
    error_rad: float  # the paper's ||e||: that shape against the target
    evaluations: int  # statics solves spent


def nearest_static_shape(statics: StaticsSolver, theta_markers_rad, starts_pa=(),
                         max_evaluations: int = 400) -> NearestShape:
    """The in-range pressures whose static shape is closest to ``theta_markers_rad`` (m,),
    searched from each of ``starts_pa`` (vectors of N, Pa) and the single-muscle starts."""
    target = np.asarray(theta_markers_rad, dtype=float)
    pmax = np.asarray(statics.rig.max_pressures_pa, dtype=float)
    n = pmax.size
    # Scaled to [0, 1] per muscle so one trust region suits muscles of different maxima.
    starts = [np.clip(np.asarray(p, dtype=float) / pmax, 0.0, 1.0) for p in starts_pa]
    starts += [np.eye(n)[i] * 0.5 for i in range(n)]
    count = 0
    cache: dict[bytes, np.ndarray] = {}

    def shape(u: np.ndarray) -> np.ndarray:
        nonlocal count
        key = np.round(u, 12).tobytes()
        if key not in cache:
            count += 1
            p = np.clip(u, 0.0, 1.0) * pmax
            try:
                cache[key] = statics.solve(p).theta_markers_rad
            except StaticsError:  # a pressure the statics cannot settle: far from anything
                cache[key] = np.full(target.size, np.nan)
        return cache[key]

    def residual(u: np.ndarray) -> np.ndarray:
        d = shape(u) - target
        d = (d + np.pi) % (2 * np.pi) - np.pi  # wrapped like error_norm
        return np.where(np.isfinite(d), d, np.pi)

    best_u, best_err = None, np.inf
    budget = max(1, max_evaluations // max(1, len(starts)))
    for u0 in starts:
        fit = least_squares(residual, u0, bounds=(0.0, 1.0), method="trf", diff_step=1e-3,
                            max_nfev=budget)
        err = float(np.linalg.norm(residual(fit.x)))
        if err < best_err:
            best_u, best_err = fit.x, err
    p = np.clip(best_u, 0.0, 1.0) * pmax
    return NearestShape(tuple(float(v) for v in p), shape(best_u), best_err, count)
