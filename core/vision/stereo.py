"""Two calibrated cameras -> the markers in 3D and the tangent at each (issue 38).

Pipeline, per pair of frames:
1. in each view, marker blobs by the planar contour detector (detect.py: chroma threshold,
   convex hulls) on the frame shrunk 2x, at the size a marker has at the depth of the rod's
   middle; each centre then refined in a full-size window by a circle fitted to the blob's
   rim only (``rim_centre``): where the tube leaves a
   ball marker toward a camera it hides a bite of it, which moves the hull's centroid by
   1.0-1.5 px (render3d's views) but leaves the rest of its outline on the circle;
2. identities by walking each view's blobs from the clamp's projection, nearest first, a step
   being at most the image length a marker spacing can have (f ds / z_near, with slack); the
   walk stops at the first longer step, so a view that lost a marker keeps only the markers
   before it (the planar estimator's rule: nothing at a marker's distance is not on the arm);
3. a view with fewer than ``vision.min_markers`` is a fault, as the planar estimator's, named
   for the view ("camera 2: too few markers: 8 of 10");
4. each marker seen in both views triangulated (cv2.triangulatePoints, the linear DLT, on
   coordinates the lens's distortion is taken out of), and checked as a chain: neighbours
   (the clamp before the first) must be about one marker spacing apart, which a wrong identity
   in one view breaks (a fault: "identities disagree between the views");
5. the tangent at each marker from the triangulated centreline: a cubic spline through the
   clamp and the markers in arc length s (the rod is inextensible, so the markers' s are
   known), its slope at the clamp the clamp's direction, not-a-knot at the tip; the tangent is
   the spline's unit derivative.
Roll about the tangent is not estimated: the sim's markers are balls (render3d.py), whose look
carries no roll, and the quadrants' image direction is the tangent's, already given by the
centreline (docs/markers.md, "Two cameras").

Per-marker confidence in [0, 1]: exp(-e^2 / (2 sigma^2)), e the larger of the two views'
reprojection errors (px) and sigma ``reprojection_scale_px``, times the smaller of the two
views' area ratios min(A/A*, A*/A) of the blob to the marker's predicted image at its
triangulated depth (a marker cut by the tube or the image's edge, or merged with a neighbour,
loses it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.interpolate import CubicSpline

from core.params import RigParams
from core.rod3d import planar_rotations
from core.vision.detect import Blob, blobs_of_mask, saturation_mask
from core.vision.estimator import validate_image
from core.vision.stereo_camera import PinholeCamera

__all__ = ["StereoEstimate", "StereoEstimator", "triangulate", "reprojection_errors",
           "spline_tangents", "walk_from_clamp", "rim_centre"]


def triangulate(cam_a: PinholeCamera, cam_b: PinholeCamera, px_a: np.ndarray,
                px_b: np.ndarray) -> np.ndarray:
    """(k, 3) world points, m, from their pixels (k, 2) in two views: the linear (DLT)
    triangulation of cv2.triangulatePoints on undistorted normalised coordinates."""
    a = cam_a.normalised(px_a)
    b = cam_b.normalised(px_b)
    if a.shape != b.shape:
        raise ValueError(f"need matched pixels, got {a.shape} and {b.shape}")
    if a.shape[0] == 0:
        return np.zeros((0, 3))
    h = cv2.triangulatePoints(cam_a.pose_matrix, cam_b.pose_matrix,
                              np.ascontiguousarray(a.T), np.ascontiguousarray(b.T))
    return (h[:3] / h[3]).T


def reprojection_errors(cams: tuple[PinholeCamera, PinholeCamera], points_m: np.ndarray,
                        pixels: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(k, 2) the distance, px, between each point's projection and its pixel, per view."""
    return np.stack([np.linalg.norm(c.project(points_m) - p, axis=-1)
                     for c, p in zip(cams, pixels, strict=True)], axis=-1)


