"""One control period as a pure function, and the safety rules around it.

``control_step(controller, estimate, target, velocity)`` turns the newest state estimate into
the pressures to command plus diagnostics. It holds no clock and no thread: the server's runner
thread and the experiments call it, time it, and act on its ``fault``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.controller import WINDUP_STATUS, QPController, QPResult
from core.estimation import StateEstimate, grid_from_markers
from core.kinematics import Grid
from core.rod3d import so3_log
from core.statics import StaticsSolver

__all__ = [
    "Target",
    "target_from_pressures",
    "target_from_markers",
    "error_norm",
    "error_norm_of",
    "error_axes",
    "centreline3d",
    "VelocityEstimator",
    "StepOutput",
    "control_step",
]


@dataclass(frozen=True)
class Target:
    """A desired static shape theta*(s): at the markers (m,) and on the grid (n,)."""

    theta_markers_rad: np.ndarray
    theta_grid_rad: np.ndarray
    source: str  # "pressure" | "markers" | "capture" | "named" | "direction"
    pressures_pa: tuple[float, ...] | None = None  # one per muscle, when made by pressures
    # A 3D rig's target (issue 38): its frames at the markers (m, 3, 3) and on the grid
    # (n, 3, 3), world frame (core/rod3d.py), and the tip (3,) m; ``theta_*`` then hold the
    # frames' bend angles (core.estimation.bend_angles). None on a planar rig.
    rotations_markers: np.ndarray | None = None
    rotations_grid: np.ndarray | None = None
    tip_m: tuple[float, float, float] | None = None

    @property
    def three_d(self) -> bool:
        return self.rotations_markers is not None


def target_from_pressures(statics: StaticsSolver, pressures_pa) -> Target:
    """The static shape the model predicts at known pressures (the paper's targets)."""
    shape = statics.solve(pressures_pa)
    return Target(shape.theta_markers_rad, shape.theta, "pressure",
                  tuple(float(v) for v in shape.pressures_pa))


def target_from_markers(grid: Grid, theta_markers_rad, source: str = "markers") -> Target:
    """A target given as theta at the markers, interpolated to the grid like an estimate."""
    th = np.asarray(theta_markers_rad, dtype=float)
    if th.shape != grid.marker_s_m.shape:
        raise ValueError(f"theta_markers_rad needs {grid.marker_s_m.size} values, got {th.size}")
    if not np.all(np.isfinite(th)):
        raise ValueError("theta_markers_rad must be finite numbers")
    return Target(th, grid_from_markers(grid, th), source)


def error_norm(theta_markers_rad: np.ndarray, target: Target) -> float:
    """The paper's error measure: the Euclidean norm over the markers of the angle error (rad),
    each error wrapped to (-pi, pi]."""
    d = np.asarray(theta_markers_rad, float) - target.theta_markers_rad
    d = (d + np.pi) % (2 * np.pi) - np.pi
    return float(np.linalg.norm(d))


def error_norm_of(estimate: StateEstimate, target: Target) -> float:
    """The paper's ||e|| of a valid estimate against a target: over the markers, each error
    the wrapped angle difference on a planar rig, the rotation angle of R*^T R on a 3D one
    (its reduction: |theta - theta*| on a planar shape)."""
    if target.three_d != estimate.three_d:
        raise ValueError("a 3D target needs a 3D estimate, and a planar one a planar estimate")
    if target.three_d:
        rel = np.swapaxes(target.rotations_markers, -1, -2) @ estimate.rotations_markers
        return float(np.linalg.norm(np.linalg.norm(so3_log(rel), axis=-1)))
    return error_norm(estimate.theta_markers_rad, target)


def error_axes(estimate: StateEstimate, target: Target) -> np.ndarray | None:
    """A 3D estimate's error per bending plane: the norm over the markers of each body-frame
    component of log(R*^T R) (rad): (bend about body axis 1, bend about axis 2, twist). None
    for a planar pair (its one plane is ``error_norm``)."""
    if not (target.three_d and estimate.three_d):
        return None
    rel = np.swapaxes(target.rotations_markers, -1, -2) @ estimate.rotations_markers
    return np.linalg.norm(so3_log(rel), axis=0)


def centreline3d(ds_m: float, rotations: np.ndarray) -> np.ndarray:
    """(n+1, 3) joint positions of segment frames (n, 3, 3), m, row 0 the clamp
    (core/rod3d.py ``Rod3DModel.centreline``, for one shape)."""
    steps = ds_m * np.asarray(rotations, float)[:, :, 2]
    return np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])


@dataclass
class VelocityEstimator:
    """omega(s) from successive estimates: a finite difference low-passed with time constant
    ``tau_s`` (camera noise would otherwise dominate the PD form's velocity term)."""

    tau_s: float = 0.1
    _theta: np.ndarray | None = None
    _t: float | None = None
    omega: np.ndarray | None = None

    def update(self, theta_grid: np.ndarray, t: float) -> np.ndarray:
        if self._theta is None or self._t is None or t <= self._t:
            self._theta, self._t = theta_grid.copy(), t
            self.omega = np.zeros_like(theta_grid)
            return self.omega
        dt = t - self._t
        raw = (theta_grid - self._theta) / dt
        a = dt / (self.tau_s + dt)
        self.omega = (1 - a) * self.omega + a * raw
        self._theta, self._t = theta_grid.copy(), t
        return self.omega

    def reset(self) -> None:
        self._theta = self._t = self.omega = None


@dataclass(frozen=True)
class StepOutput:
    """What one period decided. ``fault`` is None when the command is the controller's; else
    the reason, and ``command_pa`` is the safe pressure."""

    command_pa: np.ndarray  # (N,) clamped to [0, P_max]
    error_norm: float  # nan when the estimate is invalid
    qp: QPResult | None
    fault: str | None


def control_step(controller: QPController, estimate: StateEstimate, target: Target,
                 omega: np.ndarray | None = None, *, target_rate: np.ndarray | None = None,
                 feedforward_pa=None, feedforward_weight: float = 0.0) -> StepOutput:
    """One period: estimate -> QP -> pressures. Never raises for bad data: an invalid estimate
    or a failed solve is a fault with the safe pressure. ``target_rate`` (n,) d theta*/dt of a
    moving target (the PD form's omega*), ``feedforward_pa``/``feedforward_weight`` the
    tracking feedforward (core/controller.py); all three default to the static-target QP."""
    safe = controller.safe_pressures()
    if not estimate.valid or estimate.theta_grid_rad is None:
        return StepOutput(safe, float("nan"), None, estimate.reason or "invalid estimate")
    err = error_norm(estimate.theta_markers_rad, target)
    pd = controller.config.mode == "pd"
    qp = controller.solve(estimate.theta_grid_rad, target.theta_grid_rad,
                          omega if pd else None,
                          omega_target=target_rate if pd else None,
                          feedforward_pa=(None if feedforward_pa is None
                                          else np.asarray(feedforward_pa, float)),
                          feedforward_weight=feedforward_weight)
    if not qp.solved:
        # A wound-up correction is the controller refusing its model, not the solver failing.
        fault = qp.status if qp.status.startswith(WINDUP_STATUS) else f"solver failure: {qp.status}"
        return StepOutput(safe, err, qp, fault)
    # Already within [0, P_max] per channel: the QP's one clamp (QPController.command_pressures).
    return StepOutput(qp.pressures_pa.copy(), err, qp, None)
