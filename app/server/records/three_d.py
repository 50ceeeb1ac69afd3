"""A 3D rig's records (issue 38): what a 3D estimate and a 3D target add to a trial's record,
written and read in one place.

A 3D estimate (core.estimation.StateEstimate with ``rotations_markers``) adds to its sample
(migration 0009), each a JSON text column, null for a planar sample and for rows written before
0009:

- ``samples.rotvec_markers_json``: m ``[x, y, z]`` rotation vectors (rad), ``core.rod3d.so3_log``
  of each marker's frame (world frame of core/rod3d.py: z down, the clamp at the origin);
  ``core.rod3d.so3_exp`` turns them back into the frames (``frames_of``). 8 decimals: a frame
  comes back within 1e-7.
- ``samples.points_markers_json``: m ``[x, y, z]`` triangulated marker centres (m, 6 decimals:
  a micrometre).
- ``samples.confidence_json``: m confidences in [0, 1] (4 decimals).

A non-finite number is stored as null (a whole marker's vector as null when it has none). A
3D sample's ``theta_markers_json`` still holds the markers' bend angles, as the estimate does.
``trials.dimension`` is 3 once a trial has a 3D sample (the recorder sets it), null for a
planar trial.

A 3D target's record (``trials.target_json``, ``target_record``) is the planar record (its
``source``, ``theta_markers_rad``: the bend angles, 6 decimals, ...) plus ``"dimension": 3``,
``rotvec_markers_rad`` (m rotation vectors, rad), ``rotvec_grid_rad`` (n, when the target has
its grid frames) and ``tip_m`` ([x, y, z], m). A planar target's record is unchanged.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from core.rod3d import so3_exp, so3_log

__all__ = [
    "ROTVEC_DECIMALS",
    "rotvecs_of_frames",
    "rotvec_json",
    "points_json",
    "confidence_json",
    "estimate_columns",
    "target_record",
    "target_json",
    "frames_of",
    "sample_fields",
    "is_three_d",
    "n_markers_3d",
    "target_rotvecs",
]

ROTVEC_DECIMALS = 8
POINT_DECIMALS = 6
CONFIDENCE_DECIMALS = 4


def _num(v: Any, nd: int) -> float | None:
    f = float(v)
    return round(f, nd) if math.isfinite(f) else None


def _rows(a: np.ndarray, nd: int) -> list[list[float | None] | None]:
    """(m, 3) as m lists (a row with no finite entry: null)."""
    out: list[list[float | None] | None] = []
    for row in np.asarray(a, dtype=float).reshape(-1, 3):
        cells = [_num(v, nd) for v in row]
        out.append(None if all(c is None for c in cells) else cells)
    return out


def _dumps(value: Any) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False)


def _log(r: np.ndarray) -> np.ndarray:
    """``so3_log``, with the axis of a turn near pi taken from the symmetric part: so3_log
    takes it from the skew part, sin(angle) times the axis, which vanishes there (an arm bent
    back up past ~170 degrees from hanging). (k, 3, 3) -> (k, 3)."""
    w = so3_log(r)
    c = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    for i in np.flatnonzero(c < -0.9):
        v = np.array([r[i, 2, 1] - r[i, 1, 2], r[i, 0, 2] - r[i, 2, 0],
                      r[i, 1, 0] - r[i, 0, 1]]) / 2.0
        angle = float(np.arctan2(np.linalg.norm(v), c[i]))
        aat = (0.5 * (r[i] + r[i].T) - c[i] * np.eye(3)) / (1.0 - c[i])
        j = int(np.argmax(np.diag(aat)))
        axis = aat[:, j] / np.sqrt(max(aat[j, j], 1e-300))
        axis /= np.linalg.norm(axis)
        if axis @ v < 0.0:
            axis = -axis
        w[i] = angle * axis
    return w


def rotvecs_of_frames(rotations: np.ndarray) -> np.ndarray:
    """(m, 3, 3) frames -> (m, 3) rotation vectors (rad), ``core.rod3d.so3_log``'s (a turn
    near pi's axis from the frame's symmetric part); a frame with a non-finite entry gives a
    NaN vector."""
    r = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    ok = np.all(np.isfinite(r), axis=(-2, -1))
    out = np.full((r.shape[0], 3), np.nan)
    if ok.any():
        out[ok] = _log(r[ok])
    return out


def rotvec_json(rotations: np.ndarray) -> str:
    """Frames (m, 3, 3) as the ``rotvec_markers_json`` text."""
    return _dumps(_rows(rotvecs_of_frames(rotations), ROTVEC_DECIMALS))


def points_json(points: np.ndarray) -> str:
    """Points (m, 3), m, as the ``points_markers_json`` text."""
    return _dumps(_rows(points, POINT_DECIMALS))


def confidence_json(confidence: Iterable[float]) -> str:
    """Confidences (m,) as the ``confidence_json`` text."""
    return _dumps([_num(v, CONFIDENCE_DECIMALS) for v in np.asarray(confidence, float).ravel()])


def estimate_columns(estimate: Any) -> dict[str, str | None]:
    """The 0009 columns of a sample from its estimate: all null unless it is a valid 3D
    estimate (``estimate.three_d``)."""
    out: dict[str, str | None] = {"rotvec_markers_json": None, "points_markers_json": None,
                                  "confidence_json": None}
    if estimate is None or not getattr(estimate, "valid", False) \
            or not getattr(estimate, "three_d", False):
        return out
    out["rotvec_markers_json"] = rotvec_json(estimate.rotations_markers)
    if getattr(estimate, "points_m", None) is not None:
        out["points_markers_json"] = points_json(estimate.points_m)
    if getattr(estimate, "confidence", None) is not None:
        out["confidence_json"] = confidence_json(estimate.confidence)
    return out


def target_record(target: Any, record: dict[str, Any] | None = None) -> dict[str, Any]:
    """A Target's record (what ``trials.target_json`` holds): ``record`` (its source and what
    it was made from; ``{"source": target.source}`` when None) with ``theta_markers_rad`` (6
    decimals, as lab.resolve_target writes it), and for a 3D target ``dimension`` 3,
    ``rotvec_markers_rad``, ``rotvec_grid_rad`` (when it has grid frames) and ``tip_m``. A
    planar target's record is exactly the planar form."""
    out = dict(record) if record is not None else {"source": target.source}
    out["theta_markers_rad"] = [round(float(v), 6) for v in target.theta_markers_rad]
    if not getattr(target, "three_d", False):
        return out
    out["dimension"] = 3
    out["rotvec_markers_rad"] = _rows(rotvecs_of_frames(target.rotations_markers),
                                      ROTVEC_DECIMALS)
    if getattr(target, "rotations_grid", None) is not None:
        out["rotvec_grid_rad"] = _rows(rotvecs_of_frames(target.rotations_grid),
                                       ROTVEC_DECIMALS)
    tip = getattr(target, "tip_m", None)
    out["tip_m"] = None if tip is None else [_num(v, POINT_DECIMALS) for v in tip]
    return out


