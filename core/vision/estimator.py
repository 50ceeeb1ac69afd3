"""MarkerEstimator: one camera Frame -> a StateEstimate (paper section IV).

Pipeline: find marker centres (contour or Hough, detect.py), give them identities by their order
along the arm from the clamp, orient each from its colour segments (orient.py), map to the rod
frame (calibrate.py), cross-check each orientation against the direction between its
neighbours' centres, and interpolate theta onto the controller's grid.

Tracking: after a frame where every marker was found, the next frame is searched only in a small
window around each marker's predicted position (constant velocity); the window result is kept
only if every marker is found again and the chain's spacing is plausible, otherwise the full
frame is searched. Identities in a window come from the track. The full-frame search (contour
detector) starts on the frame shrunk (3x at 720p) and measures each marker it identifies there
in a full-size window, so it finds the same blobs as a full-size search for less CPU; when a
marker is missing there, the full-size search decides (issue 22).

An estimator keeps this track, so it serves one camera from one thread.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from core.estimation import MarkerObservation, StateEstimate, grid_from_markers
from core.kinematics import make_grid
from core.params import RigParams
from core.vision.calibrate import (
    CalibrationError,
    PixelMap,
    calibrate_hanging,
    pixel_map_for_rig,
    pixel_map_from_camera,
    wrap_angle,
)
from core.vision.detect import Blob, blobs_of_mask, clip_rect, detect_contour, detect_hough
from core.vision.orient import orient_markers

__all__ = ["MarkerEstimator", "validate_image", "calibrate_from_image"]

# The coarse search shrinks the frame as far as markers keep this radius (px), and is not used
# below twice it (the contour detector's area test and 5-point rule want a blob of some pixels).
_COARSE_MIN_R = 6.0


def validate_image(image: object) -> str | None:
    """Why ``image`` is not a BGR uint8 (H, W, 3) frame, or None when it is."""
    if not isinstance(image, np.ndarray):
        return f"frame image is {type(image).__name__}, not an array"
    if image.dtype != np.uint8:
        return f"frame image dtype {image.dtype}, expected uint8"
    if image.ndim != 3 or image.shape[2] != 3:
        return f"frame image shape {image.shape}, expected (H, W, 3)"
    if image.shape[0] < 16 or image.shape[1] < 16:
        return f"frame image {image.shape[1]}x{image.shape[0]} px is too small"
    return None


class MarkerEstimator:
    """Estimates theta(s) from frames of a rig's camera.

    ``pixel_map`` overrides the rig's (calibration or camera model), e.g. in tests.
    """

    def __init__(self, rig: RigParams, pixel_map: PixelMap | None = None, *,
                 coarse_search: bool = True) -> None:
        self.rig = rig
        self.vision = rig.vision
        self.grid = make_grid(rig)
        self.pixel_map = pixel_map or pixel_map_for_rig(rig)
        self.n_markers = int(self.grid.marker_s_m.shape[0])
        self.radius_px = 0.5 * rig.camera.marker_diameter_m / self.pixel_map.scale_m_per_px
        self._track: np.ndarray | None = None  # (m, 2) centres px of the last full set
        self._velocity = np.zeros((self.n_markers, 2))
        # Which search the last frame used: "tracked" (windows around the predicted centres),
        # "coarse" (the full frame shrunk, then windows at full size around what it
        # found) or "full" (the full frame at full size).
        self.last_path = "none"
        # The full-frame search starts on a shrunk frame when markers are big enough to be
        # found there (r >= 2 * _COARSE_MIN_R px) and the detector is the contour one.
        self.coarse_search = coarse_search
        self._windows: np.ndarray | None = None  # the stacked windows, reused frame to frame

    def reset(self) -> None:
        """Forget the track (e.g. after a camera change)."""
        self._track = None
        self._velocity[:] = 0.0

    # -- detection ------------------------------------------------------------------------

    def detect(self, image: np.ndarray) -> list[tuple[Blob, float]]:
        """Every marker-like blob in the full image and its image angle (NaN if unreadable),
        in no particular order: no identities, no track."""
        why = validate_image(image)
        if why is not None:
            raise ValueError(why)
        blobs = self._detect_full(image)
        v = self.vision
        angles = orient_markers(image, np.array([[b.x_px, b.y_px] for b in blobs]),
                                self.radius_px, v.saturation_min, v.value_min)[0]
        return list(zip(blobs, angles.tolist(), strict=True))

    def _detect_full(self, image: np.ndarray) -> list[Blob]:
        v = self.vision
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        if v.method == "hough":
            grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            return detect_hough(grey, hsv, self.radius_px, v.saturation_min, v.value_min)
        return detect_contour(hsv, self.radius_px, v.saturation_min, v.value_min)

    def _detect_coarse(self, image: np.ndarray) -> list[Blob] | None:
        """The full-frame search on the frame shrunk f times (f >= 2, nearest-neighbour: every
        f-th pixel of every f-th row, so the mask is the full mask's subsample): markers found
        there, identified, then each measured in a window of the full image around its
        coarse centre, as tracking does, so the centres are those of the full-size search.
        None unless every marker is found so (then the full-size search decides)."""
        v = self.vision
        # The coarsest scale at which a marker keeps _COARSE_MIN_R px (3 at 720p, 4 at 1080p).
        f = int(self.radius_px // _COARSE_MIN_R)
        if not self.coarse_search or v.method != "contour" or f < 2:
            return None
        h, w = image.shape[:2]
        small = cv2.resize(image, (w // f, h // f), interpolation=cv2.INTER_NEAREST)
        blobs = detect_contour(cv2.cvtColor(small, cv2.COLOR_BGR2HSV), self.radius_px / f,
                               v.saturation_min, v.value_min)
        # Nearest-neighbour shrinking keeps source pixel ~f j as pixel j.
        sx, sy = w / small.shape[1], h / small.shape[0]
        found = self._identify([Blob(sx * b.x_px, sy * b.y_px, f * b.radius_px)
                                for b in blobs])
        if len(found) != self.n_markers:
            return None
        coarse = np.array([[found[i].x_px, found[i].y_px] for i in range(self.n_markers)])
        return self._detect_windows(image, coarse)

    def _detect_tracked(self, image: np.ndarray) -> list[Blob] | None:
        """One blob per marker from windows around the predicted centres, or None."""
        assert self._track is not None
        v = self.vision
        h, w = image.shape[:2]
        r = self.radius_px
        pred = self._track + self._velocity
        if v.method == "hough":
            half = 2.5 * r + np.abs(self._velocity).max()
            rect = clip_rect(pred[:, 0].min() - half, pred[:, 1].min() - half,
                             pred[:, 0].max() + half, pred[:, 1].max() + half, w, h)
            if rect is None:
                return None
            crop = image[rect[1]:rect[3], rect[0]:rect[2]]
            blobs = detect_hough(cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY),
                                 cv2.cvtColor(crop, cv2.COLOR_BGR2HSV), r,
                                 v.saturation_min, v.value_min, (rect[0], rect[1]))
            return self._match(blobs, pred)
        return self._detect_windows(image, pred)

    def _detect_windows(self, image: np.ndarray, pred: np.ndarray) -> list[Blob] | None:
        """The contour detector in a window around each of the m centres ``pred`` (m, 2):
        one blob per marker, the nearest to its prediction, or None when one is missing."""
        v = self.vision
        h, w = image.shape[:2]
        r = self.radius_px
        # Neighbours sit 3 r apart; the window reaches 2 r beyond the prediction, so the nearest
        # blob to the prediction is this marker unless it moved > 1.5 r unpredicted. The m
        # windows are stacked into one image (a blank row between them keeps their blobs
        # apart) so that conversion, threshold and contours are one OpenCV call each.
        half = int(math.ceil(2.0 * r)) + 2
        size = 2 * half + 1
        pitch = size + 1
        corners = np.rint(pred).astype(int) - half
        if (corners[:, 0] + size <= 0).any() or (corners[:, 1] + size <= 0).any() or \
                (corners[:, 0] >= w).any() or (corners[:, 1] >= h).any():
            return None
        # The stack is kept from frame to frame (no allocation a period); the blank rows are
        # never written, and a window cut by the image's edge is zeroed first.
        shape = (self.n_markers * pitch, size, 3)
        stack = self._windows
        if stack is None or stack.shape != shape:
            stack = self._windows = np.zeros(shape, np.uint8)
        for i, (x0, y0) in enumerate(corners):
            xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + size, w), min(y0 + size, h)
            if xb - xa < size or yb - ya < size:
                stack[i * pitch:i * pitch + size] = 0
            stack[i * pitch + ya - y0:i * pitch + yb - y0, xa - x0:xb - x0] = image[ya:yb, xa:xb]
        # Pixelwise steps see the stack as one row (OpenCV converts short rows ~9x slower).
        mask = cv2.inRange(cv2.cvtColor(stack.reshape(1, -1, 3), cv2.COLOR_BGR2HSV),
                           (0, v.saturation_min, v.value_min), (180, 255, 255))
        blobs = blobs_of_mask(mask.reshape(shape[:2]), r)
        best: list[Blob | None] = [None] * self.n_markers
        best_d = np.full(self.n_markers, np.inf)
        for b in blobs:
            i = min(int(b.y_px // pitch), self.n_markers - 1)
            x = b.x_px + corners[i, 0]
            y = b.y_px - i * pitch + corners[i, 1]
            d = math.hypot(x - pred[i, 0], y - pred[i, 1])
            if d < best_d[i]:
                best_d[i] = d
                best[i] = Blob(x, y, b.radius_px)
        if not np.all(best_d <= 1.5 * r):
            return None
        return [b for b in best if b is not None]

    def _match(self, blobs: list[Blob], pred: np.ndarray) -> list[Blob] | None:
        if len(blobs) < self.n_markers:
            return None
        pts = np.array([[b.x_px, b.y_px] for b in blobs])
        out = []
        for i in range(self.n_markers):
            d = np.hypot(*(pts - pred[i]).T)
            j = int(np.argmin(d))
            if d[j] > 1.5 * self.radius_px:
                return None
            out.append(blobs[j])
        return out

    def _chain_ok(self, centres_px: np.ndarray) -> bool:
        """Neighbouring centres about one marker spacing apart (the chord of a bent arc is a
        little shorter than the arc)."""
        s = np.concatenate([[0.0], self.grid.marker_s_m])
        rod = self.pixel_map.to_rod(centres_px)
        pts = np.vstack([[0.0, 0.0], rod])
        d = np.hypot(*np.diff(pts, axis=0).T)
        gap = np.diff(s)
        slack = 0.2 * self.rig.camera.marker_diameter_m
        return bool(np.all((d > 0.6 * gap) & (d < 1.25 * gap + slack)))

    def _identify(self, blobs: list[Blob]) -> dict[int, Blob]:
        """Marker index -> blob, by walking the arm from the clamp: the nearest blob next, its
        index the one whose arc-length step best matches the distance (chord <= arc)."""
        if not blobs:
            return {}
        s = self.grid.marker_s_m
        pts = self.pixel_map.to_rod(np.array([[b.x_px, b.y_px] for b in blobs]))
        remaining = list(range(len(blobs)))
        prev_pos = np.zeros(2)
        prev_s = 0.0
        prev_idx = -1
        tol = 0.5 * float(np.min(np.diff(np.concatenate([[0.0], s]))))
        out: dict[int, Blob] = {}
        while remaining and prev_idx < self.n_markers - 1:
            d = np.hypot(*(pts[remaining] - prev_pos).T)
            k = int(np.argmin(d))
            dist = float(d[k])
            steps = s[prev_idx + 1:] - prev_s
            j = int(np.argmin(np.abs(steps - dist)))
            if abs(steps[j] - dist) > tol:
                break  # nothing at a marker's distance: the rest is not on the arm
            idx = prev_idx + 1 + j
            b = remaining.pop(k)
            out[idx] = blobs[b]
            prev_pos, prev_s, prev_idx = pts[b], float(s[idx]), idx
        return out

    # -- estimate ---------------------------------------------------------------------------

    def estimate(self, frame: object) -> StateEstimate:
        """The StateEstimate of one Frame (anything with .image and .timestamp_s)."""
        ts = getattr(frame, "timestamp_s", math.nan)
        try:
            ts = float(ts)
        except (TypeError, ValueError):
            ts = math.nan
        image = getattr(frame, "image", None)
        why = validate_image(image)
        if why is not None:
            self.reset()
            return StateEstimate.invalid(f"bad frame: {why}", 0, ts)
        assert isinstance(image, np.ndarray)
        if not image.flags.c_contiguous:
            image = np.ascontiguousarray(image)
        m = self.n_markers
        found: dict[int, Blob] | None = None
        if self.vision.track_roi and self._track is not None:
            tracked = self._detect_tracked(image)
            if tracked is not None:
                c = np.array([[b.x_px, b.y_px] for b in tracked])
                if self._chain_ok(c):
                    found = dict(enumerate(tracked))
                    self.last_path = "tracked"
        if found is None:
            coarse = self._detect_coarse(image)
            if coarse is not None:
                c = np.array([[b.x_px, b.y_px] for b in coarse])
                if self._chain_ok(c):
                    found = dict(enumerate(coarse))
                    self.last_path = "coarse"
        if found is None:
            found = self._identify(self._detect_full(image))
            self.last_path = "full"
        idx = sorted(found)
        centres = np.array([[found[i].x_px, found[i].y_px] for i in idx]).reshape(-1, 2)
        v = self.vision
        angles = orient_markers(image, centres, self.radius_px, v.saturation_min,
                                v.value_min)[0]
        self._update_track(idx, centres)
        obs = tuple(
            MarkerObservation(float(c[0]), float(c[1]), float(a), float(found[i].radius_px), i)
            for i, c, a in zip(idx, centres, angles, strict=True)
        )
        n = len(idx)
        if n < v.min_markers:
            return StateEstimate.invalid(f"too few markers: {n} of {m}", n, ts, obs)
        theta_m, worst = self._theta(idx, centres, angles)
        if theta_m is None:
            return StateEstimate.invalid("marker orientations could not be measured", n, ts, obs)
        return StateEstimate(True, None, n, ts, theta_m, grid_from_markers(self.grid, theta_m),
                             obs, cross_check_rad=worst)

    def _update_track(self, idx: list[int], centres: np.ndarray) -> None:
        if len(idx) != self.n_markers:
            self.reset()
            return
        if self._track is not None and self.last_path == "tracked":
            self._velocity = centres - self._track
        else:
            self._velocity = np.zeros_like(centres)
        self._track = centres.copy()

    def _theta(self, idx: list[int], centres: np.ndarray,
               angles: np.ndarray) -> tuple[np.ndarray | None, float]:
        """theta at all markers (rad) from the found ones, and the worst cross-check gap."""
        s_all = self.grid.marker_s_m
        s = s_all[idx]
        theta = self.pixel_map.theta_from_image_angle(angles)
        # Chord directions: the tangent at a marker ~ the direction from its previous to its
        # next neighbour (the clamp before the first; the last uses its previous one).
        rod = np.vstack([[0.0, 0.0], self.pixel_map.to_rod(centres)])
        prev_pts = rod[:-1]
        next_pts = np.vstack([rod[2:], rod[-1:]])
        dv = next_pts - prev_pts
        chord = np.arctan2(dv[:, 0], dv[:, 1])
        gap = np.abs(wrap_angle(theta - chord))
        bad = ~np.isfinite(theta) | (gap > self.vision.cross_check_rad)
        worst = float(np.max(gap[np.isfinite(gap)])) if np.isfinite(gap).any() else math.nan
        if bad.all():
            return None, worst
        theta = np.where(bad, chord, theta)
        # Continuous from the clamp: the arm may curl past +-pi.
        th = np.unwrap(np.concatenate([[self.grid.clamp_angle_rad], theta]))[1:]
        if len(idx) == self.n_markers:
            return th, worst
        s0 = np.concatenate([[0.0], s])
        t0 = np.concatenate([[self.grid.clamp_angle_rad], th])
        return np.interp(s_all, s0, t0), worst


def calibrate_from_image(rig: RigParams, image: np.ndarray) -> tuple[PixelMap, float]:
    """Calibration from an image of the straight arm hanging under gravity (theta = 0).

    Markers are found with the camera model's marker size; their order from the clamp comes from
    their own axes (which point away from it), so neither the clamp nor a prior calibration is
    needed. Returns the map and the fit's rms residual in px (calibrate.calibrate_hanging).
    """
    est = MarkerEstimator(rig, pixel_map_from_camera(rig.camera))
    found = est.detect(image)
    m = est.n_markers
    if len(found) != m:
        raise CalibrationError(f"calibration needs all {m} markers, found {len(found)}")
    pts = np.array([[b.x_px, b.y_px] for b, _ in found])
    angles = np.array([a for _, a in found])
    if not np.isfinite(angles).all():
        raise CalibrationError("calibration: a marker's orientation could not be read")
    down = np.array([np.mean(np.sin(angles)), np.mean(np.cos(angles))])
    order = np.argsort(pts @ down)
    return calibrate_hanging(rig, pts[order], angles[order])
