"""Calibration of the two cameras from chessboard images (issue 38), and its refusals.

1. Corners: cv2.findChessboardCorners, then cv2.cornerSubPix (to ~0.05 px on a sharp board).
2. Each camera's intrinsics K and lens (k1 k2 p1 p2; k3 held at 0: a webcam's lens needs no
   sixth-order term, and boards that leave the image's corners bare let it run away, tens
   in size) by cv2.calibrateCamera from every image of it in which the board was found
   (Zhang's method: each pose's homography constrains K; a handful of tilted poses fixes it).
3. The pair's relative pose (R, T: camera 1 -> camera 2) by cv2.stereoCalibrate with the
   intrinsics fixed, from the boards both cameras found in the same shot.
4. The world: one shot (``reference``) has the board at a known pose in the world (rod3d's
   frame, the clamp at the origin: a jig on the clamp holds it there); its corners are
   triangulated by the pair and the rigid motion from their world positions onto them
   (Kabsch) is camera 1's pose, camera 2's the stereo pose composed onto it, so the pair
   stays consistent with step 3.
5. Checks between the views: the triangulated corners of every shot, whose neighbours must be
   one square apart.
Refused (StereoCalibrationError, naming the reprojection error in px and the limit, or what is
missing): too few boards in a camera or in both, a calibration that does not converge (OpenCV
raises, or a non-finite result), a per-camera or stereo reprojection error above its limit
(images of one camera swapped for another shot's: no single relative pose fits), or triangulated
squares that disagree with the board's square.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.vision.stereo import triangulate
from core.vision.stereo_camera import BoardSpec, PinholeCamera

__all__ = ["StereoCalibrationError", "StereoCalibration", "find_board", "calibrate_stereo"]

_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
_CALIB = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-12)


class StereoCalibrationError(ValueError):
    """The images cannot give a calibration of the pair (why, with the figures)."""


def _rigid(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The proper rotation R and translation t minimising |R a_i + t - b_i|^2 (Kabsch)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _s, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, cb - r @ ca


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A calibrated pair in the world frame, and how well it fits.

    Attributes:
        cameras: the two cameras (intrinsics, lens, world -> camera pose).
        intrinsic_rms_px: each camera's calibrateCamera reprojection error (rms, px).
        stereo_rms_px: stereoCalibrate's reprojection error over both views (rms, px).
        shots: how many shots each camera's intrinsics used, and how many both (pairs).
        square_error_m: rms over every shot of the triangulated neighbouring corners'
            distance less the board's square, m.
    """

    cameras: tuple[PinholeCamera, PinholeCamera]
    intrinsic_rms_px: tuple[float, float]
    stereo_rms_px: float
    shots: tuple[int, int, int]
    square_error_m: float

    FORMAT = "softarm stereo calibration"
    VERSION = 1

    def to_dict(self) -> dict:
        """Plain data (lists and numbers), SI and px, as ``save`` writes it."""
        return {
            "format": self.FORMAT, "version": self.VERSION,
            "cameras": [{"camera_matrix": c.camera_matrix.tolist(),
                         "dist_coeffs": c.dist_coeffs.tolist(),
                         "rotation": c.rotation.tolist(),
                         "translation_m": c.translation_m.tolist(),
                         "width_px": c.width_px, "height_px": c.height_px}
                        for c in self.cameras],
            "intrinsic_rms_px": list(self.intrinsic_rms_px),
            "stereo_rms_px": self.stereo_rms_px,
            "shots": list(self.shots),
            "square_error_m": self.square_error_m,
        }

    @classmethod
    def from_dict(cls, raw: object, where: str = "calibration") -> StereoCalibration:
        """The calibration ``to_dict`` gave; StereoCalibrationError naming what is wrong."""
        if not isinstance(raw, dict) or raw.get("format") != cls.FORMAT:
            raise StereoCalibrationError(f"{where}: not a stereo calibration (no \"format\": "
                                         f"\"{cls.FORMAT}\")")
        if raw.get("version") != cls.VERSION:
            raise StereoCalibrationError(f"{where}: version {raw.get('version')!r}, this "
                                         f"softarm reads version {cls.VERSION}")
        cams = raw.get("cameras")
        if not isinstance(cams, list) or len(cams) != 2:
            raise StereoCalibrationError(f"{where}: \"cameras\" must list two cameras")
        keys = ("camera_matrix", "dist_coeffs", "rotation", "translation_m", "width_px",
                "height_px")
        out = []
        for i, c in enumerate(cams):
            missing = [k for k in keys if not isinstance(c, dict) or k not in c]
            if missing:
                raise StereoCalibrationError(f"{where}: camera {i + 1} lacks "
                                             f"{', '.join(missing)}")
            try:
                out.append(PinholeCamera(np.array(c["camera_matrix"], float),
                                         np.array(c["dist_coeffs"], float),
                                         np.array(c["rotation"], float),
                                         np.array(c["translation_m"], float),
                                         c["width_px"], c["height_px"]))
            except (TypeError, ValueError) as exc:
                raise StereoCalibrationError(f"{where}: camera {i + 1}: {exc}") from None
        try:
            rms = tuple(float(v) for v in raw["intrinsic_rms_px"])
            stereo_rms = float(raw["stereo_rms_px"])
            shots = tuple(int(v) for v in raw["shots"])
            sq = float(raw["square_error_m"])
        except (KeyError, TypeError, ValueError) as exc:
            raise StereoCalibrationError(f"{where}: its fit figures (intrinsic_rms_px, "
                                         f"stereo_rms_px, shots, square_error_m) are missing "
                                         f"or not numbers ({exc!r})") from None
        if len(rms) != 2 or len(shots) != 3:
            raise StereoCalibrationError(f"{where}: intrinsic_rms_px needs 2 values and shots "
                                         "3")
        return cls((out[0], out[1]), (rms[0], rms[1]), stereo_rms, (shots[0], shots[1],
                                                                      shots[2]), sq)

    def save(self, path: str | Path) -> Path:
        """Write the calibration as JSON (``load`` reads it back exactly); the path."""
        p = Path(path)
        p.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return p

    @classmethod
    def load(cls, path: str | Path) -> StereoCalibration:
        """The calibration ``save`` wrote at ``path``; StereoCalibrationError (naming the
        file and what is wrong) for a missing or unreadable file, or one that is not one."""
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as exc:
            raise StereoCalibrationError(f"cannot read the stereo calibration {p}: "
                                         f"{exc.strerror or exc}") from None
        try:
            raw = json.loads(text)
        except ValueError as exc:
            raise StereoCalibrationError(f"{p}: not a stereo calibration (not JSON: {exc})") \
                from None
        return cls.from_dict(raw, str(p))


