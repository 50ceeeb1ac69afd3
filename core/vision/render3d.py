"""One camera's view of the 3D rod, and of a chessboard, for the two-camera sim rig (issue 38).

What the sim draws, and why:
- the backbone as a grey tube: each segment of the centreline a line as thick as the tube's
  diameter at its depth (f w / z), unsaturated, so the detector's chroma threshold skips it;
- each marker as the planar path's four-quadrant disc (markers.py, so detect.py finds it
  unchanged), of radius f r / z at its depth, its axis along the image of the marker's tangent.
  That is the look of a ball marker painted in quadrants (its silhouette is a disc from any
  side; perspective's elongation of a ball off the axis, <1 % here, is not drawn). It carries
  the tangent's image direction but no roll (docs/markers.md, "Two cameras");
- backbone segments and markers painted far to near, so the rod hides what is behind it;
- a chessboard (stereo_camera.BoardSpec) at a given pose, supersampled 4x and through the
  lens's distortion (each square's edges cut in eight before projecting), for calibration.
Pixel noise as the planar renderer's (a seeded Gaussian bank read at a random offset), so a
view is deterministic for its seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from core.params import RigParams
from core.rod3d import Rod3DModel, StaticShape3D, so3_exp, so3_log
from core.vision.markers import draw_marker
from core.vision.render import BACKBONE_BGR, BACKBONE_WIDTH_M, BACKGROUND_BGR, CLAMP_BGR
from core.vision.stereo_camera import BoardSpec, PinholeCamera

__all__ = ["MarkerPoses", "ViewTruth", "ViewRenderer", "marker_poses", "sim_camera_pair",
           "board_poses"]

_SHIFT = 4
_ONE = 1 << _SHIFT
_BOARD_SS = 4  # supersampling of the board, for sub-pixel corners without aliasing
_BOARD_WHITE = 245
_BOARD_BLACK = 25


@dataclass(frozen=True)
class MarkerPoses:
    """Where the markers are on a 3D shape, world frame.

    Attributes:
        s_m: (m,) arc length of each marker.
        points_m: (m, 3) marker centres (on the centreline), m.
        rotations: (m, 3, 3) the cross-section's frame at each marker (body -> world); its
            third column is the tangent.
    """

    s_m: np.ndarray
    points_m: np.ndarray
    rotations: np.ndarray

    @property
    def tangents(self) -> np.ndarray:
        return self.rotations[:, :, 2]


def marker_poses(model: Rod3DModel, shape: StaticShape3D) -> MarkerPoses:
    """The markers' poses on ``shape``: positions on the joints' polyline, frames interpolated
    along geodesics of SO(3) between the clamp (s = 0), the segment centres and the tip, whose
    frame continues the last joint's turn half a segment (the planar theta(L) is extrapolated
    so too: kinematics._theta_profile). At a joint this is the geodesic midpoint of its two
    segments' frames (Rod3DModel.joint_frames)."""
    g = model.grid
    s = np.asarray(g.marker_s_m, float)
    rot = np.asarray(shape.rotations, float)
    kappa = model.curvature(rot)
    tip = rot[-1] @ so3_exp(0.5 * g.ds * kappa[-1])
    knots_s = np.concatenate([[0.0], g.s_nodes, [g.length_m]])
    knots_r = np.concatenate([model.clamp_rotation[None], rot, tip[None]], axis=0)
    k = np.clip(np.searchsorted(knots_s, s, side="right") - 1, 0, knots_s.size - 2)
    w = (s - knots_s[k]) / (knots_s[k + 1] - knots_s[k])
    ra, rb = knots_r[k], knots_r[k + 1]
    frames = ra @ so3_exp(w[:, None] * so3_log(np.swapaxes(ra, -1, -2) @ rb))
    s_j = np.arange(shape.points_m.shape[0]) * g.ds
    pts = np.stack([np.interp(s, s_j, shape.points_m[:, a]) for a in range(3)], axis=-1)
    return MarkerPoses(s, pts, frames)


@dataclass(frozen=True)
class ViewTruth:
    """What one view drew of the markers, for tests and the bench.

    Attributes:
        centres_px: (m, 2) each marker centre's projection (x, y), px.
        radius_px: (m,) each marker's drawn radius.
        depth_m: (m,) each marker's depth.
        angles_rad: (m,) image angle of each marker's axis (from image +y toward +x).
        in_view: (m,) the marker lies in front of the camera and inside the image.
    """

    centres_px: np.ndarray
    radius_px: np.ndarray
    depth_m: np.ndarray
    angles_rad: np.ndarray
    in_view: np.ndarray


