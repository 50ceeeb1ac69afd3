"""Actuator and gravity models and the moment balance they enter (sections II-III, docs/model.md).

The consistent reading of the paper's l (docs/model.md, "Units") is the moment balance of the
part of the rod beyond each joint s_i, in N m:

    R_i(theta, P) = EJ kappa_i - M_act,i(kappa_i; P) + G_i(theta)            (model eq. M1)

with M_act,i = sum_j side_j d_j F_j(eps_j(kappa_i); P_j) over the muscles spanning s_i, and G_i the
moment about joint i of the weight beyond it (positive when that weight lies toward +y, so it
turns the rod toward -theta). R = 0 is the statics; l = -R / (rho J) is the controller's
"actual input" (eq. l*), affine in P for a given shape; and -D R (D the first difference) is the
generalised joint force the plant integrates. One function, three users: no second copy of the
physics.
"""

from __future__ import annotations

import numpy as np

from core.kinematics import Grid, joint_curvature, make_grid
from core.params import RigParams

__all__ = ["muscle_shape_factor", "muscle_force", "MuscleColumns", "RodModel"]


# Beyond eps_max the plant keeps the law's own continuation, capped here (docs/model.md).
_EPS_CAP = 0.5


def muscle_shape_factor(eps: np.ndarray, a: float, b: float, eps_max: float,
                        slack: bool = True) -> np.ndarray:
    """[a (1 - eps)^2 - b], the ideal McKibben law's contraction factor, shape of ``eps``.

    ``slack=True`` (the controller's model, the paper's validity range): held at 0 beyond
    eps_max, the muscle cannot push. ``slack=False`` (the plant): the law continues below zero
    beyond eps_max, the pressurised chambers resisting over-contraction, so the arm cannot
    whip past the contraction limit; equilibria with eps <= eps_max are the same either way.
    """
    e = np.asarray(eps, dtype=float)
    if slack:
        e = np.minimum(e, eps_max)
        return np.maximum(a * (1.0 - e) ** 2 - b, 0.0)
    e = np.minimum(e, _EPS_CAP)
    return a * (1.0 - e) ** 2 - b


def muscle_force(pressure_pa: float, eps: np.ndarray, *, radius_m: float, a: float, b: float,
                 eps_max: float, force_scale: float = 1.0, dead_zone_pa: float = 0.0) -> np.ndarray:
    """F_ideal = pi r0^2 P [a (1 - eps)^2 - b] (section III-B), N, with calibration knobs."""
    p_eff = max(pressure_pa - dead_zone_pa, 0.0)
    return force_scale * np.pi * radius_m**2 * p_eff * muscle_shape_factor(eps, a, b, eps_max)


class MuscleColumns:
    """Each muscle's constants as (m, 1) columns, so that every muscle evaluates in one
    expression over the joints (the plants call these thousands of times a second). One table
    for the controller's model and both plants, whatever points they evaluate the rod at."""

    def __init__(self, muscles, length_m: float) -> None:
        col = lambda values: np.array(values, dtype=float)[:, None]  # noqa: E731
        self.side = col([m.side for m in muscles])
        self.offset = col([m.offset_m for m in muscles])
        self.a = col([m.coefficient_a for m in muscles])
        self.b = col([m.coefficient_b for m in muscles])
        self.eps_max = col([m.max_contraction for m in muscles])
        self.force_per_pa = col([m.force_scale * m.area_m2 for m in muscles])
        self.dead_zone = np.array([m.dead_zone_pa for m in muscles])
        self._span_m = [(m.span_start_m, m.span_end_m) for m in muscles]
        self._length_m = float(length_m)

    def span(self, s_m: np.ndarray) -> np.ndarray:
        """(m, len(s)) 1 where a muscle spans the point s, else 0; 1/2 at a point on the end of
        a span inside the rod (a section's boundary), where the muscle's end cap sits: the
        muscles of two sections meeting at one joint share it, as the midpoint rule of the
        moment's jump there would, instead of both acting in full."""
        s = np.asarray(s_m, dtype=float)
        rows = []
        for a, b in self._span_m:
            inside = ((s >= a - 1e-12) & (s <= b + 1e-12)).astype(float)
            for end in (a, b):
                if 1e-12 < end < self._length_m - 1e-12:
                    inside[np.abs(s - end) <= 1e-12] *= 0.5
            rows.append(inside)
        return np.array(rows, dtype=float).reshape(len(self._span_m), s.size)

    def moment_per_pa(self, s_m: np.ndarray) -> np.ndarray:
        """side d pi r0^2 (force scale) at each point, N m / Pa, before the law's factor."""
        return self.side * self.offset * self.force_per_pa * self.span(s_m)

    def contraction(self, kappa: np.ndarray) -> np.ndarray:
        """(m, len(kappa)) contraction of each muscle: eps = d max(side kappa, 0)."""
        return np.maximum(self.side * kappa, 0.0) * self.offset

    def effective_pressures(self, pressures_pa) -> np.ndarray:
        """P beyond each muscle's dead zone, Pa: the quantity the moment is linear in."""
        return np.maximum(np.asarray(pressures_pa, dtype=float) - self.dead_zone, 0.0)


