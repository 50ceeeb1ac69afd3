"""The four-quadrant marker (docs/markers.md) and its printable sheet.

A disc split into four quadrants coloured red, green, blue, yellow counter-clockwise as seen
by the camera. The marker's axis points along the backbone away from the clamp; the red
quadrant is the first one counter-clockwise from the axis, so quadrant q (0 red .. 3 yellow)
spans image angles [axis + q pi/2, axis + (q+1) pi/2] and its centroid lies at
axis + pi/4 + q pi/2, 4r/(3 pi) from the centre. Image angles are measured from image +y
toward +x (counter-clockwise on screen), see calibrate.py.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "QUADRANT_NAMES",
    "QUADRANT_BGR",
    "QUADRANT_HUE",
    "draw_marker",
    "marker_sheet",
]

QUADRANT_NAMES = ("red", "green", "blue", "yellow")
QUADRANT_BGR = ((0, 0, 230), (0, 190, 0), (230, 40, 0), (0, 220, 240))
# OpenCV hue (0..180) of each quadrant's colour, for classification in orient.py.
QUADRANT_HUE = (0.0, 60.0, 120.0, 30.0)
# Offset of a quadrant's centroid from the centre of the disc, in radii: 4 / (3 pi).
CENTROID_RADIUS = 4.0 / (3.0 * math.pi)

_SHIFT = 4  # sub-pixel bits for cv2 drawing
_ONE = 1 << _SHIFT


def draw_marker(image: np.ndarray, centre_px: tuple[float, float], radius_px: float,
                axis_angle_rad: float, twist_rad: float = 0.0,
                colours: tuple[tuple[int, int, int], ...] = QUADRANT_BGR,
                supersample: int = 8) -> None:
    """Draw one marker in place, area-sampled: sub-pixel centre and angle, true edge colours.

    ``twist_rad`` turns the disc about the marker's axis out of the image plane, which
    foreshortens it across the axis by cos(twist) (the paper's main vision error). The marker is
    rasterised ``supersample`` times finer and area-averaged down, because cv2.ellipse rounds its
    angles to whole degrees and stacked anti-aliased polygons bias shared edges toward the one
    drawn last (a ~1.4 deg rotation of the measured angle at r = 19 px).
    """
    h, w = image.shape[:2]
    cx, cy = float(centre_px[0]), float(centre_px[1])
    x0, y0 = int(math.floor(cx - radius_px - 2)), int(math.floor(cy - radius_px - 2))
    x1, y1 = int(math.ceil(cx + radius_px + 3)), int(math.ceil(cy + radius_px + 3))
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx1 <= cx0 or cy1 <= cy0:
        return
    k = int(supersample)
    pw, ph = x1 - x0, y1 - y0
    big = np.zeros((ph * k, pw * k, 3), np.uint8)
    cover = np.zeros((ph * k, pw * k), np.uint8)
    steps = max(6, int(math.ceil(radius_px)))  # vertices per quadrant arc
    along = np.array([math.sin(axis_angle_rad), math.cos(axis_angle_rad)])
    # Counter-clockwise on screen from the axis (x right, y down) is the axis turned by +90 deg
    # in image angle, foreshortened by the twist.
    across = np.array([along[1], -along[0]]) * abs(math.cos(twist_rad))
    # Image pixel i spans [i - 1/2, i + 1/2]; fine pixel j's centre is at x0 - 1/2 + (j + 1/2)/k.
    centre = (np.array([cx - x0, cy - y0]) + 0.5) * k - 0.5
    rk = radius_px * k
    for q, colour in enumerate(colours):
        u = np.linspace(q * math.pi / 2, (q + 1) * math.pi / 2, steps + 1)
        arc = centre + rk * (np.cos(u)[:, None] * along + np.sin(u)[:, None] * across)
        poly = [np.rint(np.vstack([centre, arc]) * _ONE).astype(np.int32)]
        cv2.fillPoly(big, poly, colour, cv2.LINE_8, _SHIFT)
        cv2.fillPoly(cover, poly, 255, cv2.LINE_8, _SHIFT)
    patch = cv2.resize(big, (pw, ph), interpolation=cv2.INTER_AREA).astype(np.float32)
    alpha = cv2.resize(cover, (pw, ph), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    # Colour of a fine pixel is premultiplied by its coverage (big is black outside the disc).
    sub = (slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0))
    dst = image[cy0:cy1, cx0:cx1]
    a = alpha[sub][..., None]
    dst[:] = np.clip(patch[sub] + dst.astype(np.float32) * (1.0 - a) + 0.5, 0, 255).astype(np.uint8)


def marker_sheet(diameter_m: float = 0.02, dpi: int = 300, count: int = 10,
                 columns: int = 5) -> np.ndarray:
    """A BGR image of ``count`` markers at true size for printing at ``dpi``.

    Each marker has a thin black crop circle and an arrow beside it along its axis (stick the
    arrow pointing away from the clamp), and a number from the clamp (1 .. count).
    """
    if not (isinstance(dpi, int) and 50 <= dpi <= 2400):
        raise ValueError(f"dpi must be an integer in [50, 2400], got {dpi!r}")
    if not (math.isfinite(diameter_m) and 0.002 <= diameter_m <= 0.2):
        raise ValueError(f"marker diameter must lie in [2, 200] mm, got {diameter_m * 1e3:g} mm")
    if not (isinstance(count, int) and 1 <= count <= 100):
        raise ValueError("count must be an integer in [1, 100]")
    px_per_m = dpi / 0.0254
    r = 0.5 * diameter_m * px_per_m
    pitch = 2.0 * diameter_m * px_per_m
    rows = math.ceil(count / columns)
    margin = 0.5 * pitch
    w = int(math.ceil(2 * margin + columns * pitch))
    h = int(math.ceil(2 * margin + rows * pitch))
    sheet = np.full((h, w, 3), 255, np.uint8)
    for i in range(count):
        cx = margin + (i % columns + 0.5) * pitch
        cy = margin + (i // columns + 0.5) * pitch
        # Axis pointing down the sheet (image angle 0): hang the sheet the way the arm hangs.
        draw_marker(sheet, (cx, cy), r, 0.0, supersample=2)
        cv2.circle(sheet, (int(round(cx * _ONE)), int(round(cy * _ONE))),
                   int(round((r + 0.5) * _ONE)), (0, 0, 0), 1, cv2.LINE_AA, _SHIFT)
        tip = (int(cx + 1.45 * r), int(cy + 0.8 * r))
        cv2.arrowedLine(sheet, (int(cx + 1.45 * r), int(cy - 0.8 * r)), tip, (0, 0, 0),
                        max(1, int(r / 12)), cv2.LINE_AA, tipLength=0.3)
        cv2.putText(sheet, str(i + 1), (int(cx - 1.8 * r), int(cy - 0.6 * r)),
                    cv2.FONT_HERSHEY_SIMPLEX, max(0.3, r / 40), (0, 0, 0),
                    max(1, int(r / 20)), cv2.LINE_AA)
    return sheet