def target_json(target: Any, record: dict[str, Any] | None = None) -> str:
    """``target_record`` as the ``trials.target_json`` text."""
    return _dumps(target_record(target, record))


def frames_of(rotvecs: Sequence[Sequence[float | None] | None] | str | None) -> np.ndarray | None:
    """Stored rotation vectors (the JSON text or its list) back as frames (m, 3, 3) via
    ``so3_exp``; a marker stored as null (or with a null entry) comes back as NaN."""
    if rotvecs is None:
        return None
    if isinstance(rotvecs, str):
        rotvecs = json.loads(rotvecs)
    w = np.array([[np.nan] * 3 if v is None else [np.nan if c is None else float(c) for c in v]
                  for v in rotvecs], dtype=float).reshape(-1, 3)
    out = so3_exp(np.nan_to_num(w))
    out[~np.all(np.isfinite(w), axis=1)] = np.nan
    return out


def _loads(text: str | None) -> Any:
    return json.loads(text) if text else None


def sample_fields(s: Any) -> dict[str, Any]:
    """A sample row's 3D fields as the API shows them (``rotvec_markers_rad``,
    ``points_markers_m``, ``confidence``), or {} for a planar sample (its answer unchanged)."""
    rot = getattr(s, "rotvec_markers_json", None)
    pts = getattr(s, "points_markers_json", None)
    conf = getattr(s, "confidence_json", None)
    if not (rot or pts or conf):
        return {}
    return {"rotvec_markers_rad": _loads(rot), "points_markers_m": _loads(pts),
            "confidence": _loads(conf)}


def is_three_d(samples: Iterable[Any], target: dict[str, Any] | None = None) -> bool:
    """A 3D trial's record: a 3D target, or some sample with 3D data."""
    if target and (target.get("dimension") == 3 or target.get("rotvec_markers_rad")):
        return True
    return any(getattr(s, "rotvec_markers_json", None) or getattr(s, "points_markers_json", None)
               for s in samples)


def n_markers_3d(samples: Iterable[Any]) -> int:
    """The most markers any sample's 3D columns list."""
    n = 0
    for s in samples:
        for name in ("rotvec_markers_json", "points_markers_json", "confidence_json"):
            text = getattr(s, name, None)
            if text:
                n = max(n, len(json.loads(text)))
    return n


def target_rotvecs(target: dict[str, Any] | None) -> list | None:
    """A 3D target record's marker rotation vectors (None for a planar one)."""
    return (target or {}).get("rotvec_markers_rad") or None