class RodModel:
    """The rod + muscles + gravity on a grid, for one rig.

    Arrays are over the n joints (moments, curvature) or the n segments (theta).
    """

    def __init__(self, rig: RigParams, n_nodes: int | None = None, *,
                 slack_muscles: bool = True) -> None:
        self.rig = rig
        self.slack = slack_muscles
        self.grid: Grid = make_grid(rig, n_nodes)
        g = self.grid
        n = g.n
        rod = rig.rod
        self.ej = rod.bending_stiffness_n_m2
        self.rho_j = rod.rotational_inertia_kg_m
        self.segment_mass_kg = rod.density_kg_m3 * rod.area_m2 * g.ds
        # S_k = sum_l m_l c_lk: the mass "beyond" segment k seen from its own joint, with the
        # segment itself counting half (its centre lies ds/2 past the joint).
        self.mass_beyond = self.segment_mass_kg * (n - 1 - np.arange(n) + 0.5)
        self.muscles = MuscleColumns(rig.muscles, rig.rod.length_m)
        self.n_muscles = len(rig.muscles)
        mc = self.muscles
        self._eps_limit = mc.eps_max if slack_muscles else np.full_like(mc.eps_max, _EPS_CAP)
        self._span = mc.span(g.s_joints)
        self._moment_per_pa = mc.moment_per_pa(g.s_joints)
        self._upper = np.triu(np.ones((n, n)))
        self._gds = rig.rod.gravity_m_s2 * g.ds * self.mass_beyond
        idx = np.arange(n)
        self._diag, self._sub = (idx, idx), (idx[1:], idx[:-1])

    # -- pressures -----------------------------------------------------------------------
    def effective_pressures(self, pressures_pa: np.ndarray) -> np.ndarray:
        """P beyond each muscle's dead zone, (N,), Pa: the quantity the moment is linear in."""
        return self.muscles.effective_pressures(pressures_pa)

    # -- moments -------------------------------------------------------------------------
    def curvature(self, theta: np.ndarray) -> np.ndarray:
        return joint_curvature(self.grid, theta)

    def _contraction(self, kappa: np.ndarray) -> np.ndarray:
        """(N, n) contraction of each muscle (kinematics.contraction, all muscles at once)."""
        return self.muscles.contraction(kappa)

    def actuator_matrix(self, kappa: np.ndarray) -> np.ndarray:
        """B (n, N), N m / Pa: M_act = B @ P_eff for the current curvature (eq. l*, linear in P)."""
        mc = self.muscles
        factor = muscle_shape_factor(self._contraction(kappa), mc.a, mc.b, mc.eps_max,
                                     self.slack)
        return (self._moment_per_pa * factor).T

    def actuator_stiffness(self, kappa: np.ndarray, p_eff: np.ndarray) -> np.ndarray:
        """dM_act/dkappa at each joint, N m^2 (<= 0: the muscle law stiffens the rod)."""
        eps = self._contraction(kappa)
        mc = self.muscles
        active = (mc.side * kappa > 0) & (eps < self._eps_limit)
        # d/dkappa [side d F(eps)] with d eps/d kappa = side d and dF/d eps = -2 a (1 - eps).
        per = -2.0 * mc.a * (1.0 - eps) * mc.offset**2 * mc.force_per_pa * self._span
        return np.sum(np.where(active, per, 0.0) * p_eff[:, None], axis=0)

    def gravity_moment(self, theta: np.ndarray) -> np.ndarray:
        """G_i = g ds sum_{k>=i} S_k sin(theta_k), N m (model eq. M2; the paper's l_g with
        the pin's reaction folded in, since we take moments of the part beyond s)."""
        return np.cumsum((self._gds * np.sin(theta))[::-1])[::-1]

    def gravity_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """dG_i/dtheta_k, (n, n): g ds S_k cos(theta_k) for k >= i."""
        return self._upper * (self._gds * np.cos(theta))

    def residual(self, theta: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """R (n,), N m: moment imbalance at each joint (model eq. M1); zero at equilibrium."""
        kappa = self.curvature(theta)
        m_act = self.actuator_matrix(kappa) @ self.effective_pressures(pressures_pa)
        return self.ej * kappa - m_act + self.gravity_moment(theta)

    def residual_jacobian(self, theta: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """dR/dtheta (n, n)."""
        kappa = self.curvature(theta)
        stiff = self.ej - self.actuator_stiffness(kappa, self.effective_pressures(pressures_pa))
        stiff = stiff / self.grid.joint_lengths
        jac = self.gravity_jacobian(theta)
        jac[self._diag] += stiff
        jac[self._sub] -= stiff[1:]
        return jac

    def actual_input(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The affine map P_eff -> l = l0 + B P_eff of eq. (l*), in the paper's 1/(rho J)
        scaling: returns (l0 (n,), B (n, N)). Built from ``residual``'s pieces."""
        kappa = self.curvature(theta)
        l0 = -(self.ej * kappa + self.gravity_moment(theta)) / self.rho_j
        return l0, self.actuator_matrix(kappa) / self.rho_j
