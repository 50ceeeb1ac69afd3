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

from dataclasses import dataclass

import numpy as np

from core.kinematics import Grid, joint_curvature, make_grid
from core.params import RigParams

__all__ = ["muscle_shape_factor", "muscle_force", "RodModel"]


def muscle_shape_factor(eps: np.ndarray, a: float, b: float, eps_max: float) -> np.ndarray:
    """[a (1 - eps)^2 - b], the ideal McKibben law's contraction factor, held at 0 beyond
    eps_max (the fabric cannot push), shape of ``eps``."""
    e = np.minimum(np.asarray(eps, dtype=float), eps_max)
    return np.maximum(a * (1.0 - e) ** 2 - b, 0.0)


def muscle_force(pressure_pa: float, eps: np.ndarray, *, radius_m: float, a: float, b: float,
                 eps_max: float, force_scale: float = 1.0, dead_zone_pa: float = 0.0) -> np.ndarray:
    """F_ideal = pi r0^2 P [a (1 - eps)^2 - b] (section III-B), N, with calibration knobs."""
    p_eff = max(pressure_pa - dead_zone_pa, 0.0)
    return force_scale * np.pi * radius_m**2 * p_eff * muscle_shape_factor(eps, a, b, eps_max)


@dataclass(frozen=True)
class _MuscleArrays:
    side: float
    offset_m: float
    a: float
    b: float
    eps_max: float
    force_per_pa: float  # force_scale * pi r0^2, N/Pa
    dead_zone_pa: float
    span_mask: np.ndarray  # (n,) 1 where the muscle spans the joint


class RodModel:
    """The rod + muscles + gravity on a grid, for one rig.

    Arrays are over the n joints (moments, curvature) or the n segments (theta).
    """

    def __init__(self, rig: RigParams, n_nodes: int | None = None) -> None:
        self.rig = rig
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
        self.muscles = tuple(
            _MuscleArrays(
                side=float(m.side),
                offset_m=m.offset_m,
                a=m.coefficient_a,
                b=m.coefficient_b,
                eps_max=m.max_contraction,
                force_per_pa=m.force_scale * m.area_m2,
                dead_zone_pa=m.dead_zone_pa,
                span_mask=((g.s_joints >= m.span_start_m - 1e-12)
                           & (g.s_joints <= m.span_end_m + 1e-12)).astype(float),
            )
            for m in rig.muscles
        )

    # -- pressures -----------------------------------------------------------------------
    def effective_pressures(self, pressures_pa: np.ndarray) -> np.ndarray:
        """P beyond each muscle's dead zone, (2,), Pa: the quantity the moment is linear in."""
        p = np.asarray(pressures_pa, dtype=float)
        dz = np.array([m.dead_zone_pa for m in self.muscles])
        return np.maximum(p - dz, 0.0)

    # -- moments -------------------------------------------------------------------------
    def curvature(self, theta: np.ndarray) -> np.ndarray:
        return joint_curvature(self.grid, theta)

    def actuator_matrix(self, kappa: np.ndarray) -> np.ndarray:
        """B (n, 2), N m / Pa: M_act = B @ P_eff for the current curvature (eq. l*, linear in P)."""
        cols = []
        for m in self.muscles:
            eps = np.maximum(m.side * kappa, 0.0) * m.offset_m
            factor = muscle_shape_factor(eps, m.a, m.b, m.eps_max)
            cols.append(m.side * m.offset_m * m.force_per_pa * factor * m.span_mask)
        return np.stack(cols, axis=-1)

    def actuator_stiffness(self, kappa: np.ndarray, p_eff: np.ndarray) -> np.ndarray:
        """dM_act/dkappa at each joint, N m^2 (<= 0: the muscle law stiffens the rod)."""
        out = np.zeros_like(kappa)
        for m, p in zip(self.muscles, p_eff, strict=True):
            eps = np.maximum(m.side * kappa, 0.0) * m.offset_m
            active = (m.side * kappa > 0) & (eps < m.eps_max)
            # d/dkappa of side d F(eps(kappa)) = side d * force_per_pa P * (-2a(1-eps)) * side d
            out += np.where(active, -2.0 * m.a * (1.0 - eps) * m.offset_m**2
                            * m.force_per_pa * p, 0.0) * m.span_mask
        return out

    def gravity_moment(self, theta: np.ndarray) -> np.ndarray:
        """G_i = g ds sum_{k>=i} S_k sin(theta_k), N m (model eq. M2; the paper's l_g with
        the pin's reaction folded in, since we take moments of the part beyond s)."""
        terms = self.rig.rod.gravity_m_s2 * self.grid.ds * self.mass_beyond * np.sin(theta)
        return np.cumsum(terms[::-1])[::-1]

    def gravity_jacobian(self, theta: np.ndarray) -> np.ndarray:
        """dG_i/dtheta_k, (n, n): g ds S_k cos(theta_k) for k >= i."""
        col = self.rig.rod.gravity_m_s2 * self.grid.ds * self.mass_beyond * np.cos(theta)
        return np.triu(np.broadcast_to(col, (col.size, col.size)))

    def residual(self, theta: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """R (n,), N m: moment imbalance at each joint (model eq. M1); zero at equilibrium."""
        kappa = self.curvature(theta)
        m_act = self.actuator_matrix(kappa) @ self.effective_pressures(pressures_pa)
        return self.ej * kappa - m_act + self.gravity_moment(theta)

    def residual_jacobian(self, theta: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """dR/dtheta (n, n)."""
        n = self.grid.n
        kappa = self.curvature(theta)
        stiff = (self.ej - self.actuator_stiffness(kappa, self.effective_pressures(pressures_pa)))
        stiff = stiff / self.grid.joint_lengths
        jac = self.gravity_jacobian(theta)
        idx = np.arange(n)
        jac[idx, idx] += stiff
        jac[idx[1:], idx[:-1]] -= stiff[1:]
        return jac

    def actual_input(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The affine map P_eff -> l = l0 + B P_eff of eq. (l*), in the paper's 1/(rho J)
        scaling: returns (l0 (n,), B (n, 2)). Built from ``residual``'s pieces."""
        kappa = self.curvature(theta)
        l0 = -(self.ej * kappa + self.gravity_moment(theta)) / self.rho_j
        return l0, self.actuator_matrix(kappa) / self.rho_j
