"""A calibrated pinhole camera in the world frame, for the two-camera rig (issue 38).

The planar path (calibrate.py) needs only a similarity because its arm stays in one plane seen
face-on; a 3D arm needs each camera's full model: intrinsics K, OpenCV's five distortion
coefficients (k1, k2, p1, p2, k3) and extrinsics (R, t), world -> camera, x_c = R x_w + t.
Frames: the world is rod3d's (x, y, z), z down, the clamp at the origin; the camera's is
OpenCV's (x right, y down, z forward), so image x grows along camera x (docs/conventions.md).

Projection and its inverse are written out here in numpy (not cv2.projectPoints and
cv2.undistortPoints): the same formulas as OpenCV's (a test compares them), but undistortion is
Newton to round-off, where cv2.undistortPoints stops after five fixed-point steps (~1e-5 px at
the image's edge), which would limit triangulation of exact projections to ~1e-8 m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["PinholeCamera", "BoardSpec", "look_at_rotation"]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def look_at_rotation(eye_m, target_m, up=(0.0, 0.0, -1.0)) -> np.ndarray:
    """(3, 3) world -> camera rotation of a camera at ``eye_m`` looking at ``target_m`` with
    image up along ``up`` (world up is -z: z points down)."""
    eye, target = np.asarray(eye_m, float), np.asarray(target_m, float)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    down = -np.asarray(up, float)
    down = down - (down @ fwd) * fwd
    if np.linalg.norm(down) < 1e-9:
        raise ValueError("look_at: the view direction is parallel to up")
    down /= np.linalg.norm(down)
    right = np.cross(down, fwd)  # camera x = y x z for OpenCV's (x right, y down, z forward)
    return np.stack([right, down, fwd])


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """One camera: intrinsics, distortion and pose.

    Attributes:
        camera_matrix: (3, 3) K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]], px.
        dist_coeffs: (5,) OpenCV's (k1, k2, p1, p2, k3), of normalised coordinates.
        rotation: (3, 3) R, world -> camera (a proper rotation).
        translation_m: (3,) t, x_cam = R x_world + t, m.
        width_px, height_px: the image size.
    """

    camera_matrix: np.ndarray
    dist_coeffs: np.ndarray
    rotation: np.ndarray
    translation_m: np.ndarray
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        k = _frozen(self.camera_matrix)
        d = _frozen(np.ravel(self.dist_coeffs))
        r = _frozen(self.rotation)
        t = _frozen(np.ravel(self.translation_m))
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise ValueError(f"camera_matrix must be a finite (3, 3), got {k.shape}")
        if not (k[0, 0] > 0 and k[1, 1] > 0 and k[1, 0] == 0 and k[2, 0] == 0
                and k[2, 1] == 0 and k[2, 2] == 1):
            raise ValueError("camera_matrix must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
                             f"fx, fy > 0, got {k.tolist()}")
        if d.shape != (5,) or not np.all(np.isfinite(d)):
            raise ValueError(f"dist_coeffs must be 5 finite numbers (k1 k2 p1 p2 k3), got "
                             f"{d.shape}")
        if r.shape != (3, 3) or not np.all(np.isfinite(r)) or \
                not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("rotation must be a proper (3, 3) rotation matrix")
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"translation_m must be 3 finite numbers, got {t.shape}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not (isinstance(v, int | np.integer) and 16 <= v <= 8192):
                raise ValueError(f"{name} must be an integer in [16, 8192], got {v!r}")
            object.__setattr__(self, name, int(v))
        for name, v in (("camera_matrix", k), ("dist_coeffs", d), ("rotation", r),
                        ("translation_m", t)):
            object.__setattr__(self, name, v)

    @classmethod
    def looking_at(cls, eye_m, target_m, focal_px: float, width_px: int, height_px: int,
                   dist_coeffs=(0.0, 0.0, 0.0, 0.0, 0.0)) -> PinholeCamera:
        """A camera at ``eye_m`` (world, m) looking at ``target_m``, image up = world up,
        square pixels, the principal point at the image centre."""
        if not (math.isfinite(focal_px) and focal_px > 0):
            raise ValueError(f"focal_px must be positive, got {focal_px!r}")
        k = np.array([[focal_px, 0.0, (width_px - 1) / 2], [0.0, focal_px, (height_px - 1) / 2],
                      [0.0, 0.0, 1.0]])
        r = look_at_rotation(eye_m, target_m)
        return cls(k, np.asarray(dist_coeffs, float), r, -r @ np.asarray(eye_m, float),
                   int(width_px), int(height_px))

    @property
    def centre_m(self) -> np.ndarray:
        """(3,) the optical centre in the world, -R^T t."""
        return -self.rotation.T @ self.translation_m

    @property
    def focal_px(self) -> float:
        """The mean focal length, px (the scale of a far object: f size / depth)."""
        return 0.5 * float(self.camera_matrix[0, 0] + self.camera_matrix[1, 1])

    def to_camera(self, points_m: np.ndarray) -> np.ndarray:
        """(k, 3) world points -> (k, 3) camera-frame points, m."""
        p = np.asarray(points_m, float).reshape(-1, 3)
        return p @ self.rotation.T + self.translation_m

    def depth_m(self, points_m: np.ndarray) -> np.ndarray:
        """(k,) each world point's depth along the optical axis, m (negative: behind)."""
        return self.to_camera(points_m)[:, 2]

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """(k, 2) ideal normalised coordinates -> distorted normalised coordinates."""
        k1, k2, p1, p2, k3 = self.dist_coeffs
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """(k, 3) world points -> (k, 2) pixels (x, y); NaN for points at or behind the
        camera's plane."""
        pc = self.to_camera(points_m)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[:, :2] / np.where(z > 0, z, np.nan)[:, None]
        return self.pixels_of_normalised(xy)

    def pixels_of_normalised(self, xy: np.ndarray) -> np.ndarray:
        """(k, 2) ideal normalised coordinates -> (k, 2) pixels, through the distortion."""
        d = self.distort(np.asarray(xy, float).reshape(-1, 2))
        k = self.camera_matrix
        u = k[0, 0] * d[:, 0] + k[0, 1] * d[:, 1] + k[0, 2]
        v = k[1, 1] * d[:, 1] + k[1, 2]
        return np.stack([u, v], axis=-1)

    def normalised(self, pixels: np.ndarray, iterations: int = 20) -> np.ndarray:
        """(k, 2) pixels -> (k, 2) ideal normalised coordinates (x/z, y/z): the distortion
        inverted by Newton (analytic 2 x 2 Jacobian), to round-off within the lens's
        monotone range."""
        p = np.asarray(pixels, float).reshape(-1, 2)
        k = self.camera_matrix
        yd = (p[:, 1] - k[1, 2]) / k[1, 1]
        xd = (p[:, 0] - k[0, 2] - k[0, 1] * yd) / k[0, 0]
        target = np.stack([xd, yd], axis=-1)
        if not np.any(self.dist_coeffs):
            return target
        k1, k2, p1, p2, k3 = self.dist_coeffs
        xy = target.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
            f = self.distort(xy) - target
            j00 = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            j01 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j10 = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            j11 = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            det = j00 * j11 - j01 * j10
            dx = (j11 * f[:, 0] - j01 * f[:, 1]) / det
            dy = (-j10 * f[:, 0] + j00 * f[:, 1]) / det
            xy = xy - np.stack([dx, dy], axis=-1)
            if float(np.max(np.abs(f))) < 1e-15:
                break
        return xy

    @property
    def pose_matrix(self) -> np.ndarray:
        """(3, 4) [R | t]: the projection of normalised coordinates (K and the lens removed)."""
        return np.hstack([self.rotation, self.translation_m[:, None]])

    def rvec(self) -> np.ndarray:
        """(3,) R as OpenCV's rotation vector."""
        return cv2.Rodrigues(np.ascontiguousarray(self.rotation))[0].ravel()