class _Noise:
    """The planar renderer's noise: a Gaussian bank read at a random offset per frame."""

    def __init__(self, shape: tuple[int, int, int], sigma: float, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._pos = self._neg = None
        if sigma > 0:
            n = int(np.prod(shape))
            bank = np.clip(np.rint(self._rng.normal(0.0, sigma, n + 65536)), -127, 127)
            self._pos = np.maximum(bank, 0).astype(np.uint8)
            self._neg = np.maximum(-bank, 0).astype(np.uint8)

    def __call__(self, img: np.ndarray) -> np.ndarray:
        if self._pos is None:
            return img
        n = img.size
        o = int(self._rng.integers(0, self._pos.size - n))
        return cv2.subtract(cv2.add(img, self._pos[o:o + n].reshape(img.shape)),
                            self._neg[o:o + n].reshape(img.shape))


class ViewRenderer:
    """Draws what one calibrated camera sees of the 3D rod or of a board.

    ``marker_diameter_m``, ``pixel_noise``, ``blur_px`` and ``seed`` mean what CameraParams'
    do; two views of a stereo pair take different seeds (their noise is independent).
    """

    def __init__(self, camera: PinholeCamera, *, marker_diameter_m: float = 0.02,
                 pixel_noise: float = 2.0, blur_px: float = 0.0, seed: int = 0,
                 backbone_width_m: float = BACKBONE_WIDTH_M) -> None:
        if not (math.isfinite(marker_diameter_m) and marker_diameter_m > 0):
            raise ValueError(f"marker diameter must be positive, got {marker_diameter_m!r}")
        if not (math.isfinite(pixel_noise) and pixel_noise >= 0):
            raise ValueError(f"pixel noise must be >= 0, got {pixel_noise!r}")
        self.camera = camera
        self.marker_radius_m = 0.5 * marker_diameter_m
        self.blur_px = float(blur_px)
        self.backbone_width_m = float(backbone_width_m)
        h, w = camera.height_px, camera.width_px
        self._background = np.empty((h, w, 3), np.uint8)
        self._background[:] = BACKGROUND_BGR
        self._noise = _Noise((h, w, 3), pixel_noise, seed)

    @classmethod
    def for_rig(cls, camera: PinholeCamera, rig: RigParams, seed: int) -> ViewRenderer:
        """A view with ``rig``'s marker size and image quality (its CameraParams)."""
        c = rig.camera
        return cls(camera, marker_diameter_m=c.marker_diameter_m, pixel_noise=c.pixel_noise,
                   blur_px=c.blur_px, seed=seed)

    def truth(self, markers: MarkerPoses) -> ViewTruth:
        cam = self.camera
        c = cam.project(markers.points_m)
        depth = cam.depth_m(markers.points_m)
        # The image of the tangent: the projection of a point a millimetre along it.
        ahead = cam.project(markers.points_m + 1e-3 * markers.tangents)
        d = ahead - c
        angles = np.arctan2(d[:, 0], d[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            radius = cam.focal_px * self.marker_radius_m / depth
        inside = (c[:, 0] >= 0) & (c[:, 0] <= cam.width_px - 1) & (c[:, 1] >= 0) & \
            (c[:, 1] <= cam.height_px - 1)
        return ViewTruth(c, radius, depth, angles, (depth > 0) & inside)

    def render_rod(self, centreline_m: np.ndarray,
                   markers: MarkerPoses) -> tuple[np.ndarray, ViewTruth]:
        """The BGR image (H, W, 3) uint8 of the rod whose joints are ``centreline_m``
        (n+1, 3), world m, with ``markers`` on it, and what was drawn."""
        pts = np.asarray(centreline_m, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError(f"centreline must be finite (n+1, 3), got {pts.shape}")
        cam = self.camera
        img = self._background.copy()
        self._draw_clamp(img)
        truth = self.truth(markers)
        # The tube drawn as a polyline is sampled at five points per segment so a distorting
        # lens bends it as it bends the markers' positions.
        fine = np.concatenate([pts[:-1, None] + (pts[1:] - pts[:-1])[:, None]
                               * np.linspace(0, 1, 5, endpoint=False)[None, :, None]
                               ]).reshape(-1, 3)
        fine = np.vstack([fine, pts[-1:]])
        px = cam.project(fine)
        depth = cam.depth_m(fine)
        # Painted far to near by the depth of each thing's front (a tube segment's less the
        # tube's radius, a marker's less the ball's); a piece of the tube inside a marker's
        # ball is hidden by the ball from any side, so it goes first.
        mid = 0.5 * (fine[1:] + fine[:-1])
        inside = np.min(np.linalg.norm(mid[:, None] - markers.points_m[None], axis=-1),
                        axis=1) < self.marker_radius_m
        items: list[tuple[float, int, int]] = []  # (depth, kind 0 tube / 1 marker, index)
        for k in range(fine.shape[0] - 1):
            if depth[k] > 0 and depth[k + 1] > 0:
                front = 0.5 * (depth[k] + depth[k + 1]) - 0.5 * self.backbone_width_m
                items.append((math.inf if inside[k] else front, 0, k))
        for i in range(markers.points_m.shape[0]):
            if truth.depth_m[i] > 0 and np.all(np.isfinite(truth.centres_px[i])):
                items.append((float(truth.depth_m[i]) - self.marker_radius_m, 1, i))
        items.sort(key=lambda it: -it[0])
        for z, kind, k in items:
            if kind == 0:
                width = max(1, int(round(cam.focal_px * self.backbone_width_m / z)))
                a = np.rint(px[k] * _ONE).astype(int)
                b = np.rint(px[k + 1] * _ONE).astype(int)
                cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), BACKBONE_BGR,
                         width, cv2.LINE_AA, _SHIFT)
            else:
                c = truth.centres_px[k]
                draw_marker(img, (float(c[0]), float(c[1])), float(truth.radius_px[k]),
                            float(truth.angles_rad[k]))
        return self._finish(img), truth

    def _draw_clamp(self, img: np.ndarray) -> None:
        """The clamp, a dark 40 x 40 x 30 mm block above the origin (its convex outline)."""
        corners = np.array([[x, y, z] for x in (-0.02, 0.02) for y in (-0.02, 0.02)
                            for z in (-0.03, 0.0)])
        if np.any(self.camera.depth_m(corners) <= 0):
            return
        hull = cv2.convexHull(np.rint(self.camera.project(corners) * _ONE).astype(np.int32))
        cv2.fillConvexPoly(img, hull, CLAMP_BGR, cv2.LINE_AA, _SHIFT)

    def _finish(self, img: np.ndarray) -> np.ndarray:
        if self.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_px)
        return self._noise(img)

    def render_board(self, board: BoardSpec, rotation: np.ndarray,
                     translation_m: np.ndarray) -> np.ndarray:
        """The BGR image of ``board`` with board -> world pose (``rotation`` (3, 3),
        ``translation_m`` (3,)): a white card one square wider than the squares on each
        side (findChessboardCorners wants a quiet border), black and white squares."""
        cam = self.camera
        r, t = np.asarray(rotation, float), np.asarray(translation_m, float)
        ss = _BOARD_SS
        h, w = cam.height_px, cam.width_px
        fine = np.full((h * ss, w * ss), BACKGROUND_BGR[1], np.uint8)
        q = board.square_m

        def poly(x0: float, y0: float, x1: float, y1: float, cuts: int) -> np.ndarray | None:
            u = np.linspace(0.0, 1.0, cuts, endpoint=False)
            edge = np.concatenate([
                np.stack([x0 + (x1 - x0) * u, np.full_like(u, y0)], -1),
                np.stack([np.full_like(u, x1), y0 + (y1 - y0) * u], -1),
                np.stack([x1 - (x1 - x0) * u, np.full_like(u, y1)], -1),
                np.stack([np.full_like(u, x0), y1 - (y1 - y0) * u], -1)])
            world = np.hstack([edge, np.zeros((edge.shape[0], 1))]) @ r.T + t
            if np.any(cam.depth_m(world) <= 0):
                return None
            # Image coordinate x -> fine coordinate ss (x + 1/2) - 1/2 (pixel centres).
            p = (cam.project(world) + 0.5) * ss - 0.5
            return np.rint(p * _ONE).astype(np.int32)

        card = poly(-2 * q, -2 * q, (board.columns + 1) * q, (board.rows + 1) * q, 32)
        if card is None:
            raise ValueError("the board is behind the camera")
        cv2.fillPoly(fine, [card], _BOARD_WHITE, cv2.LINE_8, _SHIFT)
        squares = []
        for j in range(-1, board.rows):
            for i in range(-1, board.columns):
                if (i + j) % 2 == 0:
                    p = poly(i * q, j * q, (i + 1) * q, (j + 1) * q, 8)
                    if p is not None:
                        squares.append(p)
        cv2.fillPoly(fine, squares, _BOARD_BLACK, cv2.LINE_8, _SHIFT)
        grey = cv2.resize(fine, (w, h), interpolation=cv2.INTER_AREA)
        return self._finish(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))


