"""Planar rod kinematics on the grid (section II-A, docs/conventions.md).

The rod is discretised as n rigid segments of length ds = L/n. theta_k, the tangent angle of
segment k measured from the downward vertical (positive toward muscle 1), is the state "on the
grid" and lives at the segment centre s_k = (k + 1/2) ds. Joint i (i = 0..n-1) sits at
s = i ds between segment i-1 (or the clamp, for i = 0) and segment i. The tangent is
t = (sin theta, cos theta) in the world frame (y horizontal toward muscle 1, z down), so gravity
is +z and the clamp is the origin.

All functions are pure and take arrays of shape (n,) or (..., n).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.params import MuscleParams, RigParams

__all__ = [
    "Grid",
    "make_grid",
    "centreline",
    "joint_curvature",
    "contraction",
    "theta_at",
    "positions_at",
]


@dataclass(frozen=True)
class Grid:
    """The discretisation: segment centres, joints, and L2 quadrature weights.

    Attributes:
        length_m: L.
        ds: segment length, m.
        s_nodes: (n,) segment centres, m, where theta lives.
        s_joints: (n,) joint positions i*ds, m, where curvature and moments live.
        weights: (n,) quadrature weights of the L2 inner product over the joints (sum = L).
        joint_lengths: (n,) the length each joint's curvature is spread over: ds/2 at the clamp
            (half a segment to the fixed tangent), ds elsewhere.
        clamp_angle_rad: theta(0).
        marker_s_m: (m,) marker positions along s.
    """

    length_m: float
    ds: float
    s_nodes: np.ndarray
    s_joints: np.ndarray
    weights: np.ndarray
    joint_lengths: np.ndarray
    clamp_angle_rad: float
    marker_s_m: np.ndarray

    @property
    def n(self) -> int:
        return int(self.s_nodes.shape[0])


def make_grid(rig: RigParams, n_nodes: int | None = None) -> Grid:
    """The grid for a rig (``n_nodes`` overrides the rig's grid.n_nodes)."""
    n = int(n_nodes or rig.grid.n_nodes)
    L = rig.rod.length_m
    ds = L / n
    s_joints = np.arange(n) * ds
    joint_lengths = np.full(n, ds)
    joint_lengths[0] = ds / 2
    # Trapezoid-like weights on the joints: each joint owns ds, the clamp joint ds/2, and the
    # last joint another ds/2 for the free end where the moment is zero.
    weights = np.full(n, ds)
    weights[0] = ds / 2
    weights[-1] = ds * 1.5 if n > 1 else ds
    weights *= L / weights.sum()
    return Grid(
        length_m=L,
        ds=ds,
        s_nodes=(np.arange(n) + 0.5) * ds,
        s_joints=s_joints,
        weights=weights,
        joint_lengths=joint_lengths,
        clamp_angle_rad=rig.rod.clamp_angle_rad,
        marker_s_m=np.asarray(rig.grid.marker_s_m, dtype=float),
    )


def centreline(grid: Grid, theta: np.ndarray) -> np.ndarray:
    """Joint positions of the rod, shape (n+1, 2): columns (y, z) in m, row 0 the clamp."""
    theta = np.asarray(theta, dtype=float)
    steps = grid.ds * np.stack([np.sin(theta), np.cos(theta)], axis=-1)
    out = np.zeros((theta.shape[-1] + 1, 2))
    out[1:] = np.cumsum(steps, axis=0)
    return out


def joint_curvature(grid: Grid, theta: np.ndarray) -> np.ndarray:
    """Curvature kappa at each joint, 1/m, shape (..., n).

    kappa_0 = (theta_0 - theta_clamp)/(ds/2), kappa_i = (theta_i - theta_{i-1})/ds.
    """
    theta = np.asarray(theta, dtype=float)
    prev = np.concatenate(
        [np.full(theta.shape[:-1] + (1,), grid.clamp_angle_rad), theta[..., :-1]], axis=-1
    )
    return (theta - prev) / grid.joint_lengths


def contraction(kappa: np.ndarray, muscle: MuscleParams) -> np.ndarray:
    """The muscle's contraction ratio eps = d kappa on its concave side, 0 on the convex side.

    Section IV-A: eps = d / r with r the radius of curvature. Muscle 1 (side +1) is on the
    concave side when kappa > 0.
    """
    return np.maximum(muscle.side * np.asarray(kappa, dtype=float), 0.0) * muscle.offset_m


def _theta_profile(grid: Grid, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = np.concatenate([[0.0], grid.s_nodes, [grid.length_m]])
    # The tip carries curvature (the muscles' moment does not vanish there), so theta(L) is
    # extrapolated half a segment past the last centre rather than held.
    tip = theta[-1] + 0.5 * (theta[-1] - theta[-2]) if theta.shape[-1] > 1 else theta[-1]
    th = np.concatenate([[grid.clamp_angle_rad], theta, [tip]])
    return s, th


def theta_at(grid: Grid, theta: np.ndarray, s_query: np.ndarray | None = None) -> np.ndarray:
    """theta(s) by linear interpolation between segment centres (clamp value at s = 0).

    Defaults to the marker positions, giving the (m,) vector the error norm uses.
    """
    s_query = grid.marker_s_m if s_query is None else np.asarray(s_query, dtype=float)
    s, th = _theta_profile(grid, np.asarray(theta, dtype=float))
    return np.interp(s_query, s, th)


def positions_at(grid: Grid, theta: np.ndarray, s_query: np.ndarray | None = None) -> np.ndarray:
    """Rod-frame (y, z) of points at arc length ``s_query`` (default: the markers), (m, 2)."""
    s_query = grid.marker_s_m if s_query is None else np.asarray(s_query, dtype=float)
    pts = centreline(grid, theta)
    s_j = np.arange(pts.shape[0]) * grid.ds
    return np.stack([np.interp(s_query, s_j, pts[:, 0]), np.interp(s_query, s_j, pts[:, 1])], -1)
