"""The paper's controller in its 3D form (core/controller3d.py ``QPController3D``) on the
controller interface (core/controllers/api.py), for a rig whose muscles sit around the
backbone (issue 38): ``paper3d`` (the P form) and ``paper3d_pd`` (the PD form).

Each period it is given the estimate's segment frames (``StateEstimate.rotations_grid``, from
the two cameras: core/vision/estimator3d.py) and the target's (``Target.rotations_grid``), and
returns the QP's pressures unchanged. On a planar rig's estimate (no frames) the frames are
the planar shape's (core/rod3d.py ``planar_rotations``): the 3D QP then gives the planar QP's
commands to round-off (tests/core/test_controller3d.py), so these controllers run on either
rig. The PD form's angular velocities are the frames' finite difference,
omega_i = vee(log(R_i,prev^T R_i)) / dt in each segment's body frame, low-passed with the
planar velocity estimate's time constant (core.loop.VelocityEstimator, 0.1 s): camera noise
would otherwise dominate its velocity term. A tracking target is not carried to 3D here: the
target is the trial's fixed shape.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from core.controller import WINDUP_STATUS
from core.controller3d import QPController3D
from core.controllers.api import Controller, ControllerContext, ControllerInput, ControllerOutput
from core.loop import Target, VelocityEstimator
from core.rod3d import MuscleLayout3D, planar_rotations, so3_log

__all__ = ["Paper3DP", "Paper3DPD", "AngularVelocity3D", "frames_of"]


def frames_of(theta_grid_rad: np.ndarray | None, rotations: np.ndarray | None) -> np.ndarray:
    """The segment frames of an estimate or target: its own (3D), else the planar shape's."""
    if rotations is not None:
        return np.asarray(rotations, float)
    if theta_grid_rad is None:
        raise ValueError("no shape: neither frames nor theta")
    return planar_rotations(np.asarray(theta_grid_rad, float))


@dataclasses.dataclass
class AngularVelocity3D:
    """Body angular velocities (n, 3) from successive segment frames, low-passed."""

    tau_s: float = VelocityEstimator().tau_s
    _rot: np.ndarray | None = None
    _t: float | None = None
    omega: np.ndarray | None = None

    def update(self, rotations: np.ndarray, t: float) -> np.ndarray:
        if self._rot is None or self._t is None or t <= self._t:
            self._rot, self._t = rotations.copy(), t
            self.omega = np.zeros((rotations.shape[0], 3))
            return self.omega
        dt = t - self._t
        raw = so3_log(np.swapaxes(self._rot, -1, -2) @ rotations) / dt
        a = dt / (self.tau_s + dt)
        self.omega = (1 - a) * self.omega + a * raw
        self._rot, self._t = rotations.copy(), t
        return self.omega

    def reset(self) -> None:
        self._rot = self._t = self.omega = None


class _Paper3D(Controller):
    version = "1"
    mode = "p"
    dimensions = (2, 3)

    def __init__(self, params: Any, context: ControllerContext) -> None:
        super().__init__(params, context)
        self.config = dataclasses.replace(context.config, mode=self.mode)
        self.layout = MuscleLayout3D.from_rig(context.rig)
        self.qp = QPController3D(context.rig, self.layout, self.config)
        self.velocity = AngularVelocity3D()
        # The target whose frames are kept (the object itself: an id could be reused).
        self._target: Target | None = None
        self._target_frames: np.ndarray | None = None

    def reset(self) -> None:
        # A fresh QP (no warm start, no model-correction estimate), as a trial's controller is.
        self.qp = QPController3D(self.context.rig, self.layout, self.config)
        self.velocity.reset()

    def _target_of(self, target: Target) -> np.ndarray:
        if self._target is not target or self._target_frames is None:
            self._target_frames = frames_of(target.theta_grid_rad, target.rotations_grid)
            self._target = target
        return self._target_frames

    def compute(self, inp: ControllerInput) -> ControllerOutput:
        est = inp.estimate
        rot = frames_of(est.theta_grid_rad, est.rotations_grid)
        omega = self.velocity.update(rot, est.timestamp_s) if self.mode == "pd" else None
        qp = self.qp.solve(rot, self._target_of(inp.target), omega,
                           omega_target=None if omega is None else np.zeros_like(omega))
        record = {"gain_max": float(np.max(qp.gain)) if qp.gain is not None else None,
                  "residual": (float(qp.realizability_residual)
                               if qp.solved else None),
                  "iterations": int(qp.iterations), "status": qp.status}
        if not qp.solved:
            fault = (qp.status if qp.status.startswith(WINDUP_STATUS)
                     else f"solver failure: {qp.status}")
            return ControllerOutput(qp.pressures_pa, record, fault)
        return ControllerOutput(qp.pressures_pa.copy(), record)


class Paper3DP(_Paper3D):
    """The paper's P form, in 3D."""

    name = "paper3d"


class Paper3DPD(_Paper3D):
    """The paper's PD form, in 3D."""

    name = "paper3d_pd"
    mode = "pd"
