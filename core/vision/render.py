"""The simulated camera's renderer: the rod's shape -> a BGR image of backbone and markers.

The camera is the pinhole of calibrate.pixel_map_from_camera looking face-on at the arm's
plane, so rendering and the estimator's default map agree exactly; what the estimator must
overcome is the image: anti-aliased edges, pixel noise, blur, a lighting gradient, occluded
markers and an out-of-plane twist that foreshortens the markers.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.kinematics import centreline, make_grid, positions_at, theta_at
from core.params import RigParams
from core.vision.calibrate import PixelMap, pixel_map_from_camera
from core.vision.markers import draw_marker

__all__ = ["RenderTruth", "Renderer"]

BACKGROUND_BGR = (205, 210, 212)
BACKBONE_BGR = (165, 168, 170)
CLAMP_BGR = (60, 60, 60)
OCCLUDER_BGR = (120, 110, 100)
BACKBONE_WIDTH_M = 0.013
_SHIFT = 4
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class RenderTruth:
    """What the renderer drew, for tests and the bench.

    Attributes:
        centres_px: (m, 2) marker centres (x, y), px, ordered from the clamp.
        angles_rad: (m,) image angles of the marker axes (from image +y toward +x).
        theta_markers_rad: (m,) the rod-frame theta at the markers.
        radius_px: marker radius in the image.
        visible: (m,) False for occluded markers.
    """

    centres_px: np.ndarray
    angles_rad: np.ndarray
    theta_markers_rad: np.ndarray
    radius_px: float
    visible: np.ndarray


class Renderer:
    """Draws a rig's arm as its camera sees it; deterministic for ``camera.seed``."""

    def __init__(self, rig: RigParams) -> None:
        self.rig = rig
        self.cam = rig.camera
        self.grid = make_grid(rig)
        self.pixel_map: PixelMap = pixel_map_from_camera(self.cam)
        self.radius_px = 0.5 * self.cam.marker_diameter_m / self.pixel_map.scale_m_per_px
        h, w = self.cam.height_px, self.cam.width_px
        self._background = np.empty((h, w, 3), np.uint8)
        self._background[:] = BACKGROUND_BGR
        # Left-to-right fall-off of the light, applied to everything the camera sees.
        self._gain = None
        if self.cam.lighting_gradient > 0:
            ramp = 1.0 - self.cam.lighting_gradient * np.linspace(0.0, 1.0, w, dtype=np.float32)
            self._gain = np.repeat(np.broadcast_to(ramp, (h, w))[..., None], 3, axis=2).copy()
        self._rng = np.random.default_rng(self.cam.seed)
        self._noise_pos = self._noise_neg = None
        if self.cam.pixel_noise > 0:
            # A bank of Gaussian noise read at a random offset per frame: deterministic, and
            # ~10x cheaper per frame than drawing h*w*3 normals.
            n = h * w * 3
            bank = np.clip(np.rint(self._rng.normal(0.0, self.cam.pixel_noise, n + 65536)),
                           -127, 127)
            self._noise_pos = np.maximum(bank, 0).astype(np.uint8)
            self._noise_neg = np.maximum(-bank, 0).astype(np.uint8)
        occl = set(self.cam.occluded_markers)
        m = self.grid.marker_s_m.shape[0]
        self._visible = np.array([i not in occl for i in range(m)])
        self._twist = self.cam.twist_rad * self.grid.marker_s_m / self.grid.length_m

    def truth(self, theta: np.ndarray) -> RenderTruth:
        """Ground truth of the markers for the shape ``theta`` (n,) on the grid."""
        theta = np.asarray(theta, dtype=float)
        centres = self.pixel_map.to_image(positions_at(self.grid, theta))
        th_m = theta_at(self.grid, theta)
        return RenderTruth(centres, self.pixel_map.image_angle_from_theta(th_m), th_m,
                           self.radius_px, self._visible.copy())

    def render(self, theta: np.ndarray) -> tuple[np.ndarray, RenderTruth]:
        """The image (H, W, 3) BGR uint8 of the shape ``theta`` (n,), and its ground truth."""
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (self.grid.n,) or not np.all(np.isfinite(theta)):
            raise ValueError(f"theta must be ({self.grid.n},) finite, got {theta.shape}")
        truth = self.truth(theta)
        img = self._background.copy()
        pm = self.pixel_map
        clamp = pm.to_image(np.array([[-0.02, -0.03], [0.02, -0.03], [0.02, 0.0], [-0.02, 0.0]]))
        cv2.fillConvexPoly(img, np.rint(clamp * _ONE).astype(np.int32), CLAMP_BGR, cv2.LINE_AA,
                           _SHIFT)
        line = np.rint(pm.to_image(centreline(self.grid, theta)) * _ONE).astype(np.int32)
        width = max(1, int(round(BACKBONE_WIDTH_M / pm.scale_m_per_px)))
        cv2.polylines(img, [line], False, BACKBONE_BGR, width, cv2.LINE_AA, _SHIFT)
        r = self.radius_px
        for i, (c, a) in enumerate(zip(truth.centres_px, truth.angles_rad, strict=True)):
            draw_marker(img, (c[0], c[1]), r, float(a), float(self._twist[i]))
            if not self._visible[i]:
                half = 1.3 * r
                cv2.rectangle(img, (int(c[0] - half), int(c[1] - half)),
                              (int(c[0] + half), int(c[1] + half)), OCCLUDER_BGR, -1)
        if self.cam.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.cam.blur_px)
        if self._gain is not None:
            img = cv2.multiply(img, self._gain, dtype=cv2.CV_8U, scale=1.0)
        if self._noise_pos is not None:
            n = img.size
            o = int(self._rng.integers(0, self._noise_pos.size - n))
            shape = img.shape
            img = cv2.subtract(cv2.add(img, self._noise_pos[o:o + n].reshape(shape)),
                               self._noise_neg[o:o + n].reshape(shape))
        return img, truth

