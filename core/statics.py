"""The equilibrium shape theta(s) for given muscle pressures (docs/model.md, "Statics").

The statics is the boundary-value problem EJ kappa = M_act - G with theta(0) clamped and zero
moment at the free tip. On the grid it is the square system R(theta, P) = 0 of
``RodModel.residual`` (the tip condition is built in: G and the muscle moment vanish beyond the
last segment). A plain fixed-point iteration diverges (the rod is chain-like:
w L^3 / EJ ~ 440), so we use Newton's method with a backtracking line search, and continuation
in the load: the pressures are ramped from the previous solution (or zero) so Newton always
starts close to the branch that a slowly inflated arm follows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.kinematics import centreline, theta_at
from core.models import RodModel
from core.params import RigParams

__all__ = ["StaticShape", "StaticsError", "StaticsSolver"]


class StaticsError(RuntimeError):
    """Newton did not converge (should not happen for pressures in [0, P_max])."""


@dataclass(frozen=True)
class StaticShape:
    """An equilibrium: theta on the grid, the centreline, and theta at the markers."""

    pressures_pa: tuple[float, ...]  # one per muscle, Pa
    theta: np.ndarray  # (n,) rad at segment centres
    points_m: np.ndarray  # (n+1, 2) joint positions (y, z)
    theta_markers_rad: np.ndarray  # (m,)
    iterations: int
    residual_n_m: float

    @property
    def tip_m(self) -> np.ndarray:
        return self.points_m[-1]


def _newton(model: RodModel, theta: np.ndarray, p: np.ndarray, tol: float,
            max_iter: int) -> tuple[np.ndarray, int, float]:
    r = model.residual(theta, p)
    norm = float(np.max(np.abs(r)))
    for it in range(1, max_iter + 1):
        if norm < tol:
            return theta, it - 1, norm
        step = np.linalg.solve(model.residual_jacobian(theta, p), -r)
        # Cap the step: one Newton step should not swing a segment by more than ~0.5 rad.
        big = np.max(np.abs(step))
        if big > 0.5:
            step *= 0.5 / big
        alpha = 1.0
        while True:
            cand = theta + alpha * step
            r_c = model.residual(cand, p)
            n_c = float(np.max(np.abs(r_c)))
            if n_c < norm or alpha < 1e-3:
                break
            alpha *= 0.5
        theta, r, norm = cand, r_c, n_c
    return theta, max_iter, norm


class StaticsSolver:
    """Reusable statics for one rig (and grid), warm-started from its last solution."""

    def __init__(self, rig: RigParams, n_nodes: int | None = None, *, tol_n_m: float = 1e-11,
                 max_pressure_step_pa: float = 10e3, max_iter: int = 60,
                 slack_muscles: bool = False) -> None:
        """``slack_muscles``: False (default), the arm's muscle law as the plants have it (the
        chambers resist over-contraction, core.models.muscle_shape_factor): the shape the arm
        takes, for targets, previews, ``softarm shape`` and calibration; True, the
        controller's (no force past eps_max). Their equilibria differ only where some muscle
        would be contracted past eps_max, which no two-muscle equilibrium is (docs/model.md)."""
        self.rig = rig
        self.model = RodModel(rig, n_nodes, slack_muscles=slack_muscles)
        self.tol = tol_n_m
        self.max_dp = max_pressure_step_pa
        self.max_iter = max_iter

    def _check(self, pressures_pa: np.ndarray) -> np.ndarray:
        p = np.asarray(pressures_pa, dtype=float)
        if p.shape != (self.model.n_muscles,) or not np.all(np.isfinite(p)):
            raise ValueError(f"pressures must be {self.model.n_muscles} finite numbers (one per "
                             f"muscle), got {pressures_pa!r}")
        pmax = np.array(self.rig.max_pressures_pa)
        if np.any(p < 0) or np.any(p > pmax + 1e-9):
            raise ValueError(
                f"pressures {np.round(p / 1e3, 3).tolist()} kPa outside [0, "
                f"{np.round(pmax / 1e3, 3).tolist()}] kPa"
            )
        return p

    def solve(self, pressures_pa, theta0: np.ndarray | None = None,
              p0: np.ndarray | None = None) -> StaticShape:
        """Equilibrium at ``pressures_pa`` (N,), by continuation from (theta0, p0)
        (default: hanging straight at zero pressure)."""
        p = self._check(pressures_pa)
        n = self.model.grid.n
        if theta0 is None:
            theta = np.full(n, self.rig.rod.clamp_angle_rad)
            p_from = np.zeros(self.model.n_muscles)
        else:
            theta = np.asarray(theta0, dtype=float).copy()
            p_from = np.zeros(self.model.n_muscles) if p0 is None else np.asarray(p0, dtype=float)
        # Most of the shape change happens below ~5 kPa (docs/model.md), so continuation steps
        # are taken uniformly in sqrt(P), which puts more of them where the shape moves fastest.
        root_from, root_to = np.sqrt(p_from), np.sqrt(p)
        n_steps = max(1, int(np.ceil(np.max(np.abs(p - p_from)) / self.max_dp)))
        total = 0
        norm = np.inf
        for k in range(1, n_steps + 1):
            pk = (root_from + (root_to - root_from) * k / n_steps) ** 2
            theta, its, norm = _newton(self.model, theta, pk, self.tol, self.max_iter)
            total += its
        if not norm < self.tol * 1e3:
            raise StaticsError(
                f"statics did not converge at {np.round(p / 1e3, 2).tolist()} kPa "
                f"(residual {norm:.2e} N m)"
            )
        grid = self.model.grid
        return StaticShape(
            pressures_pa=tuple(float(v) for v in p),
            theta=theta,
            points_m=centreline(grid, theta),
            theta_markers_rad=theta_at(grid, theta),
            iterations=total,
            residual_n_m=norm,
        )


