"""State estimates: theta(s) from marker observations (section IV), and the contraction estimate.

A ``StateEstimate`` is what the control step consumes, whichever way it was made: from camera
frames (core/vision), or from the plant's true shape plus noise (``--state truth``). It is honest:
an invalid estimate carries its reason and no shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.kinematics import Grid, contraction, theta_at
from core.params import MuscleParams

__all__ = [
    "MarkerObservation",
    "StateEstimate",
    "grid_from_markers",
    "bend_angles",
    "truth_estimate",
    "pratt_circle_fit",
    "signed_curvature_from_points",
    "contraction_from_points",
]


@dataclass(frozen=True)
class MarkerObservation:
    """One detected marker in the image: centre (px), orientation (rad), radius (px).

    ``angle_rad`` is the image angle of the marker's axis (from image +y toward +x, NaN when
    its colours could not be read); ``index`` its number from the clamp (0-based, -1 unknown).
    """

    x_px: float
    y_px: float
    angle_rad: float
    radius_px: float = 0.0
    index: int = -1


@dataclass(frozen=True)
class StateEstimate:
    """The arm's state as the controller sees it.

    Attributes:
        valid: False when the shape cannot be trusted (too few markers, no frame...).
        reason: why it is invalid (None when valid).
        found: number of markers found.
        timestamp_s: capture time of the frame (or sample) it came from.
        theta_markers_rad: (m,) theta at the markers, or None when invalid.
        theta_grid_rad: (n,) theta on the controller's grid, or None when invalid.
        markers: the image observations, ordered from the clamp (empty for truth estimates).
        cross_check_rad: the largest gap between a marker's orientation and the direction
            between its neighbours' centres (NaN when not measured); orientations further off
            than vision.cross_check_rad were replaced by that direction.
        rotations_markers, rotations_grid: a 3D rig's (issue 38) frames R at the markers
            (m, 3, 3) and on the controller's grid (n, 3, 3), world frame (core/rod3d.py);
            None on a planar rig. A 3D estimate's ``theta_*`` hold each frame's bend angle
            from the clamp's tangent (``bend_angles``), what the planar plots and records
            show.
        points_m: a 3D estimate's triangulated marker centres (m, 3), m (None otherwise).
        confidence: a 3D estimate's per-marker confidence in [0, 1] (m,) (None otherwise).
    """

    valid: bool
    reason: str | None
    found: int
    timestamp_s: float
    theta_markers_rad: np.ndarray | None = None
    theta_grid_rad: np.ndarray | None = None
    markers: tuple[MarkerObservation, ...] = field(default_factory=tuple)
    cross_check_rad: float = float("nan")
    rotations_markers: np.ndarray | None = None
    rotations_grid: np.ndarray | None = None
    points_m: np.ndarray | None = None
    confidence: np.ndarray | None = None

    @property
    def three_d(self) -> bool:
        """A 3D rig's estimate (its frames given), not a planar one."""
        return self.rotations_markers is not None

    @staticmethod
    def invalid(reason: str, found: int, timestamp_s: float,
                markers: tuple[MarkerObservation, ...] = ()) -> StateEstimate:
        return StateEstimate(False, reason, found, timestamp_s, None, None, tuple(markers))


def bend_angles(rotations: np.ndarray, clamp_tangent: np.ndarray) -> np.ndarray:
    """Each frame's bend angle (rad): the angle between its tangent (third column, the body's
    axis 3) and the clamp's tangent, in [0, pi]. A 3D shape's one-number summary per marker
    (unsigned: a planar theta's |theta - clamp angle|)."""
    t = np.asarray(rotations, float)[..., :, 2]
    c = np.clip(t @ np.asarray(clamp_tangent, float), -1.0, 1.0)
    return np.arccos(c)


def grid_from_markers(grid: Grid, theta_markers: np.ndarray) -> np.ndarray:
    """theta on the grid's segment centres by linear interpolation of the marker angles,
    anchored at the clamp (theta(0) = clamp angle) and held constant beyond the last marker."""
    s = np.concatenate([[0.0], grid.marker_s_m])
    th = np.concatenate([[grid.clamp_angle_rad], np.asarray(theta_markers, dtype=float)])
    return np.interp(grid.s_nodes, s, th)


