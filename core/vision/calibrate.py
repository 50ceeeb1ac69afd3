"""Pixel <-> rod-frame maps (docs/conventions.md, section Vision).

The arm moves in a plane seen face-on, so the map is a similarity: a clamp pixel, the image
direction of gravity and a scale. Angles in the image are measured from the image's +y axis
(down) toward +x, i.e. counter-clockwise as seen on screen; a rod-frame direction theta (from
the downward vertical toward +y) then appears at image angle theta + gravity_angle_rad. The
rod's +y must appear counter-clockwise from gravity (camera on the side where muscle 1 is to
the right of a downward-hanging arm); a mirrored camera is not supported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.kinematics import make_grid
from core.params import CameraParams, RigParams

__all__ = [
    "PixelMap",
    "pixel_map_from_camera",
    "pixel_map_for_rig",
    "calibrate_hanging",
    "CalibrationError",
]


class CalibrationError(ValueError):
    """The image cannot give a calibration (too few markers, not a straight arm...)."""


@dataclass(frozen=True)
class PixelMap:
    """Similarity between the image (x right, y down, px) and the rod frame (y, z down, m).

    Attributes:
        clamp_px: (x, y) of the clamp (rod origin) in the image.
        gravity_angle_rad: image angle of the rod's +z (gravity), from image +y toward +x.
        scale_m_per_px: metres per pixel in the arm's plane.
    """

    clamp_px: tuple[float, float]
    gravity_angle_rad: float
    scale_m_per_px: float

    def to_rod(self, points_px: np.ndarray) -> np.ndarray:
        """(k, 2) image (x, y) px -> (k, 2) rod (y, z) m."""
        p = np.asarray(points_px, dtype=float).reshape(-1, 2)
        vx = p[:, 0] - self.clamp_px[0]
        vy = p[:, 1] - self.clamp_px[1]
        c, s = math.cos(self.gravity_angle_rad), math.sin(self.gravity_angle_rad)
        # z + i y = scale (vy + i vx) exp(-i g)
        z = self.scale_m_per_px * (vy * c + vx * s)
        y = self.scale_m_per_px * (vx * c - vy * s)
        return np.stack([y, z], axis=-1)

    def to_image(self, points_rod: np.ndarray) -> np.ndarray:
        """(k, 2) rod (y, z) m -> (k, 2) image (x, y) px."""
        p = np.asarray(points_rod, dtype=float).reshape(-1, 2)
        c, s = math.cos(self.gravity_angle_rad), math.sin(self.gravity_angle_rad)
        k = 1.0 / self.scale_m_per_px
        # vy + i vx = (z + i y) exp(+i g) / scale
        vy = k * (p[:, 1] * c - p[:, 0] * s)
        vx = k * (p[:, 0] * c + p[:, 1] * s)
        return np.stack([vx + self.clamp_px[0], vy + self.clamp_px[1]], axis=-1)

    def theta_from_image_angle(self, angle_rad: np.ndarray) -> np.ndarray:
        """Rod-frame theta of a direction at image angle ``angle_rad``, wrapped to (-pi, pi]."""
        return wrap_angle(np.asarray(angle_rad, dtype=float) - self.gravity_angle_rad)

    def image_angle_from_theta(self, theta_rad: np.ndarray) -> np.ndarray:
        return wrap_angle(np.asarray(theta_rad, dtype=float) + self.gravity_angle_rad)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def pixel_map_from_camera(cam: CameraParams) -> PixelMap:
    """The exact map of the sim camera's pinhole model (render.py uses the same one).

    The principal point is the image centre, with pixel centres at integer coordinates; the
    arm's plane is fronto-parallel at ``distance_m``, so the scale is distance / focal.
    """
    scale = cam.distance_m / cam.focal_px
    cx, cy = (cam.width_px - 1) / 2.0, (cam.height_px - 1) / 2.0
    centre = PixelMap((cx, cy), cam.roll_rad, scale)
    # The look-at point is at the principal point; the clamp is wherever the origin lands.
    look = centre.to_image(np.array([[cam.look_at_y_m, cam.look_at_z_m]]))[0]
    clamp = (2 * cx - look[0], 2 * cy - look[1])
    return PixelMap((float(clamp[0]), float(clamp[1])), cam.roll_rad, scale)


def pixel_map_for_rig(rig: RigParams) -> PixelMap:
    """The rig's calibration if it has one (``softarm vision calibrate``), else the camera model."""
    cam = rig.camera
    if cam.calib_scale_m_per_px > 0 and len(cam.calib_clamp_px) == 2:
        return PixelMap((cam.calib_clamp_px[0], cam.calib_clamp_px[1]),
                        cam.calib_gravity_angle_rad, cam.calib_scale_m_per_px)
    return pixel_map_from_camera(cam)


def calibrate_hanging(rig: RigParams, centres_px: np.ndarray,
                      angles_rad: np.ndarray) -> tuple[PixelMap, float]:
    """Calibration from the markers of the straight arm hanging under gravity (theta = 0).

    centres_px: (m, 2) marker centres ordered from the clamp; angles_rad: (m,) their image angles
    (only used to tell which way is down). The centres are fitted by a line (its direction is
    gravity) and their projections on it by s = scale * (t - t_clamp) with the rig's marker_s_m,
    so the clamp need not be visible. Returns the map and the rms residual of the fit in px.
    """
    grid = make_grid(rig)
    c = np.asarray(centres_px, dtype=float)
    a = np.asarray(angles_rad, dtype=float)
    m = grid.marker_s_m.shape[0]
    if c.shape != (m, 2) or a.shape != (m,):
        raise CalibrationError(f"calibration needs all {m} markers, got {c.shape[0]}")
    mean = c.mean(axis=0)
    _, _, vt = np.linalg.svd(c - mean)
    d = vt[0]
    # Markers point away from the clamp; make the line direction agree with them.
    down = np.array([np.sin(a).mean(), np.cos(a).mean()])
    if d @ down < 0:
        d = -d
    t = (c - mean) @ d
    s = grid.marker_s_m
    slope, intercept = np.polyfit(s, t, 1)  # t = s / scale + intercept
    if slope <= 0:
        raise CalibrationError("markers are not ordered away from the clamp")
    normal = np.array([-d[1], d[0]])
    resid = np.concatenate([t - (slope * s + intercept), (c - mean) @ normal])
    rms = float(np.sqrt(np.mean(resid**2)))
    clamp = mean + intercept * d
    g = math.atan2(d[0], d[1])
    return PixelMap((float(clamp[0]), float(clamp[1])), g, 1.0 / slope), rms