def find_board(image: np.ndarray, board: BoardSpec) -> np.ndarray | None:
    """(columns * rows, 2) the board's inner corners in OpenCV's order, px, or None."""
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    ok, corners = cv2.findChessboardCorners(
        grey, board.pattern_size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
        + cv2.CALIB_CB_NORMALIZE_IMAGE + cv2.CALIB_CB_FAST_CHECK)
    if not ok:
        return None
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), _SUBPIX)
    return corners.reshape(-1, 2).astype(float)


def _intrinsics(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int],
                which: int, limit: float) -> tuple[float, np.ndarray, np.ndarray]:
    try:
        rms, k, d, _r, _t = cv2.calibrateCamera(
            [o.astype(np.float32) for o in obj], [i.astype(np.float32) for i in img], size,
            None, None, flags=cv2.CALIB_FIX_K3, criteria=_CALIB)
    except cv2.error as exc:
        raise StereoCalibrationError(f"camera {which}: calibration did not converge "
                                     f"({exc.err})") from exc
    d = np.ravel(d)[:5]
    if not (math.isfinite(rms) and np.all(np.isfinite(k)) and np.all(np.isfinite(d))):
        raise StereoCalibrationError(f"camera {which}: calibration did not converge "
                                     f"(reprojection error {rms} px, limit {limit:g} px)")
    if rms > limit:
        raise StereoCalibrationError(f"camera {which}: reprojection error {rms:.3f} px "
                                     f"exceeds the limit {limit:g} px")
    return float(rms), k, d


