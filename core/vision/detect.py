"""Marker centres in an image: the contour detector (default) and the paper's circular Hough.

contour: markers are the only saturated things the camera sees (white/grey background, grey
    backbone), so a saturation threshold in HSV and the outer contours of the mask give one
    blob per marker; its centre is the centroid of the blob's convex hull (the hull closes the
    grey seam where blue meets yellow, whose mix is unsaturated).
hough:   cv2.HoughCircles on the grey image, as the paper's imfindcircles; a circle is kept only
    if its disc is mostly saturated (the clamp and backbone end are round too).

Both take an optional rectangle (x0, y0, x1, y1) so that tracking can search small windows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Blob", "saturation_mask", "detect_contour", "blobs_of_mask", "detect_hough",
           "clip_rect"]

Rect = tuple[int, int, int, int]


@dataclass(frozen=True)
class Blob:
    """A candidate marker: centre (x, y) and radius in full-image px."""

    x_px: float
    y_px: float
    radius_px: float


def clip_rect(x0: float, y0: float, x1: float, y1: float, w: int, h: int) -> Rect | None:
    """Integer rectangle clipped to a w x h image, None when empty."""
    r = (max(int(x0), 0), max(int(y0), 0), min(int(math.ceil(x1)), w), min(int(math.ceil(y1)), h))
    return r if r[2] - r[0] >= 2 and r[3] - r[1] >= 2 else None


def saturation_mask(hsv: np.ndarray, sat_min: int, val_min: int) -> np.ndarray:
    """uint8 mask (255 = marker colour) of an HSV image."""
    return cv2.inRange(hsv, (0, sat_min, val_min), (180, 255, 255))


def detect_contour(hsv: np.ndarray, radius_px: float, sat_min: int, val_min: int,
                   offset: tuple[int, int] = (0, 0)) -> list[Blob]:
    """Blobs of marker size in ``hsv`` (a full image or a crop whose corner is ``offset``)."""
    return blobs_of_mask(saturation_mask(hsv, sat_min, val_min), radius_px, offset)


def blobs_of_mask(mask: np.ndarray, radius_px: float,
                  offset: tuple[int, int] = (0, 0)) -> list[Blob]:
    """Blobs of marker size in a saturation mask (its corner at ``offset`` in the image)."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    area_ref = math.pi * radius_px**2
    out = []
    for c in contours:
        if c.shape[0] < 5:
            continue
        # A convex hull's area is at most its bounding box's: a contour whose box is too
        # small is no marker, known without the two OpenCV calls below (most of a tracking
        # window's contours are slivers of the neighbouring markers).
        _x, _y, bw, bh = cv2.boundingRect(c)
        if bw * bh < 0.3 * area_ref:
            continue
        hull = cv2.convexHull(c)
        mo = cv2.moments(hull)
        a = mo["m00"]
        # A twisted marker is foreshortened (area ~ cos twist); a partly occluded one smaller.
        if not (0.3 * area_ref <= a <= 1.8 * area_ref):
            continue
        # The contour runs through boundary pixel centres, half a pixel inside the edge.
        r = math.sqrt(a / math.pi) + 0.5
        out.append(Blob(mo["m10"] / a + offset[0], mo["m01"] / a + offset[1], r))
    return out


def detect_hough(grey: np.ndarray, hsv: np.ndarray, radius_px: float, sat_min: int,
                 val_min: int, offset: tuple[int, int] = (0, 0)) -> list[Blob]:
    """Circles of marker size in ``grey``, kept where ``hsv`` (same crop) is saturated."""
    circles = cv2.HoughCircles(
        grey, cv2.HOUGH_GRADIENT, dp=1.5, minDist=max(2.0, 1.8 * radius_px), param1=100,
        param2=max(8.0, 0.9 * radius_px), minRadius=max(1, int(0.75 * radius_px)),
        maxRadius=int(math.ceil(1.3 * radius_px)),
    )
    if circles is None:
        return []
    mask = saturation_mask(hsv, sat_min, val_min)
    h, w = mask.shape
    out = []
    for x, y, r in circles[0]:
        rect = clip_rect(x - 0.6 * r, y - 0.6 * r, x + 0.6 * r, y + 0.6 * r, w, h)
        if rect is None:
            continue
        patch = mask[rect[1]:rect[3], rect[0]:rect[2]]
        if patch.mean() < 0.6 * 255:
            continue
        out.append(Blob(float(x) + offset[0], float(y) + offset[1], float(r)))
    return out
