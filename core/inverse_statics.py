"""Inverse statics: the pressures the controller's model says hold a given shape (issue 34).

The tracking feedforward (docs/model.md, "Tracking") pulls the QP toward the static pressures
of the target shape at t + lead. On a lab's arm the only pressures anyone has for a shape are
the model's: the shape is recorded, the pressures that made it are not the arm's equilibrium
under the model. So the feedforward is the model's answer, never the plant's generating
pressures (which on a simulated plant would be an oracle: the Cosserat rod's own).

The model's moment balance R(theta, P) = EJ kappa + G(theta) - B(kappa) P_eff (models.py,
eq. M1) is affine in P_eff for a given shape, so the pressures that best hold theta are a
bounded linear least-squares problem over the joints with the L2 quadrature weights, the same
norm the QP uses: min || sqrt(w) R(theta, P) || subject to 0 <= P_eff <= P_max - dead zone.
Exact when the shape is an equilibrium of the model; the nearest the model can do when not.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import lsq_linear

from core.models import RodModel
from core.params import RigParams

__all__ = ["InverseStatics"]


class InverseStatics:
    """The model's pressures (N,), Pa, for a shape theta (n,) on the model's grid."""

    def __init__(self, rig: RigParams, n_nodes: int | None = None) -> None:
        # The controller's model: its grid, its (slack) muscle law, no [plant] section.
        self.model = RodModel(rig, n_nodes, slack_muscles=True)
        self.dead_zone_pa = np.array([m.dead_zone_pa for m in rig.muscles])
        top = np.minimum(np.array(rig.max_pressures_pa), rig.controller.max_pressure_pa)
        self.p_max_eff_pa = np.maximum(top - self.dead_zone_pa, 0.0)
        self._sqrt_w = np.sqrt(self.model.grid.weights / self.model.grid.length_m)

    def pressures(self, theta: np.ndarray) -> np.ndarray:
        """Commanded pressures (dead zone added back where a muscle is used), Pa."""
        theta = np.asarray(theta, float)
        kappa = self.model.curvature(theta)
        passive = self.model.ej * kappa + self.model.gravity_moment(theta)  # what P must hold
        b = self.model.actuator_matrix(kappa)
        # Scaled to the pressure box so the columns are O(1) whatever the units.
        a = self._sqrt_w[:, None] * b * self.p_max_eff_pa
        res = lsq_linear(a, self._sqrt_w * passive, bounds=(0.0, 1.0), method="bvls")
        p_eff = np.clip(res.x, 0.0, 1.0) * self.p_max_eff_pa
        return np.where(p_eff > 0.0, p_eff + self.dead_zone_pa, 0.0)