def calibrate_stereo(images: tuple[Sequence[np.ndarray], Sequence[np.ndarray]],
                     board: BoardSpec, reference_rotation: np.ndarray,
                     reference_translation_m: np.ndarray, *, reference: int = 0,
                     min_shots: int = 5, max_rms_px: float = 0.5,
                     max_stereo_rms_px: float = 1.0,
                     max_square_error: float = 0.01) -> StereoCalibration:
    """The pair from shots of ``board``: ``images[0][k]`` and ``images[1][k]`` taken at the
    same time, shot ``reference`` with the board at the world pose (``reference_rotation``
    (3, 3), board -> world, and ``reference_translation_m`` (3,)). ``max_square_error`` is
    relative to the square. Raises StereoCalibrationError (module docstring)."""
    if len(images) != 2 or len(images[0]) != len(images[1]):
        raise StereoCalibrationError("need the same number of shots from each of two cameras")
    n = len(images[0])
    if not 0 <= reference < n:
        raise StereoCalibrationError(f"reference shot {reference} is not among the {n}")
    sizes = {(im.shape[1], im.shape[0]) for im in images[0]}, \
        {(im.shape[1], im.shape[0]) for im in images[1]}
    if len(sizes[0]) != 1 or len(sizes[1]) != 1:
        raise StereoCalibrationError("each camera's shots must share one image size")
    found = [[find_board(im, board) for im in images[v]] for v in range(2)]
    counts = [sum(c is not None for c in found[v]) for v in range(2)]
    both = [k for k in range(n) if found[0][k] is not None and found[1][k] is not None]
    for v in range(2):
        if counts[v] < min_shots:
            raise StereoCalibrationError(
                f"camera {v + 1}: the board was found in {counts[v]} of {n} shots (need "
                f"{min_shots}); no reprojection error can be computed")
    if len(both) < min_shots:
        raise StereoCalibrationError(f"the board was found by both cameras in {len(both)} of "
                                     f"{n} shots (need {min_shots})")
    if reference not in both:
        raise StereoCalibrationError(f"the reference shot {reference} (the board at its "
                                     "known world pose) was not found by both cameras")
    obj = board.object_points()
    intr = []
    for v in range(2):
        shots = [c for c in found[v] if c is not None]
        intr.append(_intrinsics([obj] * len(shots), shots, next(iter(sizes[v])), v + 1,
                                max_rms_px))
    (rms1, k1, d1), (rms2, k2, d2) = intr
    o32 = [obj.astype(np.float32)] * len(both)
    p1 = [found[0][k].astype(np.float32) for k in both]
    p2 = [found[1][k].astype(np.float32) for k in both]
    try:
        out = cv2.stereoCalibrate(o32, p1, p2, k1, d1, k2, d2, next(iter(sizes[0])),
                                  flags=cv2.CALIB_FIX_INTRINSIC, criteria=_CALIB)
    except cv2.error as exc:
        raise StereoCalibrationError(f"stereo calibration did not converge ({exc.err})") \
            from exc
    rms_s, r12, t12 = float(out[0]), out[5], np.ravel(out[6])
    if not (math.isfinite(rms_s) and np.all(np.isfinite(r12)) and np.all(np.isfinite(t12))):
        raise StereoCalibrationError(f"stereo calibration did not converge (reprojection "
                                     f"error {rms_s} px, limit {max_stereo_rms_px:g} px)")
    if rms_s > max_stereo_rms_px:
        raise StereoCalibrationError(
            f"the views disagree: stereo reprojection error {rms_s:.3f} px exceeds the limit "
            f"{max_stereo_rms_px:g} px (were both cameras' shots taken together?)")
    w, h = next(iter(sizes[0]))
    w2, h2 = next(iter(sizes[1]))
    # The world: the reference shot's corners triangulated in camera 1's frame by the pair,
    # and the rigid motion that carries their known world positions onto them (Kabsch). One
    # camera's solvePnP would put its depth error (~f's error x distance: 1-2 mm at 0.7 m)
    # straight into the world; the pair's triangulation measures depth from the baseline.
    pair = (PinholeCamera(k1, d1, np.eye(3), np.zeros(3), w, h),
            PinholeCamera(k2, d2, r12, t12, w2, h2))
    seen = triangulate(*pair, found[0][reference], found[1][reference])
    world = obj @ np.asarray(reference_rotation, float).T + np.asarray(
        reference_translation_m, float)
    r1, t1 = _rigid(world, seen)
    fit = float(np.sqrt(np.mean(np.sum((world @ r1.T + t1 - seen) ** 2, axis=1))))
    if not fit <= max_square_error * board.square_m:
        raise StereoCalibrationError(
            f"the views disagree: the reference board's corners fit its known pose to "
            f"{fit * 1e3:.3f} mm rms (limit {max_square_error * board.square_m * 1e3:g} mm; "
            f"stereo reprojection error {rms_s:.3f} px)")
    cam1 = PinholeCamera(k1, d1, r1, t1, w, h)
    cam2 = PinholeCamera(k2, d2, r12 @ r1, r12 @ t1 + t12, w2, h2)
    sq = []
    for k in both:
        pts = triangulate(cam1, cam2, found[0][k], found[1][k]).reshape(board.rows,
                                                                         board.columns, 3)
        sq.append(np.linalg.norm(np.diff(pts, axis=1), axis=-1).ravel())
        sq.append(np.linalg.norm(np.diff(pts, axis=0), axis=-1).ravel())
    sq_err = float(np.sqrt(np.mean((np.concatenate(sq) - board.square_m) ** 2)))
    if not sq_err <= max_square_error * board.square_m:
        raise StereoCalibrationError(
            f"the views disagree: triangulated squares are off the board's "
            f"{board.square_m * 1e3:g} mm by {sq_err * 1e3:.3f} mm rms (limit "
            f"{max_square_error * board.square_m * 1e3:g} mm; stereo reprojection error "
            f"{rms_s:.3f} px)")
    return StereoCalibration((cam1, cam2), (rms1, rms2), rms_s,
                             (counts[0], counts[1], len(both)), sq_err)
