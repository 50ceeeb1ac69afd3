"""The detections drawn on the frame, like the paper's Fig. 5: a red circle per marker and a
green line along its measured axis, with its number from the clamp and the estimate's status."""

from __future__ import annotations

import math

import cv2
import numpy as np

from core.estimation import StateEstimate

__all__ = ["draw_overlay"]

_RED = (0, 0, 255)
_GREEN = (0, 255, 0)
_WHITE = (255, 255, 255)


def draw_overlay(image: np.ndarray, estimate: StateEstimate) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) BGR uint8 with ``estimate``'s markers drawn on it."""
    out = np.array(image, dtype=np.uint8, copy=True)
    if out.ndim != 3 or out.shape[2] != 3:
        raise ValueError(f"draw_overlay needs an (H, W, 3) image, got {out.shape}")
    for m in estimate.markers:
        if not (math.isfinite(m.x_px) and math.isfinite(m.y_px)):
            continue
        r = max(m.radius_px, 4.0)
        c = (int(round(m.x_px * 16)), int(round(m.y_px * 16)))
        cv2.circle(out, c, int(round(r * 16)), _RED, 2, cv2.LINE_AA, 4)
        if math.isfinite(m.angle_rad):
            # Image angles run from +y toward +x (docs/conventions.md).
            tip = (int(round((m.x_px + r * math.sin(m.angle_rad)) * 16)),
                   int(round((m.y_px + r * math.cos(m.angle_rad)) * 16)))
            cv2.line(out, c, tip, _GREEN, 2, cv2.LINE_AA, 4)
        if m.index >= 0:
            cv2.putText(out, str(m.index + 1), (int(m.x_px + 1.2 * r), int(m.y_px)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, _WHITE, 1, cv2.LINE_AA)
    status = f"{estimate.found} markers" + ("" if estimate.valid else f": {estimate.reason}")
    cv2.putText(out, status, (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                _GREEN if estimate.valid else _RED, 2, cv2.LINE_AA)
    return out
