"""What a calibration sweep measures: the settled shapes at each point of the sweep.

Its own module because two others need it and neither owns it: the sweep procedure
(core.procedure) fills it, the fit (core.calibration) reads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SweepData", "chord_angles"]


@dataclass(frozen=True)
class SweepData:
    """Settled shapes: per point j the commanded pressures (k, N) Pa (N muscles), the mean
    marker angles (k, m) rad, their frame-to-frame std (k, m) rad, the frames averaged (k,),
    and the mean measured pressures (k, N) Pa (NaN when the board gave none).

    ``chord_rad`` (k, m - 2), when the estimates carried marker positions: the rod-frame
    direction from marker i - 1 to marker i + 1, for each interior marker i (``chord_angles``).
    The fit prefers it to the angles: a marker's centre is found to a small fraction of a
    pixel, its orientation only to ~0.5 deg (the quadrant pattern's rendering), and the
    stiffness moves the angles by little more than that."""

    pressures_pa: np.ndarray
    theta_markers_rad: np.ndarray
    std_rad: np.ndarray
    frames: np.ndarray
    measured_pa: np.ndarray
    chord_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        p = np.asarray(self.pressures_pa, dtype=float)
        p = p.reshape(-1, p.shape[-1] if p.ndim else 1)
        th = np.asarray(self.theta_markers_rad, dtype=float)
        if th.ndim != 2 or th.shape[0] != p.shape[0]:
            raise ValueError(f"theta_markers_rad must be (k={p.shape[0]}, m), got {th.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(th))):
            raise ValueError("sweep data must be finite")
        object.__setattr__(self, "pressures_pa", p)
        object.__setattr__(self, "theta_markers_rad", th)
        for name, shape in (("std_rad", th.shape), ("frames", (p.shape[0],)),
                            ("measured_pa", p.shape)):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {v.shape}")
            object.__setattr__(self, name, v)
        if self.chord_rad is not None:
            c = np.asarray(self.chord_rad, dtype=float)
            if c.shape != (th.shape[0], th.shape[1] - 2) or not np.all(np.isfinite(c)):
                raise ValueError("chord_rad must be finite, of shape "
                                 f"{(th.shape[0], th.shape[1] - 2)}")
            object.__setattr__(self, "chord_rad", c)

    @staticmethod
    def from_points(pressures_pa, theta_markers_rad) -> SweepData:
        """Data without frame statistics (recorded segments, synthetic tests)."""
        p = np.asarray(pressures_pa, dtype=float)
        p = p.reshape(-1, p.shape[-1] if p.ndim else 1)
        th = np.asarray(theta_markers_rad, dtype=float)
        return SweepData(p, th, np.zeros_like(th), np.ones(p.shape[0]), np.full(p.shape, np.nan))


def chord_angles(points_m: np.ndarray) -> np.ndarray:
    """(m, 2) rod-frame marker centres (y, z) -> (m - 2,) directions (from the downward
    vertical toward +y, like theta) of the chord from marker i - 1 to marker i + 1. On a
    circular arc with equal spacing that chord is parallel to the tangent at marker i."""
    p = np.asarray(points_m, dtype=float)
    d = p[2:] - p[:-2]
    return np.arctan2(d[:, 0], d[:, 1])