def spline_tangents(s_m: np.ndarray, points_m: np.ndarray, clamp_tangent: np.ndarray
                    ) -> np.ndarray:
    """(k, 3) unit tangents at ``s_m`` (k,) of the cubic spline through the clamp (origin,
    s = 0, slope ``clamp_tangent``) and ``points_m`` (k, 3), not-a-knot at the far end. On a
    rod |dr/ds| = 1, so the clamp's slope is the unit tangent itself."""
    s = np.concatenate([[0.0], np.asarray(s_m, float)])
    p = np.vstack([np.zeros(3), np.asarray(points_m, float)])
    if s.size < 3:
        d = p[-1] - p[0]
        return (d / np.linalg.norm(d))[None]
    spline = CubicSpline(s, p, axis=0, bc_type=((1, np.asarray(clamp_tangent, float)),
                                                "not-a-knot"))
    t = spline(s[1:], 1)
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


def walk_from_clamp(blobs: list[Blob], start_px: np.ndarray, max_step_px: float,
                    count: int) -> list[Blob]:
    """Up to ``count`` blobs in order along the rod: from ``start_px`` (the clamp's image) to
    the nearest remaining blob, while it is within ``max_step_px``."""
    pts = np.array([[b.x_px, b.y_px] for b in blobs]).reshape(-1, 2)
    left = list(range(len(blobs)))
    here = np.asarray(start_px, float)
    out: list[Blob] = []
    while left and len(out) < count:
        d = np.hypot(*(pts[left] - here).T)
        k = int(np.argmin(d))
        if d[k] > max_step_px:
            break
        j = left.pop(k)
        out.append(blobs[j])
        here = pts[j]
    return out


def _circle_centre(p: np.ndarray) -> np.ndarray:
    """The centre of the least-squares circle x^2 + y^2 = 2 a x + 2 b y + c through (k, 2)
    points (Kasa's fit: linear, and as good as Pratt's on an arc of more than half the
    circle, which rim_centre keeps; ~10x cheaper). NaN for a degenerate set."""
    m = p.mean(axis=0)
    q = p - m
    a = np.column_stack([2 * q, np.ones(len(q))])
    try:
        sol = np.linalg.solve(a.T @ a, a.T @ np.sum(q * q, axis=1))
    except np.linalg.LinAlgError:
        return np.full(2, np.nan)
    return sol[:2] + m


