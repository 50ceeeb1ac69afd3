"""A 3D rig's state estimate from the plant's true frames (``--state truth`` on a 3D rig,
issue 38): the 3D form of core.estimation.truth_estimate, and the frames the loop compares.

Two cameras of marker centres see the centreline, not the rod's twist about it. So every 3D
frame the loop compares (the camera's estimate, core/vision/estimator3d.py; this truth
estimate; a target, core/target3d.py) is the *observable* frame: the clamp's carried along
the centreline's tangents by parallel transport (core.rod3d.transport_frames), then onto the
grid by the same geodesic rule. Compared with the true frames a target's twist would count as
error the cameras cannot see (1.05 of ||e|| on a 1.5/1/0 kPa shape whose tip twists 28 deg),
and the loop could never reach it.

The frames at the markers (core.rod3d.frames_at, from the plant's segments), each turned by a
seeded exp(N(0, noise^2 I_3)) in its body frame (the planar estimate's per-marker angle noise
on all three axes, as core/experiments3d.py), then back onto the controller's grid by
geodesic interpolation from the clamp's frame, held beyond the last marker (the camera
estimator's rule, core/vision/estimator3d.py). ``theta_*`` are the frames' bend angles.
"""

from __future__ import annotations

import numpy as np

from core.estimation import StateEstimate, bend_angles
from core.kinematics import Grid
from core.rod3d import frames_at, slerp_profile, so3_exp, transport_frames

__all__ = ["truth_estimate3d", "grid_frames_from_markers", "observable_frames"]


def observable_frames(markers: np.ndarray, clamp: np.ndarray) -> np.ndarray:
    """(m, 3, 3) the frames two cameras can see at the markers: the clamp's frame transported
    along the markers' tangents (each frame's third column), its twist dropped."""
    return transport_frames(clamp, np.asarray(markers, float)[:, :, 2])


def grid_frames_from_markers(grid: Grid, markers: np.ndarray, clamp: np.ndarray) -> np.ndarray:
    """(n, 3, 3) frames on ``grid``'s segments from frames at its markers (m, 3, 3)."""
    s = np.concatenate([[0.0], grid.marker_s_m])
    frames = np.concatenate([np.asarray(clamp, float)[None], markers])
    return slerp_profile(s, frames, np.minimum(grid.s_nodes, s[-1]))


def truth_estimate3d(grid: Grid, rotations: np.ndarray, clamp: np.ndarray, timestamp_s: float,
                     rng: np.random.Generator | None = None, noise_rad: float = 0.0,
                     model_grid: Grid | None = None) -> StateEstimate:
    """The estimate of the plant's true segment frames ``rotations`` (n, 3, 3) on ``grid`` (the
    plant's), onto ``model_grid`` (the controller's; default the plant's)."""
    markers = observable_frames(frames_at(grid, rotations, clamp), clamp)
    if rng is not None and noise_rad > 0:
        markers = markers @ so3_exp(rng.normal(0.0, noise_rad, (markers.shape[0], 3)))
    target_grid = model_grid or grid
    on_grid = grid_frames_from_markers(target_grid, markers, clamp)
    tangent = np.asarray(clamp, float)[:, 2]
    pts = _marker_points(grid, rotations)
    return StateEstimate(True, None, markers.shape[0], timestamp_s,
                         bend_angles(markers, tangent), bend_angles(on_grid, tangent),
                         rotations_markers=markers, rotations_grid=on_grid, points_m=pts,
                         confidence=np.ones(markers.shape[0]))


def _marker_points(grid: Grid, rotations: np.ndarray) -> np.ndarray:
    """(m, 3) the centreline at the markers' arc lengths (linear between joints)."""
    steps = grid.ds * np.asarray(rotations, float)[:, :, 2]
    joints = np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])
    s = np.arange(joints.shape[0]) * grid.ds
    return np.stack([np.interp(grid.marker_s_m, s, joints[:, k]) for k in range(3)], axis=-1)
