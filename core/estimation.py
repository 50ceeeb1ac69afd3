"""State estimates: theta(s) from marker observations (section IV).

A ``StateEstimate`` is what the control step consumes, whichever way it was made: from camera
frames (core/vision), or from the plant's true shape plus noise (``--state truth``). It is honest:
an invalid estimate carries its reason and no shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.kinematics import Grid, theta_at

__all__ = ["MarkerObservation", "StateEstimate", "grid_from_markers", "truth_estimate"]


@dataclass(frozen=True)
class MarkerObservation:
    """One detected marker in the image: centre (px), orientation (rad), radius (px)."""

    x_px: float
    y_px: float
    angle_rad: float
    radius_px: float = 0.0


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
    """

    valid: bool
    reason: str | None
    found: int
    timestamp_s: float
    theta_markers_rad: np.ndarray | None = None
    theta_grid_rad: np.ndarray | None = None
    markers: tuple[MarkerObservation, ...] = field(default_factory=tuple)

    @staticmethod
    def invalid(reason: str, found: int, timestamp_s: float,
                markers: tuple[MarkerObservation, ...] = ()) -> StateEstimate:
        return StateEstimate(False, reason, found, timestamp_s, None, None, tuple(markers))


def grid_from_markers(grid: Grid, theta_markers: np.ndarray) -> np.ndarray:
    """theta on the grid's segment centres by linear interpolation of the marker angles,
    anchored at the clamp (theta(0) = clamp angle) and held constant beyond the last marker."""
    s = np.concatenate([[0.0], grid.marker_s_m])
    th = np.concatenate([[grid.clamp_angle_rad], np.asarray(theta_markers, dtype=float)])
    return np.interp(grid.s_nodes, s, th)


def truth_estimate(grid: Grid, theta_grid: np.ndarray, timestamp_s: float,
                   rng: np.random.Generator | None = None,
                   noise_rad: float = 0.0) -> StateEstimate:
    """An estimate from the plant's true shape: theta at the markers plus Gaussian noise."""
    theta_m = theta_at(grid, theta_grid)
    if rng is not None and noise_rad > 0:
        theta_m = theta_m + rng.normal(0.0, noise_rad, theta_m.shape)
    return StateEstimate(True, None, theta_m.shape[0], timestamp_s, theta_m,
                         grid_from_markers(grid, theta_m))
