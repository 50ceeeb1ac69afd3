"""Online model correction in 3D (issue 38; beyond the paper): core/model_correction.py's
integral action on the moment balance, for core/rod3d.py's residual (docs/model.md, "Model
correction", its 3D paragraph).

The planar correction carries over component by component. At an equilibrium of the real arm
its moment balance is zero, so the model's residual r_model(R, P) (n, 3) (3D-M1, segment i's
frame at joint i) read there, at the measured shape and the pressures holding it, is the
model's error. b (n, 3) is its low-pass, updated only while the arm is still, and the 3D
controller's actual input becomes l = -(r_model - b) / (rho J) (core/controller3d.py): at a
steady state the corrected l is zero, and the P form's offset (model error) / k goes.

What differs from the plane:
- The shape the stillness test smooths is phi_k = sum_{i<=k} u_i (n, 3), u_i = log(R_{i-1}^T
  R_i) the joints' turns: on a planar shape it is theta_k minus the clamp's angle along axis 1,
  so the test's rms change (over the joints, of |d phi|) is the planar one; unlike log R_k it
  does not wrap at half a turn. Same smoothing, window and threshold as the plane.
- Twist (component 3): b is estimated on all three components, but only the two bends are
  applied and guarded. The muscles pull along the backbone and have no twist authority on a
  straight rod (the actuator matrix's twist row is -F d^2 kappa_3 / lambda, zero at zero twist,
  and tiny on the stiffened backbone's shapes): a twist error in l cannot be realized by any
  pressure, so correcting it would only move the QP's pressures and gains to fit what they
  cannot, and a wind-up fraction of an authority of ~0 would fault on the noise alone. The
  estimated twist part stays readable (``estimate_n_m[:, 2]``) for the record.
- Wind-up: the authority is per bend component, the largest moment one side's muscles give
  along that body axis at some joint at P_max, uncontracted (``authority_n_m_3d``); the guard
  fires when |b| of either bend component at some joint exceeds the fraction of its own.
"""

from __future__ import annotations

import numpy as np

from core.model_correction import StillArm
from core.rod3d import Rod3DModel

__all__ = ["MomentCorrection3D", "authority_n_m_3d", "BEND_COMPONENTS"]

# The body axes the correction acts on: the two bends (axis 3 is the twist: module docstring).
BEND_COMPONENTS = (0, 1)


def authority_n_m_3d(model: Rod3DModel, p_max_eff_pa: np.ndarray) -> np.ndarray:
    """(3,) N m: per body component, the largest moment one side's muscles give together at
    any joint at their effective P_max on the straight rod (the planar ``authority_n_m``
    per axis). The twist entry is 0 there: the muscles have no twist authority."""
    b0 = model.actuator_matrix(np.zeros((model.grid.n, 3))) * np.asarray(p_max_eff_pa, float)
    pos = np.sum(np.maximum(b0, 0.0), axis=2)  # (n, 3)
    neg = np.sum(np.maximum(-b0, 0.0), axis=2)
    return np.maximum(np.max(pos, axis=0), np.max(neg, axis=0))


class MomentCorrection3D:
    """The 3D model's moment error, estimated from (shape, applied pressure) pairs.

    ``estimate_n_m`` (n, 3): the low-pass of the residual on all three body components;
    ``bias_n_m`` (n, 3): what the controller applies, the estimate's bends with the twist
    component zero (module docstring). Arguments as core.model_correction.MomentCorrection,
    in control periods.
    """

    def __init__(self, model: Rod3DModel, *, time_constant_periods: float = 15.0,
                 smoothing_periods: float = 5.0, still_rad: float = 0.01,
                 lag_periods: float = 4.5, window_periods: int = 10) -> None:
        self.model = model
        n = model.grid.n
        self.estimate_n_m = np.zeros((n, 3))
        self.bias_n_m = np.zeros((n, 3))
        self._gain = 1.0 - np.exp(-1.0 / time_constant_periods)
        self._still = StillArm(model.n_muscles, smoothing_periods=smoothing_periods,
                               still_rad=still_rad, lag_periods=lag_periods,
                               window_periods=window_periods)
        self.updates = 0

    def peak_n_m(self) -> np.ndarray:
        """(3,) the largest |b| over the joints per component, N m (twist: of the estimate)."""
        return np.max(np.abs(self.estimate_n_m), axis=0)

    def wound_up(self, limit_n_m: np.ndarray) -> bool:
        """Whether a bend component of b exceeds its ``limit_n_m`` (3,) at some joint."""
        peak = self.peak_n_m()
        limit = np.asarray(limit_n_m, float)
        return bool(any(peak[a] > limit[a] for a in BEND_COMPONENTS))

    def reset(self) -> None:
        self.estimate_n_m[:] = 0.0
        self.bias_n_m[:] = 0.0
        self._still.reset()
        self.updates = 0

    def update(self, rotations: np.ndarray, applied_pa: np.ndarray) -> bool:
        """One period's shape (n, 3, 3) and the pressures commanded in the period before
        (N,), Pa; returns whether the estimate moved (the arm was still)."""
        rotations = np.asarray(rotations, float)
        phi = np.cumsum(self.model.joint_rotation_vectors(rotations), axis=0)
        if not self._still.observe(phi, applied_pa):
            return False
        # At the newest (noisy) shape, the one l is evaluated at, as in the plane.
        residual = self.model.residual(rotations, self._still.applied_pa)
        self.estimate_n_m += self._gain * (residual - self.estimate_n_m)
        self.bias_n_m[:, list(BEND_COMPONENTS)] = self.estimate_n_m[:, list(BEND_COMPONENTS)]
        self.updates += 1
        return True