def sim_camera_pair(rig: RigParams, *, half_angle_rad: float = math.radians(40.0),
                    distance_m: float = 0.7, target_m=(0.0, 0.0, 0.15),
                    dist_coeffs=(-0.05, 0.02, 0.0, 0.0, 0.0), elevation_rad: float = 0.0
                    ) -> tuple[PinholeCamera, PinholeCamera]:
    """The sim rig's two cameras: ``distance_m`` from ``target_m``, either side of the -x
    axis by ``half_angle_rad`` (80 deg apart by default: depth from a wide baseline), level
    unless ``elevation_rad`` raises both (looking down at the target), with ``rig.camera``'s
    image size and focal length and a mild barrel lens (what a webcam has; the calibration
    must recover it). Camera 1 is at azimuth -half_angle (toward -y). The level 80 deg pair
    stays the default: with the estimator's two-view identification every one of the 36
    bends of bench/scan_stereo_shapes.py is valid from it (docs/markers.md, "Two
    cameras")."""
    c = rig.camera
    tgt = np.asarray(target_m, float)
    out = []
    ce, se = math.cos(elevation_rad), math.sin(elevation_rad)
    for a in (-half_angle_rad, half_angle_rad):
        eye = tgt + distance_m * np.array([-math.cos(a) * ce, math.sin(a) * ce, -se])
        out.append(PinholeCamera.looking_at(eye, tgt, c.focal_px, c.width_px, c.height_px,
                                            dist_coeffs))
    return out[0], out[1]