def rim_centre(mask: np.ndarray, blob: Blob) -> Blob:
    """``blob`` re-centred on a circle fitted to its rim in the saturation ``mask``: the
    outline's points (OpenCV contour, every pixel) within 1.5 px of its enclosing circle,
    a least-squares circle through them. A bite out of the disc (the tube in front)
    is inside the enclosing circle while more than half the rim is seen, so it is left out;
    on a whole disc every point is kept. The radius returned is the outline's hull's, as
    detect.py measures it (what was seen, for the confidence). ``blob`` unchanged when too
    little rim is left."""
    h, w = mask.shape
    half = int(math.ceil(1.4 * blob.radius_px)) + 3
    x0, y0 = max(int(blob.x_px) - half, 0), max(int(blob.y_px) - half, 0)
    x1, y1 = min(int(blob.x_px) + half + 1, w), min(int(blob.y_px) + half + 1, h)
    contours, _ = cv2.findContours(np.ascontiguousarray(mask[y0:y1, x0:x1]),
                                   cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return blob
    here = np.array([blob.x_px - x0, blob.y_px - y0])
    # The blob's own outline: the one with most points near its centre's distance (a
    # neighbour's piece at the crop's edge is smaller and farther).
    best = max(contours, key=lambda c: c.shape[0] / (1.0 + float(np.min(
        np.linalg.norm(c[:, 0, :] - here, axis=-1)) > 1.5 * blob.radius_px)))
    pts = best[:, 0, :].astype(float)
    if pts.shape[0] < 12:
        return blob
    (cx, cy), r = cv2.minEnclosingCircle(pts.astype(np.float32))
    keep = np.linalg.norm(pts - [cx, cy], axis=-1) > r - 1.5
    if keep.sum() < 12:
        return blob
    c = _circle_centre(pts[keep])
    if not (np.all(np.isfinite(c)) and np.hypot(*(c - here)) < 0.5 * blob.radius_px):
        return blob
    seen = math.sqrt(cv2.contourArea(cv2.convexHull(best)) / math.pi) + 0.5
    return Blob(float(c[0]) + x0, float(c[1]) + y0, seen)


@dataclass(frozen=True)
class StereoEstimate:
    """The rod's markers in 3D, world frame (rod3d's: z down, the clamp at the origin).

    Attributes:
        valid: False when the shape cannot be trusted (a view lost markers, a bad frame,
            identities that disagree); ``reason`` says why and which view.
        found: markers identified in each view.
        timestamp_s: the frames' capture time.
        points_m: (m, 3) each marker's triangulated centre (NaN where not seen in both).
        tangents: (m, 3) unit tangent at each marker (NaN where not triangulated).
        confidence: (m,) in [0, 1] (0 where not triangulated), module docstring.
        reprojection_px: (m, 2) each view's reprojection error (NaN where not triangulated).
        centres_px: the identified blob centres of each view, (found_i, 2), from the clamp.
    """

    valid: bool
    reason: str | None
    found: tuple[int, int]
    timestamp_s: float
    points_m: np.ndarray | None = None
    tangents: np.ndarray | None = None
    confidence: np.ndarray | None = None
    reprojection_px: np.ndarray | None = None
    centres_px: tuple[np.ndarray, ...] = field(default_factory=tuple)

    @property
    def tip_m(self) -> np.ndarray | None:
        """(3,) the last marker's centre (at s = L on the paper's rig), or None."""
        return None if self.points_m is None else self.points_m[-1]


class StereoEstimator:
    """Markers in 3D from a calibrated pair of cameras looking at ``rig``'s arm.

    ``cameras`` are the pair (``StereoCalibration.cameras`` or the sim's truth), in the world
    frame whose origin is the clamp. ``near_m`` is the nearest a marker comes to a camera, for
    the walk's longest step (default: the clamp's depth less the rod's length).
    """

    def __init__(self, rig: RigParams, cameras: tuple[PinholeCamera, PinholeCamera], *,
                 reprojection_scale_px: float = 1.0, near_m: float | None = None) -> None:
        if len(cameras) != 2:
            raise ValueError(f"need two cameras, got {len(cameras)}")
        if not (math.isfinite(reprojection_scale_px) and reprojection_scale_px > 0):
            raise ValueError("reprojection_scale_px must be positive")
        self.rig = rig
        self.cameras = (cameras[0], cameras[1])
        self.vision = rig.vision
        self.s_m = np.asarray(rig.grid.marker_s_m, float)
        self.n_markers = int(self.s_m.size)
        self.marker_radius_m = 0.5 * rig.camera.marker_diameter_m
        self.sigma_px = float(reprojection_scale_px)
        self.clamp_tangent = planar_rotations(rig.rod.clamp_angle_rad)[:, 2]
        gaps = np.diff(np.concatenate([[0.0], self.s_m]))
        length = rig.rod.length_m
        middle = 0.5 * length * self.clamp_tangent
        self._radius_px, self._start_px, self._max_step_px = [], [], []
        for cam in self.cameras:
            # The detector's expected size: a marker at the depth of the rod's middle when it
            # hangs (blobs_of_mask accepts 0.3-1.8 of its area: depths from 0.75 to 1.8 times
            # that); the walk's longest step: the largest spacing seen square-on at the
            # nearest depth, with a marker's radius of slack for a blob's centroid.
            z_mid = float(cam.depth_m(middle[None])[0])
            near = near_m if near_m is not None else max(
                float(cam.depth_m(np.zeros((1, 3)))[0]) - length, 0.05)
            self._radius_px.append(cam.focal_px * self.marker_radius_m / z_mid)
            self._start_px.append(cam.project(np.zeros((1, 3)))[0])
            self._max_step_px.append(cam.focal_px * (float(np.max(gaps)) + self.marker_radius_m)
                                     / near)

    def detect_view(self, view: int, image: np.ndarray) -> list[Blob]:
        """The identified blobs of one view (0 or 1), in order from the clamp.

        The search runs on the frame shrunk f times (every f-th pixel of every f-th row, f
        the largest keeping a marker 6 px in radius, as the planar estimator's coarse search:
        2 here), and each blob it finds is measured again in a window of the full frame
        (``rim_centre``): a quarter of the pixels converted and thresholded, the same
        centres."""
        v = self.vision
        r = self._radius_px[view]
        f = max(1, int(r // 6.0))
        h, w = image.shape[:2]
        # Nearest-neighbour: small pixel j is full pixel f j (a strided numpy copy of the
        # same pixels costs ~5 ms, cv2.resize ~0.2 ms).
        small = cv2.resize(image, (w // f, h // f), interpolation=cv2.INTER_NEAREST) \
            if f > 1 else image
        mask = saturation_mask(cv2.cvtColor(small, cv2.COLOR_BGR2HSV), v.saturation_min,
                               v.value_min)
        coarse = [Blob(f * b.x_px, f * b.y_px, f * b.radius_px)
                  for b in blobs_of_mask(mask, r / f)]
        blobs = walk_from_clamp(coarse, self._start_px[view], self._max_step_px[view],
                                self.n_markers)
        out = []
        for b in blobs:
            half = int(math.ceil(1.4 * b.radius_px)) + 3 + f
            x0, y0 = max(int(b.x_px) - half, 0), max(int(b.y_px) - half, 0)
            x1, y1 = min(int(b.x_px) + half + 1, w), min(int(b.y_px) + half + 1, h)
            win = saturation_mask(cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV),
                                  v.saturation_min, v.value_min)
            got = rim_centre(win, Blob(b.x_px - x0, b.y_px - y0, b.radius_px))
            out.append(Blob(got.x_px + x0, got.y_px + y0, got.radius_px))
        return out

    def estimate(self, images: tuple[np.ndarray, np.ndarray],
                 timestamp_s: float = math.nan) -> StereoEstimate:
        """The StereoEstimate of one pair of frames, taken at the same time."""
        m = self.n_markers
        found: list[list[Blob]] = []
        problems: list[str] = []
        for i, image in enumerate(images):
            why = validate_image(image)
            if why is not None:
                problems.append(f"camera {i + 1}: bad frame: {why}")
                found.append([])
                continue
            blobs = self.detect_view(i, np.ascontiguousarray(image))
            found.append(blobs)
            if len(blobs) < self.vision.min_markers:
                problems.append(f"camera {i + 1}: too few markers: {len(blobs)} of {m}")
        counts = (len(found[0]), len(found[1])) if len(found) == 2 else (0, 0)
        centres = tuple(np.array([[b.x_px, b.y_px] for b in f]).reshape(-1, 2) for f in found)
        if len(images) != 2:
            return StereoEstimate(False, f"need two frames, got {len(images)}", counts,
                                  timestamp_s)
        if problems:
            return StereoEstimate(False, "; ".join(problems), counts, timestamp_s,
                                  centres_px=centres)
        k = min(counts)
        pix = (centres[0][:k], centres[1][:k])
        pts = triangulate(*self.cameras, *pix)
        chain = np.vstack([np.zeros(3), pts])
        d = np.linalg.norm(np.diff(chain, axis=0), axis=-1)
        gap = np.diff(np.concatenate([[0.0], self.s_m[:k]]))
        slack = 0.2 * self.rig.camera.marker_diameter_m
        bad = np.flatnonzero((d < 0.6 * gap) | (d > gap + slack))
        if bad.size:
            i = int(bad[0])  # d[i] joins marker i and i + 1, numbered from 1, the clamp 0
            first = "the clamp" if i == 0 else f"marker {i}"
            return StereoEstimate(
                False, f"identities disagree between the views: {first} and marker {i + 1} "
                f"triangulated {d[i] * 1e3:.0f} mm apart, the rod holds {gap[i] * 1e3:.0f} mm",
                counts, timestamp_s, centres_px=centres)
        err = reprojection_errors(self.cameras, pts, pix)
        area = np.ones(k)
        for view, cam in enumerate(self.cameras):
            predicted = cam.focal_px * self.marker_radius_m / cam.depth_m(pts)
            measured = np.array([b.radius_px for b in found[view][:k]])
            ratio = (measured / predicted) ** 2
            area = np.minimum(area, np.minimum(ratio, 1.0 / ratio))
        conf = np.exp(-0.5 * (err.max(axis=1) / self.sigma_px) ** 2) * area
        tang = spline_tangents(self.s_m[:k], pts, self.clamp_tangent)
        out_p = np.full((m, 3), np.nan)
        out_t = np.full((m, 3), np.nan)
        out_c = np.zeros(m)
        out_e = np.full((m, 2), np.nan)
        out_p[:k], out_t[:k], out_c[:k], out_e[:k] = pts, tang, conf, err
        return StereoEstimate(True, None, counts, timestamp_s, out_p, out_t, out_c, out_e,
                              centres)
