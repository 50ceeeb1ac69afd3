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
   before it (the planar estimator's rule: nothing at a marker's distance is not on the arm).
   The view whose walk reached more markers is the *guide* (camera 1 on a tie); a guide with
   fewer than ``vision.min_markers`` is a fault named for the views short of them ("camera 2:
   too few markers: 8 of 10");
3. each guide marker placed in 3D with the other view's help, from the clamp on. Where the
   rod points within ~40 deg of a camera's axis, its markers' discs overlap in that view (30
   mm spacing foreshortened below the 20 mm diameter) and the walk there stops, but each
   guide marker lies on a known ray, whose image in the other view is its epipolar line:
   a. a blob of the other view on that line (the refined centres' reprojection errors under
      1.5 px), whole (its radius within 10 % of the marker's at the triangulated depth),
      within 8 mm of where the chain's last turn continued puts the marker and one spacing
      (+-4 mm) from the previous marker: *identified in both views*, triangulated (DLT on
      undistorted coordinates) -- unless its circle there overlaps another marker's (centres
      closer than 0.85 of their radii's sum), which makes its centre no measure;
   b. else the point of the ray whose circle (the marker's radius at that depth) the other
      view's outline fits: the outer contours of its saturated mask at full size, each point
      the *own* of the marker whose circle it is nearest, within 1 px; a coarse search along
      the ray about the chain's guess, then rounds of a Newton step of every such marker at
      once on its own points' squared distances plus the spacing to both neighbours (a prior
      of 1.5 mm): *one view and the other's outline*. A marker whose circle lies on
      another's (centres within half a radius) starts from the spline through the rest;
   c. a marker left with fewer than 8 own points (hidden within the others' discs), or not
      on the other view's mask at all but alone between two it shows (a bite, a reflection,
      a marker painted over): *filled in*, the point of its ray nearest the spline through
      the measured markers;
   the other view must show every marker but such lone ones (its disc there on the mask: 4
   of 13 samples, the tube in front may cover the rest): the estimate keeps the markers up
   to the first unshown one that is the last or has an unshown neighbour, and a view that so
   keeps fewer than ``vision.min_markers`` is a fault named for it ("camera 1: too few
   markers: 5 of 10"); more than two filled in, or two adjacent, is a fault too, and so is a
   marker placed on the outline whose circle's arc outside the other markers' discs the
   outline follows for less than 40 % ("camera 2: marker 8 does not fit its outline there":
   the fit slid it along its ray onto others' circles, ``_check_rims``);
4. the chain checked: neighbours (the clamp before the first) must be about one marker
   spacing apart, which a wrong identity in the guide breaks (a fault: "identities disagree
   between the views");
5. the tangent at each marker from the centreline: a cubic spline through the clamp and the
   markers in arc length s (the rod is inextensible, so the markers' s are known), its slope
   at the clamp the clamp's direction, its second derivative at the tip the curvature of the
   circle through the last three markers; the tangent is the spline's unit derivative.
Roll about the tangent is not estimated: the sim's markers are balls (render3d.py), whose look
carries no roll, and the quadrants' image direction is the tangent's, already given by the
centreline (docs/markers.md, "Two cameras").

Per-marker confidence in [0, 1]: exp(-e^2 / (2 sigma^2)), e the larger of the views'
reprojection errors (px) where it was identified and sigma ``reprojection_scale_px``, times
the smaller of those views' area ratios min(A/A*, A*/A) of the blob to the marker's predicted
image at its depth (a marker cut by the tube or the image's edge, or merged with a neighbour,
loses it), times 1 for a marker identified in both views, 0.5 for one placed on the other
view's outline, 0.25 for one filled in (``StereoEstimate.support`` 2, 1, 0).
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


def _end_curvature(points_m: np.ndarray) -> np.ndarray:
    """(3,) the curvature vector (1/R toward the centre) at the last of three points of the
    circle through them; zero for collinear points."""
    a, b, c = points_m
    u, v = b - a, c - a
    w = np.cross(u, v)
    ww = float(w @ w)
    if ww < 1e-18:
        return np.zeros(3)
    centre = a + (float(u @ u) * np.cross(v, w) + float(v @ v) * np.cross(w, u)) / (2 * ww)
    r = c - centre
    return -r / float(r @ r)


def spline_tangents(s_m: np.ndarray, points_m: np.ndarray, clamp_tangent: np.ndarray
                    ) -> np.ndarray:
    """(k, 3) unit tangents at ``s_m`` (k,) of the cubic spline through the clamp (origin,
    s = 0, slope ``clamp_tangent``) and ``points_m`` (k, 3), its second derivative at the far
    end the curvature of the circle through the last three points. On a rod |dr/ds| = 1, so
    the clamp's slope is the unit tangent itself. (Not-a-knot at the tip missed the tip's
    tangent by 1.8 deg on the exact markers of sim_ring3's 5 kPa bends, curvature 20 /m;
    the circle's curvature 0.8 deg.)"""
    s = np.concatenate([[0.0], np.asarray(s_m, float)])
    p = np.vstack([np.zeros(3), np.asarray(points_m, float)])
    if s.size < 3:
        d = p[-1] - p[-2]
        return (d / np.linalg.norm(d))[None]
    spline = CubicSpline(s, p, axis=0, bc_type=((1, np.asarray(clamp_tangent, float)),
                                                (2, _end_curvature(p[-3:]))))
    t = spline(s[1:], 1)
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


def _next_step(points_m: np.ndarray, clamp_tangent: np.ndarray) -> np.ndarray:
    """The unit direction of the chain's next step after ``points_m`` (k, 3) from the clamp
    (the origin): the last step turned as the one before turned (a circle continued); after
    one marker, the turn from the clamp's tangent to its chord twice (the chord turns half as
    much as the tangent); the clamp's tangent first."""
    p = np.vstack([np.zeros(3), points_m])
    if p.shape[0] == 1:
        return np.asarray(clamp_tangent, float)
    last = p[-1] - p[-2]
    last = last / np.linalg.norm(last)
    if p.shape[0] == 2:
        before, times = np.asarray(clamp_tangent, float), 2.0
    else:
        before = p[-2] - p[-3]
        before, times = before / np.linalg.norm(before), 1.0
    axis = _cross(before, last)
    sin = math.sqrt(float(axis @ axis))
    if sin < 1e-12:
        return last
    angle = times * math.atan2(sin, float(before @ last))
    axis = axis / sin
    # Rodrigues: last turned by angle about axis (axis is normal to last).
    return last * math.cos(angle) + _cross(axis, last) * math.sin(angle)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors (np.cross costs ~20 us a call)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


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


# Matching a guide marker's ray with a blob of the other view: the refined centres'
# reprojection error at most this.
_MATCH_TOL_PX = 1.5
# ... and its radius within this fraction of the marker's at the triangulated depth.
_SIZE_TOL = 0.1
# The depth along a guide's ray from the other view's outline: searched +-40 mm about the
# chain's guess in 0.5 mm steps, then +-1.5 mm in 0.05 mm; an outline point within 1.5 px
# of the circle counts; the chain's spacing a prior of 1.5 mm.
_SEARCH_M = 0.02
_STEP_M = 0.001
# How far a marker may be from where the chain's last turn puts it.
_GUESS_M = 0.008
_FINE_M = 0.002
_FINE_STEP_M = 0.0002
_ROUNDS = 4
_OUTLINE_TOL_PX = 1.5
# The outline (OpenCV's contour) runs through the boundary pixels' centres, this far inside
# the disc's edge.
_RIM_PX = 0.3
# An outline point is a marker's own within this distance of its circle (and nearest it).
_OWN_PX = 1.0
_CHAIN_SIGMA_M = 0.0015
_MIN_OWN_POINTS = 8
# Two markers' circles in a view whose centres are closer than this many radii: neither's
# outline places it.
_OVERLAP = 0.5
# A matched blob whose circle and another marker's in that view overlap (centres closer than
# this many times the sum of their radii) is placed on the outline instead.
_TOUCH = 0.85
_MAX_FILLED = 2
# A marker placed on the outline whose exposed rim the outline follows for less than this
# fraction is refused (``_check_rims``).
_RIM_SEEN_MIN = 0.4
_RING_48 = np.column_stack([np.cos(np.linspace(0, 2 * math.pi, 48, endpoint=False)),
                            np.sin(np.linspace(0, 2 * math.pi, 48, endpoint=False))])
_TURN_30 = np.array([[math.cos(math.pi / 6), math.sin(math.pi / 6)],
                     [-math.sin(math.pi / 6), math.cos(math.pi / 6)]])
# The confidence's factor by support: [filled in, one view + the other's outline, both].
_SUPPORT_WEIGHT = (0.25, 0.5, 1.0)


@dataclass
class _ViewData:
    image: np.ndarray
    f: int
    mask: np.ndarray
    coarse: list[Blob]
    walk_index: list[int]
    refined: dict[int, Blob] = field(default_factory=dict)


@dataclass
class _Match:
    points_m: np.ndarray
    support: np.ndarray
    g_px: np.ndarray
    g_blobs: list[Blob]
    o_blobs: list[Blob | None]
    walked: int
    g_px_all: np.ndarray


@dataclass(frozen=True)
class StereoEstimate:
    """The rod's markers in 3D, world frame (rod3d's: z down, the clamp at the origin).

    Attributes:
        valid: False when the shape cannot be trusted (a view lost markers, a bad frame,
            identities that disagree); ``reason`` says why and which view.
        found: markers identified in each view (by a blob of its own: the guide's walk, the
            other view's blobs on the guide's rays).
        timestamp_s: the frames' capture time.
        points_m: (m, 3) each marker's centre (NaN where not estimated: beyond the markers
            kept, module docstring step 3).
        tangents: (m, 3) unit tangent at each marker (NaN where not estimated).
        confidence: (m,) in [0, 1] (0 where not estimated), module docstring.
        reprojection_px: (m, 2) each view's reprojection error (NaN where that view did not
            identify the marker).
        centres_px: the identified blob centres of each view, (found_i, 2), from the clamp.
        identified: for each view, (found_i,) the marker index of each of its centres.
        support: (m,) how each marker was placed: 2 identified in both views, 1 in one and on
            the other's outline, 0 in one and filled in, -1 not estimated (None when
            invalid).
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
    identified: tuple[np.ndarray, ...] = field(default_factory=tuple)
    support: np.ndarray | None = None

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

    def _view(self, view: int, image: np.ndarray) -> _ViewData:
        """One view's blobs: every marker-sized blob of the coarse search, the walk's
        identified ones (refined by ``rim_centre``), the coarse mask."""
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
        return _ViewData(image, f, mask, coarse, [coarse.index(b) for b in blobs])

    def _blob(self, data: _ViewData, j: int) -> Blob:
        """Coarse blob ``j`` of a view refined (``_refine``), once."""
        if j not in data.refined:
            data.refined[j] = self._refine(data.image, data.coarse[j], data.f)
        return data.refined[j]

    def _walk(self, data: _ViewData | None) -> list[Blob]:
        return [] if data is None else [self._blob(data, j) for j in data.walk_index]

    def _refine(self, image: np.ndarray, b: Blob, f: int) -> Blob:
        """``b`` (a coarse blob) measured again in a full-size window (``rim_centre``)."""
        v = self.vision
        h, w = image.shape[:2]
        half = int(math.ceil(1.4 * b.radius_px)) + 3 + f
        x0, y0 = max(int(b.x_px) - half, 0), max(int(b.y_px) - half, 0)
        x1, y1 = min(int(b.x_px) + half + 1, w), min(int(b.y_px) + half + 1, h)
        win = saturation_mask(cv2.cvtColor(image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV),
                              v.saturation_min, v.value_min)
        got = rim_centre(win, Blob(b.x_px - x0, b.y_px - y0, b.radius_px))
        return Blob(got.x_px + x0, got.y_px + y0, got.radius_px)

    def detect_view(self, view: int, image: np.ndarray) -> list[Blob]:
        """The identified blobs of one view (0 or 1), in order from the clamp, by its own
        walk.

        The search runs on the frame shrunk f times (every f-th pixel of every f-th row, f
        the largest keeping a marker 6 px in radius, as the planar estimator's coarse search:
        2 here), and each blob it finds is measured again in a window of the full frame
        (``rim_centre``): a quarter of the pixels converted and thresholded, the same
        centres."""
        return self._walk(self._view(view, image))

    def _rays(self, view: int, px: np.ndarray) -> np.ndarray:
        """(k, 3) unit world directions of the rays through pixels ``px`` of ``view``."""
        cam = self.cameras[view]
        n = cam.normalised(px)
        d = np.column_stack([n, np.ones(len(n))]) @ cam.rotation
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def _outline(self, data: _ViewData) -> np.ndarray:
        """(p, 2) the full-size outline points (every pixel of the saturated mask's outer
        contours) over the coarse mask's extent in one view."""
        ys, xs = np.nonzero(data.mask)
        if xs.size == 0:
            return np.zeros((0, 2))
        f = data.f
        h, w = data.image.shape[:2]
        x0, y0 = max(f * int(xs.min()) - 2 * f, 0), max(f * int(ys.min()) - 2 * f, 0)
        x1, y1 = min(f * int(xs.max()) + 3 * f, w), min(f * int(ys.max()) + 3 * f, h)
        v = self.vision
        win = saturation_mask(cv2.cvtColor(data.image[y0:y1, x0:x1], cv2.COLOR_BGR2HSV),
                              v.saturation_min, v.value_min)
        contours, _ = cv2.findContours(win, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        big = [c[:, 0, :] for c in contours if c.shape[0] >= 12]
        if not big:
            return np.zeros((0, 2))
        return np.concatenate(big).astype(float) + [x0, y0]

    def _seen(self, data: _ViewData, centre: np.ndarray, radius: float) -> bool:
        """Whether a disc of ``radius`` at ``centre`` lies on the view's saturated mask: at
        least 4 of 13 samples (its centre, six points at half its radius, six at 0.85 of
        it) saturated. The tube in front may cover a band across the disc, so a third of it
        is enough; a marker cut out of the view or painted over leaves none."""
        a = np.linspace(0.0, 2 * math.pi, 6, endpoint=False)
        ring = np.column_stack([np.cos(a), np.sin(a)])
        p = np.vstack([centre, centre + 0.5 * radius * ring,
                       centre + 0.85 * radius * np.roll(ring, 1, axis=0) @ _TURN_30])
        if not np.all(np.isfinite(p)):
            return False
        q = np.floor(p / data.f + 0.5).astype(int)
        h, w = data.mask.shape
        ok = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        return int(np.count_nonzero(data.mask[q[ok, 1], q[ok, 0]])) >= 4

    def estimate(self, images: tuple[np.ndarray, np.ndarray],
                 timestamp_s: float = math.nan) -> StereoEstimate:
        """The StereoEstimate of one pair of frames, taken at the same time."""
        m = self.n_markers
        data: list[_ViewData | None] = []
        problems: list[str] = []
        for i, image in enumerate(images):
            why = validate_image(image)
            if why is not None:
                problems.append(f"camera {i + 1}: bad frame: {why}")
                data.append(None)
                continue
            data.append(self._view(i, np.ascontiguousarray(image)))
        counts = tuple(len(d.walk_index) if d is not None else 0 for d in data)
        if len(images) != 2:
            return StereoEstimate(False, f"need two frames, got {len(images)}", (0, 0),
                                  timestamp_s)

        def walks() -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
            centres = tuple(np.array([[b.x_px, b.y_px] for b in self._walk(d)]).reshape(-1, 2)
                            for d in data)
            return centres, tuple(np.arange(len(c)) for c in centres)

        if problems:
            centres, ident = walks()
            return StereoEstimate(False, "; ".join(problems), counts, timestamp_s,
                                  centres_px=centres, identified=ident)
        # The guide: the view whose walk identified more markers (camera 1 on a tie).
        g = 0 if counts[0] >= counts[1] else 1
        o = 1 - g
        k = counts[g]
        if k < self.vision.min_markers:
            why = [f"camera {v + 1}: too few markers: {counts[v]} of {m}" for v in (0, 1)
                   if counts[v] < self.vision.min_markers]
            centres, ident = walks()
            return StereoEstimate(False, "; ".join(why), counts, timestamp_s,
                                  centres_px=centres, identified=ident)
        res = self._both_walks(data[0], data[1]) if counts[0] == counts[1] == m else None
        if res is None:
            res = self._match(g, o, data[g], data[o], k)
        else:
            g, o = 0, 1
        if isinstance(res, str):
            centres, ident = walks()
            return StereoEstimate(False, res, counts, timestamp_s, centres_px=centres,
                                  identified=ident)
        return self._finish(g, o, data, res, timestamp_s)

    def _depth_costs(self, o: int, origin: np.ndarray, ray: np.ndarray, ts: np.ndarray,
                     outline: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points ``origin + t ray`` at each t of ``ts``: (T, p) the signed distance, px,
        of each nearby outline point of view ``o`` from the marker's circle there, the
        points (p, 2), the 3D points (T, 3)."""
        cam = self.cameras[o]
        p3 = origin + ts[:, None] * ray
        q = cam.project(p3)
        # The contour runs through boundary pixels' centres, half a pixel inside the edge.
        r = cam.focal_px * self.marker_radius_m / cam.depth_m(p3) - _RIM_PX
        if outline.shape[0] == 0 or not np.all(np.isfinite(q)):
            return np.zeros((ts.size, 0)), np.zeros((0, 2)), p3
        lo = q.min(axis=0) - r.max() - 3
        hi = q.max(axis=0) + r.max() + 3
        near = outline[np.all((outline >= lo) & (outline <= hi), axis=1)]
        d = np.linalg.norm(near[None] - q[:, None], axis=-1) - r[:, None]
        return d, near, p3

    def _fill(self, origin: np.ndarray, rays: np.ndarray, pts: np.ndarray,
              support: np.ndarray) -> None:
        """Each marker of ``support`` 0 put on its guide ray where the spline through the
        others (clamp, slope, and every marker of support > 0) passes nearest."""
        keep = np.flatnonzero(support > 0)
        s = np.concatenate([[0.0], self.s_m[keep]])
        p = np.vstack([np.zeros(3), pts[keep]])
        if s.size < 3:
            return
        spline = CubicSpline(s, p, axis=0, bc_type=((1, self.clamp_tangent), "not-a-knot"))
        for i in np.flatnonzero(support == 0):
            want = spline(self.s_m[i])
            pts[i] = origin + float(rays[i] @ (want - origin)) * rays[i]

    def _refine_on_outline(self, o: int, origin: np.ndarray, rays: np.ndarray,
                           pts: np.ndarray, support: np.ndarray, t_ray: np.ndarray,
                           gaps: np.ndarray, outline: np.ndarray) -> None:
        """The markers of ``support`` 1 placed on their guide rays by view ``o``'s outline,
        in place: rounds of a Newton step of each along its ray, fitting the outline points
        that are its own (nearer its circle than any other marker's), a prior of the spacing
        to both neighbours; then those whose circle in view o lies on another's (within
        ``_OVERLAP`` radii) restarted from the spline through the rest, and rounds of all
        again; a marker left
        with fewer than ``_MIN_OWN_POINTS`` own points within 1 px is hidden within the
        others: support 0 (filled in)."""
        co = self.cameras[o]
        k = pts.shape[0]

        def circles() -> tuple[np.ndarray, np.ndarray]:
            return co.project(pts), co.focal_px * self.marker_radius_m / co.depth_m(pts) - _RIM_PX

        centres_o, radii = circles()
        sep = np.linalg.norm(centres_o[:, None] - centres_o[None], axis=-1)
        np.fill_diagonal(sep, np.inf)
        stacked = (support == 1) & (sep.min(axis=1) < _OVERLAP * radii)
        lo = centres_o.min(axis=0) - radii.max() - 4
        hi = centres_o.max(axis=0) + radii.max() + 4
        pts_2d = outline[np.all((outline >= lo) & (outline <= hi), axis=1)]
        if pts_2d.shape[0] == 0:
            support[support == 1] = 0
            return
        h = _FINE_STEP_M
        own_count = np.zeros(k, int)

        def rounds(move: np.ndarray) -> None:
            """Jacobi rounds of the markers ``move``, the others held: each round, every
            outline point near the rod belongs to the marker whose circle it is nearest;
            each marker's own points' squared residuals plus the spacing to both neighbours
            are a parabola in t (the residuals are near linear in it) through three costs,
            and one Newton step on it moves t."""
            n = move.size
            gap_l, gap_r = gaps[move], np.append(gaps, np.nan)[move + 1]
            for _round in range(_ROUNDS + 1):
                left = np.vstack([np.zeros(3), pts])[move]  # the neighbour toward the clamp
                right = np.vstack([pts, np.full((1, 3), np.nan)])[move + 1]
                ts = t_ray[move, None] + np.array([-h, 0.0, h])[None]  # (n, 3)
                p3 = origin + ts[..., None] * rays[move, None]  # (n, 3, 3)
                q = co.project(p3.reshape(-1, 3)).reshape(n, 3, 2)
                r = (co.focal_px * self.marker_radius_m / co.depth_m(p3.reshape(-1, 3))
                     ).reshape(n, 3) - _RIM_PX
                centres_o[move], radii[move] = q[:, 1], r[:, 1]
                res_all = np.abs(np.linalg.norm(pts_2d[:, None] - centres_o[None], axis=-1)
                                 - radii[None])  # (p, k)
                owner = np.argmin(res_all, axis=1)
                best = res_all[np.arange(pts_2d.shape[0]), owner]
                own = (owner[None] == move[:, None]) & (best[None] < _OWN_PX)  # (n, p)
                own_count[move] = np.sum(own & (best[None] < 1.0), axis=1)
                if _round == _ROUNDS:
                    break
                dist = np.linalg.norm(pts_2d[None, None] - q[:, :, None], axis=-1) - \
                    r[..., None]
                cost = np.sum(np.where(own[:, None], dist ** 2, 0.0), axis=-1)  # (n, 3)
                cost = cost + ((np.linalg.norm(p3 - left[:, None], axis=-1) - gap_l[:, None])
                               / _CHAIN_SIGMA_M) ** 2
                tail = np.nan_to_num((np.linalg.norm(p3 - right[:, None], axis=-1)
                                      - gap_r[:, None]) / _CHAIN_SIGMA_M)
                cost = cost + tail ** 2
                curv = cost[:, 0] - 2 * cost[:, 1] + cost[:, 2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    step = np.where(curv > 0, 0.5 * h * (cost[:, 0] - cost[:, 2]) / curv,
                                    np.where(cost[:, 2] < cost[:, 0], h, -h))
                t_ray[move] += np.clip(step, -_FINE_M, _FINE_M)
                pts[move] = origin + t_ray[move, None] * rays[move]

        # The markers whose outline places them first; then those stacked on another
        # restart from the spline through the rest, and all move again.
        rounds(np.flatnonzero((support == 1) & ~stacked))
        if stacked.any():
            mark = support.copy()
            mark[stacked] = 0
            self._fill(origin, rays, pts, mark)
            for i in np.flatnonzero(stacked):
                t_ray[i] = float(rays[i] @ (pts[i] - origin))
            centres_o[:], radii[:] = circles()
            rounds(np.flatnonzero(support == 1))
        support[(support == 1) & (own_count < _MIN_OWN_POINTS)] = 0

    def _check_rims(self, o: int, pts: np.ndarray, support: np.ndarray,
                    outline: np.ndarray) -> str | None:
        """Why the markers of ``support`` 1 do not fit view ``o``'s outline, or None: of the
        48 points of a marker's circle there outside every other marker's disc (at least
        8), fewer than ``_RIM_SEEN_MIN`` with an outline point within 1.5 px. A marker the
        outline fit slid along its ray onto others' circles (where the rod folds back past
        them) leaves its own circle's exposed arc off the outline (29-39 % on the shapes
        that did, 41 % the least of a good one)."""
        co = self.cameras[o]
        c = co.project(pts)
        r = co.focal_px * self.marker_radius_m / co.depth_m(pts) - _RIM_PX
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
            return None
        k = pts.shape[0]
        for i in np.flatnonzero(support == 1):
            ring = c[i] + r[i] * _RING_48
            others = np.delete(np.arange(k), i)
            inside = np.any(np.linalg.norm(ring[:, None] - c[others][None], axis=-1)
                            < r[others][None] - 1.0, axis=1)
            exposed = ring[~inside]
            if exposed.shape[0] < 8:
                continue
            lo, hi = exposed.min(axis=0) - 2, exposed.max(axis=0) + 2
            near = outline[np.all((outline >= lo) & (outline <= hi), axis=1)]
            seen = 0.0 if near.shape[0] == 0 else float(np.mean(np.min(np.linalg.norm(
                exposed[:, None] - near[None], axis=-1), axis=1) < 1.5))
            if seen < _RIM_SEEN_MIN:
                return (f"camera {o + 1}: marker {i + 1} does not fit its outline there "
                        f"({seen:.0%} of its exposed rim seen)")
        return None

    def _both_walks(self, d0: _ViewData, d1: _ViewData) -> _Match | None:
        """The common case's shortcut: both walks reached every marker, and each pair of
        their blobs is what step 3a would take (reprojection < 1.5 px, whole discs, a spacing
        from the previous marker, circles not overlapping in either view); None when any is
        not."""
        w0, w1 = self._walk(d0), self._walk(d1)
        pix = (np.array([[b.x_px, b.y_px] for b in w0]), np.array([[b.x_px, b.y_px] for b in w1]))
        pts = triangulate(*self.cameras, *pix)
        if np.max(reprojection_errors(self.cameras, pts, pix)) >= _MATCH_TOL_PX:
            return None
        gaps = np.diff(np.concatenate([[0.0], self.s_m]))
        d = np.linalg.norm(np.diff(np.vstack([np.zeros(3), pts]), axis=0), axis=1)
        if np.any(np.abs(d - gaps) >= 0.2 * self.rig.camera.marker_diameter_m):
            return None
        for cam, blobs, px in zip(self.cameras, (w0, w1), pix, strict=True):
            r = cam.focal_px * self.marker_radius_m / cam.depth_m(pts)
            if np.any(np.abs(np.array([b.radius_px for b in blobs]) / r - 1.0) >= _SIZE_TOL):
                return None
            sep = np.linalg.norm(px[:, None] - px[None], axis=-1) - _TOUCH * (r[:, None]
                                                                               + r[None])
            np.fill_diagonal(sep, 1.0)
            if np.any(sep < 0):
                return None
        m = self.n_markers
        return _Match(pts, np.full(m, 2), pix[0], w0, list(w1), m, pix[0])

    def _match(self, g: int, o: int, dg: _ViewData, do: _ViewData, k: int) -> _Match | str:
        """Each of the guide view ``g``'s first ``k`` markers placed in 3D with view ``o``'s
        help (module docstring, step 3), or why not."""
        cg, co = self.cameras[g], self.cameras[o]
        m = self.n_markers
        walk_g = self._walk(dg)[:k]
        pix_g = np.array([[b.x_px, b.y_px] for b in walk_g])
        origin = cg.centre_m
        rays = self._rays(g, pix_g)
        gaps = np.diff(np.concatenate([[0.0], self.s_m[:k]]))
        slack = 0.2 * self.rig.camera.marker_diameter_m
        cand = np.array([[b.x_px, b.y_px] for b in do.coarse]).reshape(-1, 2)
        nc = cand.shape[0]
        if nc:
            # Every blob of view o refined, then triangulated with each guide marker at once.
            live = np.arange(nc)
            blobs_o = {int(j): self._blob(do, int(j)) for j in live}
            cand = np.array([[blobs_o[int(j)].x_px, blobs_o[int(j)].y_px] for j in live]
                            ).reshape(-1, 2)
            nc = cand.shape[0]
        if nc:
            pa, pb = np.repeat(pix_g, nc, axis=0), np.tile(cand, (k, 1))
            tri = triangulate(cg, co, pa, pb)
            tri_err = reprojection_errors((cg, co), tri, (pa, pb)).max(axis=1).reshape(k, nc)
            # A whole disc of the marker's size at that depth: a blob of two merged discs,
            # or one cut by the tube, is no measure of its centre.
            radius = np.array([blobs_o[int(j)].radius_px for j in live])
            size = np.abs(np.tile(radius, k) * co.depth_m(tri)
                          / (co.focal_px * self.marker_radius_m) - 1.0).reshape(k, nc)
            tri = tri.reshape(k, nc, 3)
            whole = (tri_err < _MATCH_TOL_PX) & (size < _SIZE_TOL)
        used = np.zeros(nc, bool)
        pts = np.full((k, 3), np.nan)
        support = np.zeros(k, int)
        o_blobs: list[Blob | None] = [None] * k
        outline: np.ndarray | None = None
        t_ray = np.full(k, np.nan)
        for i in range(k):
            prev = pts[i - 1] if i else np.zeros(3)
            guess = prev + gaps[i] * _next_step(pts[:i], self.clamp_tangent)
            if nc:
                d = np.linalg.norm(tri[i] - prev, axis=1)
                near = np.linalg.norm(tri[i] - guess, axis=1)
                ok = ~used & whole[i] & (near < _GUESS_M) & (np.abs(d - gaps[i]) < slack)
                if ok.any():
                    j = int(np.flatnonzero(ok)[np.argmin(near[ok])])
                    pts[i], support[i], o_blobs[i] = tri[i, j], 2, blobs_o[int(live[j])]
                    used[j] = True
            if support[i] == 2:
                continue
            # Not a clear blob in view o: its depth along the guide's ray from view o's
            # outline (the circle of its size on the ray that the outline's points fit),
            # near where the chain's last turn would put it.
            if outline is None:
                outline = self._outline(do)
            t0 = float(rays[i] @ (guess - origin))
            ts = t0 + np.arange(-_SEARCH_M, _SEARCH_M + 1e-9, _STEP_M)
            dist, _near, p3 = self._depth_costs(o, origin, rays[i], ts, outline)
            fit = np.sum(np.maximum(0.0, 1.0 - (dist / _OUTLINE_TOL_PX) ** 2), axis=1)
            chain = ((np.linalg.norm(p3 - prev, axis=1) - gaps[i]) / _CHAIN_SIGMA_M) ** 2 + \
                (np.linalg.norm(p3 - guess, axis=1) / _GUESS_M) ** 2
            best = int(np.argmin(chain - fit))
            t_ray[i] = ts[best]
            pts[i] = p3[best]
            support[i] = 1
        # A blob of view o on another marker's disc there (the two overlap by more than
        # _TOUCH allows) measures neither: such a marker is placed on the outline with the
        # rest.
        if k > 1:
            radii = co.focal_px * self.marker_radius_m / co.depth_m(pts)
            centres_o = co.project(pts)
            sep = np.linalg.norm(centres_o[:, None] - centres_o[None], axis=-1) - \
                _TOUCH * (radii[:, None] + radii[None])
            np.fill_diagonal(sep, 1.0)
            for i in np.flatnonzero((support == 2) & (sep.min(axis=1) < 0)):
                support[i] = 1
                o_blobs[i] = None
                t_ray[i] = float(rays[i] @ (pts[i] - origin))
                pts[i] = origin + t_ray[i] * rays[i]
        if np.any(support == 1):
            if outline is None:
                outline = self._outline(do)
            self._refine_on_outline(o, origin, rays, pts, support, t_ray, gaps, outline)
        # Filled: the point on the guide's ray nearest the spline through the others.
        if np.any(support == 0):
            self._fill(origin, rays, pts, support)
        # View o must show each marker it did not identify (its disc there on the saturated
        # mask), but for one alone between two it shows (filled in from them): the markers
        # are kept from the clamp up to the first unshown one that is the last or has an
        # unshown neighbour toward the tip.
        shown = support == 2
        for i in np.flatnonzero(~shown):
            c = co.project(pts[i:i + 1])[0]
            r = co.focal_px * self.marker_radius_m / float(co.depth_m(pts[i:i + 1])[0])
            shown[i] = self._seen(do, c, r)
        kept = k
        for i in np.flatnonzero(~shown):
            if i == k - 1 or not shown[i + 1]:
                kept = int(i)
                break
        if kept < self.vision.min_markers:
            return f"camera {o + 1}: too few markers: {kept} of {m}"
        lone = np.flatnonzero(~shown[:kept])
        if lone.size:
            support[lone] = 0
            self._fill(origin, rays, pts, support)
        sup = support[:kept]
        # Each kept marker the outline placed checked against it: where its circle there is
        # not inside another marker's disc it is the mask's edge, so the outline must run
        # along it (but where the tube in front crosses it: 41 % at least on the scan's
        # shapes).
        if outline is not None and np.any(sup == 1):
            why = self._check_rims(o, pts[:kept], sup, outline)
            if why is not None:
                return why
        n_filled = int(np.sum(sup == 0))
        if n_filled > _MAX_FILLED or np.any((sup[1:] == 0) & (sup[:-1] == 0)):
            hidden = ", ".join(str(i + 1) for i in np.flatnonzero(sup == 0))
            return (f"camera {o + 1}: markers {hidden} not measured in this view (at most "
                    f"{_MAX_FILLED}, none adjacent, are filled in from their neighbours)")
        return _Match(pts[:kept], sup, pix_g[:kept], walk_g[:kept], o_blobs[:kept], k, pix_g)

    def _finish(self, g: int, o: int, data: list[_ViewData | None], res: _Match,
                timestamp_s: float) -> StereoEstimate:
        m = self.n_markers
        k = res.points_m.shape[0]
        pts = res.points_m
        chain = np.vstack([np.zeros(3), pts])
        d = np.linalg.norm(np.diff(chain, axis=0), axis=-1)
        gap = np.diff(np.concatenate([[0.0], self.s_m[:k]]))
        slack = 0.2 * self.rig.camera.marker_diameter_m
        both = res.support == 2
        o_idx = np.flatnonzero(both)
        o_px = np.array([[res.o_blobs[i].x_px, res.o_blobs[i].y_px] for i in o_idx]
                        ).reshape(-1, 2)
        ident = [None, None]
        cen = [None, None]
        ident[g], cen[g] = np.arange(res.walked), res.g_px_all
        ident[o], cen[o] = o_idx, o_px
        found = (len(ident[0]), len(ident[1]))
        bad = np.flatnonzero((d < 0.6 * gap) | (d > gap + slack))
        if bad.size:
            i = int(bad[0])  # d[i] joins marker i and i + 1, numbered from 1, the clamp 0
            first = "the clamp" if i == 0 else f"marker {i}"
            return StereoEstimate(
                False, f"identities disagree between the views: {first} and marker {i + 1} "
                f"triangulated {d[i] * 1e3:.0f} mm apart, the rod holds {gap[i] * 1e3:.0f} mm",
                found, timestamp_s, centres_px=tuple(cen), identified=tuple(ident))
        err = np.full((k, 2), np.nan)
        err[:, g] = np.linalg.norm(self.cameras[g].project(pts) - res.g_px, axis=-1)
        if o_idx.size:
            err[o_idx, o] = np.linalg.norm(self.cameras[o].project(pts[o_idx]) - o_px,
                                           axis=-1)
        area = np.ones(k)
        for view, blobs, idx in ((g, res.g_blobs, np.arange(k)),
                                 (o, [res.o_blobs[i] for i in o_idx], o_idx)):
            if not len(idx):
                continue
            cam = self.cameras[view]
            predicted = cam.focal_px * self.marker_radius_m / cam.depth_m(pts[idx])
            measured = np.array([b.radius_px for b in blobs])
            ratio = (measured / predicted) ** 2
            area[idx] = np.minimum(area[idx], np.minimum(ratio, 1.0 / ratio))
        worst = np.nanmax(err, axis=1)
        conf = np.exp(-0.5 * (worst / self.sigma_px) ** 2) * area * \
            np.array(_SUPPORT_WEIGHT)[res.support]
        tang = spline_tangents(self.s_m[:k], pts, self.clamp_tangent)
        out_p = np.full((m, 3), np.nan)
        out_t = np.full((m, 3), np.nan)
        out_c = np.zeros(m)
        out_e = np.full((m, 2), np.nan)
        out_s = np.full(m, -1)
        out_p[:k], out_t[:k], out_c[:k], out_e[:k], out_s[:k] = pts, tang, conf, err, \
            res.support
        return StereoEstimate(True, None, found, timestamp_s, out_p, out_t, out_c, out_e,
                              tuple(cen), tuple(ident), out_s)