@dataclass(frozen=True)
class BoardSpec:
    """A chessboard calibration target: ``columns`` x ``rows`` inner corners, squares of
    ``square_m`` (so (columns + 1) x (rows + 1) squares). One count even and the other odd
    (9 x 6 inner corners: 10 x 7 squares) makes the board look different turned by 180 deg,
    so OpenCV orders its corners the same way in every view. Board frame: the origin at the
    first inner corner, x along a row of corners, y down the columns, z into the board."""

    columns: int = 9
    rows: int = 6
    square_m: float = 0.02

    def __post_init__(self) -> None:
        for name in ("columns", "rows"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 3 <= v <= 30):
                raise ValueError(f"board {name} must be an integer in [3, 30], got {v!r}")
        if (self.columns + self.rows) % 2 == 0:
            raise ValueError("board: one of columns and rows must be even, the other odd "
                             "(else its corner order is ambiguous by 180 deg)")
        if not (math.isfinite(self.square_m) and 1e-3 <= self.square_m <= 0.5):
            raise ValueError(f"board square must lie in [1, 500] mm, got {self.square_m!r}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """OpenCV's patternSize (inner corners per row, per column)."""
        return (self.columns, self.rows)

    def object_points(self) -> np.ndarray:
        """(columns * rows, 3) the inner corners in the board frame, OpenCV's order (along a
        row first), m."""
        j, i = np.mgrid[0:self.rows, 0:self.columns]
        return np.stack([i.ravel() * self.square_m, j.ravel() * self.square_m,
                         np.zeros(i.size)], axis=-1)
