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

__all__ = ["Orientation", "orient_markers", "HUE_TO_QUADRANT"]


def _hue_table() -> np.ndarray:
    hues = np.arange(256, dtype=float)
    ref = np.asarray(QUADRANT_HUE)
    d = np.abs(hues[:, None] - ref[None, :])
    d = np.minimum(d, 180.0 - d)  # OpenCV hue wraps at 180
    return np.argmin(d, axis=1).astype(np.uint8)


HUE_TO_QUADRANT = _hue_table()
_KERNEL = np.ones((3, 3), np.uint8)
_CLASSES = np.arange(4, dtype=np.uint8)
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


_GRIDS: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _index_grids(k: int, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column and row index of every pixel of k stacked size x size crops (flat) and each
    crop's label offset 5 i (k, 1), built once per shape (the estimator asks for one or two)."""
    key = (k, size)
    grids = _GRIDS.get(key)
    if grids is None:
        j = np.arange(size)
        cols = np.tile(np.tile(j, size), k)
        rows = np.tile(np.repeat(j, size), k)
        grids = (cols, rows, 5 * np.arange(k)[:, None])
        if len(_GRIDS) < 64:
            _GRIDS[key] = grids
    return grids


def _stack_crops(image: np.ndarray, corners: np.ndarray, size: int) -> np.ndarray:
    """(k*size, size, 3) crops of ``image`` with top-left ``corners`` (k, 2); zeros (unusable:
    value 0) where a crop leaves the image."""
    h, w = image.shape[:2]
    out = np.zeros((corners.shape[0] * size, size, 3), np.uint8)
    for i, (x0, y0) in enumerate(corners):
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + size, w), min(y0 + size, h)
        if xb > xa and yb > ya:
            out[i * size + ya - y0:i * size + yb - y0, xa - x0:xb - x0] = image[ya:yb, xa:xb]
    return out


def orient_markers(image: np.ndarray, centres_px: np.ndarray, radius_px: float, sat_min: int,
                   val_min: int, outlier_rad: float = 0.35,
                   is_hsv: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orientations of k markers at once: (angles (k,) rad or NaN, spread (k,), quadrants (k,)).

    ``image`` is BGR (or HSV with ``is_hsv``); ``centres_px`` (k, 2) in its pixel coordinates.
    The k crops are stacked into one image so that the colour conversion, thresholds and
    morphology are one OpenCV call each rather than k.
    """
    c = np.asarray(centres_px, dtype=float).reshape(-1, 2)
    k = c.shape[0]
    nan = np.full(k, np.nan)
    if k == 0:
        return nan, nan, np.zeros(0, int)
    rr = 0.92 * radius_px  # keep off the anti-aliased rim and the backbone behind it
    half = int(math.ceil(rr)) + 1
    size = 2 * half + 1
    corners = np.rint(c).astype(int) - half
    stack = _stack_crops(image, corners, size)
    # Pixelwise steps see the stack as one row: OpenCV's colour conversion costs ~9x as much
    # per pixel on rows as short as a crop's (measured, bench/README.md "Vision").
    flat = stack.reshape(1, -1, 3)
    hsv = flat if is_hsv else cv2.cvtColor(flat, cv2.COLOR_BGR2HSV)
    usable = cv2.inRange(hsv, (0, sat_min, val_min), (180, 255, 255)).reshape(k * size, size) > 0
    # Offsets of every stacked pixel from its own marker's centre.
    off = c - corners  # centre within its crop
    grid = np.arange(size, dtype=np.float32)
    dx = grid[None, None, :] - off[:, 0, None, None].astype(np.float32)
    dy = grid[None, :, None] - off[:, 1, None, None].astype(np.float32)
    inside = (dx * dx + dy * dy <= rr * rr).reshape(k * size, size)
    label = cv2.LUT(np.ascontiguousarray(hsv[..., 0]), HUE_TO_QUADRANT).reshape(k * size, size)
    label[~(usable & inside)] = 4
    # A pixel counts only if its 3x3 neighbourhood has one label: this drops the one-pixel
    # seams between quadrants, whose mixed colours take another quadrant's hue (red + green
    # mixes to yellow). A quarter disc erodes symmetrically about its bisector, so its
    # centroid direction is kept. Crop borders are outside every disc, so crops don't mix.
    pure = cv2.erode(label, _KERNEL) == cv2.dilate(label, _KERNEL)
    label[~pure] = 4
    # Per (marker, quadrant) pixel count and sums of column and row indices from two
    # histograms of the stacked labels, by (marker, label, column) and (marker, label, row):
    # integer counts, so the sums are exact, at a fraction of the cost of a (k, 4, size, size)
    # one-hot.
    cols, rows, base = _index_grids(k, size)
    bins = (label.reshape(k, size * size) + base).ravel() * size
    n = 5 * k * size
    hx = np.bincount(bins + cols, minlength=n).reshape(k, 5, size)[:, :4]
    hy = np.bincount(bins + rows, minlength=n).reshape(k, 5, size)[:, :4]
    grid64 = np.arange(size, dtype=float)
    counts = hx.sum(axis=2).astype(float)
    sx = hx @ grid64 - counts * off[:, :1]
    sy = hy @ grid64 - counts * off[:, 1:]
    ok = counts >= 0.15 * (math.pi * rr * rr / 4)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx = np.where(ok, sx / counts, 0.0)
        cy = np.where(ok, sy / counts, 0.0)
    full = ok.all(axis=1)
    cx[full] -= cx[full].mean(axis=1, keepdims=True)
    cy[full] -= cy[full].mean(axis=1, keepdims=True)
    votes = np.arctan2(cx, cy) - np.asarray(_OFFSETS)
    z = np.exp(1j * votes)
    weights = np.where(ok, counts, 0.0)
    keep = ok.copy()
    angle = np.angle(np.sum(weights * z, axis=1))
    for _ in range(2):
        dev = np.abs(np.angle(z * np.exp(-1j * angle)[:, None]))
        new = ok & (dev <= outlier_rad)
        redo = new.sum(axis=1) >= 2
        keep = np.where(redo[:, None], new, keep)
        angle = np.angle(np.sum(np.where(keep, weights, 0.0) * z, axis=1))
    dev = np.where(keep, np.abs(np.angle(z * np.exp(-1j * angle)[:, None])), 0.0)
    nq = keep.sum(axis=1)
    good = nq >= 2
    return np.where(good, angle, np.nan), np.where(good, dev.max(axis=1), np.nan), nq
