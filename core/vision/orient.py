"""A marker's rotation from its four colour-segment centroids (paper section IV).

Pixels inside the disc that are saturated enough are classified by hue into the four
quadrants (markers.py); each quadrant's centroid gives one direction from the marker's
central point, and each direction, less its known offset (pi/4 + q pi/2), is one vote for the
axis angle. The votes are combined by a weighted circular mean, votes more than
``outlier_rad`` from it are dropped and the mean retaken, so one smeared or shadowed quadrant
does not drag the angle. The central point is the mean of the four centroids when all four are
seen (it then does not depend on the detector's centre); otherwise the detected centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from core.vision.markers import QUADRANT_HUE

__all__ = ["Orientation", "marker_orientation", "HUE_TO_QUADRANT"]


def _hue_table() -> np.ndarray:
    hues = np.arange(256, dtype=float)
    ref = np.asarray(QUADRANT_HUE)
    d = np.abs(hues[:, None] - ref[None, :])
    d = np.minimum(d, 180.0 - d)  # OpenCV hue wraps at 180
    return np.argmin(d, axis=1).astype(np.uint8)


HUE_TO_QUADRANT = _hue_table()
_LABEL_LUT = HUE_TO_QUADRANT  # cv2.LUT needs 256 entries; hue never exceeds 180
_KERNEL = np.ones((3, 3), np.uint8)
_OFFSETS = tuple(math.pi / 4 + k * math.pi / 2 for k in range(4))


@dataclass(frozen=True)
class Orientation:
    """The axis angle of one marker (image angle, rad) or NaN, and how it was found.

    ``spread_rad`` is the largest deviation of a kept vote from the result; ``quadrants`` how
    many votes were kept.
    """

    angle_rad: float
    spread_rad: float
    quadrants: int


def marker_orientation(hsv: np.ndarray, x_px: float, y_px: float, radius_px: float,
                       sat_min: int, val_min: int, outlier_rad: float = 0.35) -> Orientation:
    """Orientation of the marker centred near (x_px, y_px) in ``hsv`` (H, W, 3) uint8.

    (x, y) are in ``hsv``'s own pixel coordinates (a crop is fine).
    """
    h, w = hsv.shape[:2]
    rr = 0.92 * radius_px  # keep off the anti-aliased rim and the backbone behind it
    x0, x1 = max(int(math.floor(x_px - rr)), 0), min(int(math.ceil(x_px + rr)) + 1, w)
    y0, y1 = max(int(math.floor(y_px - rr)), 0), min(int(math.ceil(y_px + rr)) + 1, h)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return Orientation(math.nan, math.nan, 0)
    crop = hsv[y0:y1, x0:x1]
    ph, pw = crop.shape[:2]
    disc = np.zeros((ph, pw), np.uint8)
    cv2.circle(disc, (int(round((x_px - x0) * 16)), int(round((y_px - y0) * 16))),
               int(rr * 16), 255, -1, cv2.LINE_8, 4)
    usable = cv2.bitwise_and(cv2.inRange(crop, (0, sat_min, val_min), (180, 255, 255)), disc)
    label = cv2.LUT(np.ascontiguousarray(crop[..., 0]), _LABEL_LUT)
    label[usable == 0] = 4
    # A pixel counts only if its 3x3 neighbourhood has one label: this drops the one-pixel
    # seams between quadrants, whose mixed colours take another quadrant's hue (red + green
    # mixes to yellow). A quarter disc erodes symmetrically about its bisector, so its
    # centroid direction is kept.
    pure = cv2.erode(label, _KERNEL) == cv2.dilate(label, _KERNEL)
    lab = label[pure]
    ys, xs = np.nonzero(pure)
    counts = np.bincount(lab, minlength=5)
    sx = np.bincount(lab, weights=xs, minlength=5)
    sy = np.bincount(lab, weights=ys, minlength=5)
    min_count = 0.15 * (math.pi * rr * rr / 4)
    ok = [bool(counts[k] >= min_count) for k in range(4)]
    if sum(ok) < 2:
        return Orientation(math.nan, math.nan, sum(ok))
    cent = [(sx[k] / counts[k] + x0 - x_px, sy[k] / counts[k] + y0 - y_px) if ok[k] else None
            for k in range(4)]
    if all(ok):
        mx = sum(c[0] for c in cent) / 4
        my = sum(c[1] for c in cent) / 4
        cent = [(c[0] - mx, c[1] - my) for c in cent]
    votes = [(math.atan2(c[0], c[1]) - _OFFSETS[k], float(counts[k]))
             for k, c in enumerate(cent) if c is not None]
    angle, kept = _robust_circular_mean(votes, outlier_rad)
    if len(kept) < 2:
        return Orientation(math.nan, math.nan, len(kept))
    spread = max(abs(_wrap(v - angle)) for v in kept)
    return Orientation(angle, spread, len(kept))


def _wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def _robust_circular_mean(votes: list[tuple[float, float]],
                          outlier_rad: float) -> tuple[float, list[float]]:
    """Weighted circular mean of (angle, weight) votes, retaken without votes beyond
    ``outlier_rad`` (at most twice); returns it and the kept angles."""

    def mean(vs: list[tuple[float, float]]) -> float:
        return math.atan2(sum(w * math.sin(a) for a, w in vs), sum(w * math.cos(a) for a, w in vs))

    kept = votes
    angle = mean(kept)
    for _ in range(2):
        new = [(a, w) for a, w in votes if abs(_wrap(a - angle)) <= outlier_rad]
        if len(new) < 2 or len(new) == len(kept):
            break
        kept = new
        angle = mean(kept)
    return angle, [a for a, _ in kept]