def board_poses(board: BoardSpec, count: int, seed: int = 0, *,
                cameras: tuple[PinholeCamera, ...] = (), margin_px: float = 20.0,
                target_m=(0.0, 0.0, 0.15), tilt_rad: float = math.radians(30.0),
                shift_m=(0.2, 0.2, 0.12)) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` board -> world poses (R (3, 3), t (3,)) for a calibration session in front
    of the sim pair: the board's face toward -x (both cameras), its rows along +y, centred
    within ``shift_m`` (x, y, z; x only toward the cameras) of ``target_m``, so the corners
    reach the images' edges where the lens distorts most, and turned up to ``tilt_rad``
    about each axis (a board square-on to a camera does not fix its focal length). Pose 0
    is the reference: untilted, centred on ``target_m``. With ``cameras``, a pose is drawn
    again until the whole card lies ``margin_px`` inside every camera's image, as an operator
    keeps the board in view (findChessboardCorners takes seconds to give up on a cut board)."""
    rng = np.random.default_rng(seed)
    face = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # bx->y, by->z, bz->x
    centre = np.array([(board.columns - 1) * board.square_m / 2,
                       (board.rows - 1) * board.square_m / 2, 0.0])
    q = board.square_m
    card = np.array([[x, y, 0.0] for x in (-2 * q, (board.columns + 1) * q)
                     for y in (-2 * q, (board.rows + 1) * q)])

    def in_view(r: np.ndarray, t: np.ndarray) -> bool:
        for cam in cameras:
            world = card @ r.T + t
            p = cam.project(world)
            if np.any(cam.depth_m(world) <= 0) or not np.all(
                    (p >= margin_px) & (p <= np.array([cam.width_px, cam.height_px])
                                        - 1 - margin_px)):
                return False
        return True

    out = []
    lim = np.asarray(shift_m, float)
    for k in range(count):
        for _ in range(1000):
            if k == 0:
                r, c = face, np.asarray(target_m, float)
            else:
                w = rng.uniform(-tilt_rad, tilt_rad, 3) * np.array([1.0, 1.0, 0.5])
                r = so3_exp(w) @ face
                c = np.asarray(target_m, float) + rng.uniform(-lim, lim * [0.0, 1.0, 1.0])
            if in_view(r, c - r @ centre):
                break
        else:
            raise ValueError("board_poses: no pose keeps the board in every camera's view")
        out.append((r, c - r @ centre))
    return out