def truth_estimate(grid: Grid, theta_grid: np.ndarray, timestamp_s: float,
                   rng: np.random.Generator | None = None,
                   noise_rad: float = 0.0, model_grid: Grid | None = None) -> StateEstimate:
    """An estimate from the plant's true shape: theta at the markers plus Gaussian noise.

    ``grid`` is the plant's (its true clamp angle places the markers); ``model_grid`` the
    controller's, whose clamp angle anchors theta(0) when the markers are interpolated back
    onto the grid, as the camera estimator does with its rig's clamp. Mixing the two would
    put the difference of clamp angles into the first joint's curvature.
    """
    theta_m = theta_at(grid, theta_grid)
    if rng is not None and noise_rad > 0:
        theta_m = theta_m + rng.normal(0.0, noise_rad, theta_m.shape)
    return StateEstimate(True, None, theta_m.shape[0], timestamp_s, theta_m,
                         grid_from_markers(model_grid or grid, theta_m))


def pratt_circle_fit(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Pratt's (1987) algebraic circle fit of (k, 2) points, k >= 3: (centre (2,), radius).

    Minimises sum (A z + B x + C y + D)^2 with z = x^2 + y^2 subject to the Pratt constraint
    B^2 + C^2 - 4 A D = 1, which makes the fit invariant to translation and rotation and keeps
    it finite for nearly straight arcs. Solved by SVD as in Chernov's PrattSVD. Collinear
    points give an infinite radius (and a NaN centre).
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 3 or not np.all(np.isfinite(p)):
        raise ValueError(f"pratt_circle_fit needs (k >= 3, 2) finite points, got {p.shape}")
    centroid = p.mean(axis=0)
    q = p - centroid
    scale = float(np.sqrt(np.mean(np.sum(q**2, axis=1))))
    if scale == 0.0:
        raise ValueError("pratt_circle_fit: all points coincide")
    q = q / scale  # conditioning only; undone below
    z = np.sum(q**2, axis=1)
    m = np.column_stack([z, q[:, 0], q[:, 1], np.ones(len(q))])
    _, sv, vt = np.linalg.svd(m, full_matrices=False)
    v = vt.T
    if sv[3] / sv[0] < 1e-12:
        a = v[:, 3]
    else:
        w = v @ np.diag(sv) @ vt
        n_inv = np.array([[0, 0, 0, -0.5], [0, 1, 0, 0], [0, 0, 1, 0], [-0.5, 0, 0, 0]])
        evals, evecs = np.linalg.eig(w @ n_inv @ w)
        order = np.argsort(evals.real)
        # The smallest non-negative eigenvalue of the pencil: the second, since one is negative.
        a = evecs[:, order[1]].real
        a = v @ np.diag(1.0 / sv) @ vt @ a
    disc = a[1] ** 2 + a[2] ** 2 - 4 * a[0] * a[3]
    if abs(a[0]) < 1e-12 * np.sqrt(max(disc, 1e-300)):
        return np.full(2, np.nan), float("inf")
    centre = -a[1:3] / (2 * a[0])
    radius = float(np.sqrt(disc) / (2 * abs(a[0])))
    return centroid + scale * centre, scale * radius


def signed_curvature_from_points(points_yz: np.ndarray) -> float:
    """Curvature (1/m) of the Pratt circle through rod-frame (k, 2) points (y, z) ordered
    from the clamp, positive when the arc turns toward +theta (muscle 1 on the concave side)."""
    p = np.asarray(points_yz, dtype=float)
    centre, radius = pratt_circle_fit(p)
    if not np.isfinite(radius):
        return 0.0
    t = p[-1] - p[0]
    mid = p[len(p) // 2]
    # For tangent t = (sin th, cos th), d t / d th = (cos th, -sin th): the centre of a
    # positive-curvature arc lies on that side.
    normal = np.array([t[1], -t[0]])
    side = np.sign(np.dot(centre - mid, normal)) or 1.0
    return float(side / radius)


def contraction_from_points(points_yz: np.ndarray, muscle: MuscleParams) -> float:
    """The paper's contraction estimate eps = d / r (section IV-A) of ``muscle`` over the
    section through ``points_yz``: 0 when the muscle is on the convex side."""
    return float(contraction(signed_curvature_from_points(points_yz), muscle))
