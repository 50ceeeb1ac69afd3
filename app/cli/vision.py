"""`softarm vision ...` and `softarm markers ...` subcommands (issue 4).

vision estimate PATH [--rig FILE] [--json]   one JSON object per frame of an image or video
vision calibrate --rig FILE --image PATH [--out FILE]
                                             pixel -> rod-frame map from the straight hanging arm
markers sheet --diameter-mm 20 --out FILE [--dpi N]
                                             the ten markers at true size (PDF or PNG)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

import cv2

from core.devices.base import CameraFault, Frame
from core.devices.camera import VideoFileCamera
from core.params import DEFAULT_RIG_PATH, load_rig
from core.vision.estimator import MarkerEstimator, calibrate_from_image
from core.vision.markers import marker_sheet

_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp"}


def register(sub: argparse._SubParsersAction) -> None:
    """Add this group's subcommands."""
    vision = sub.add_parser("vision", help="marker detection and camera calibration")
    vsub = vision.add_subparsers(dest="vision_command", metavar="SUBCOMMAND")
    est = vsub.add_parser("estimate", help="estimate theta at the markers of an image or video")
    est.add_argument("path", help="an image (png, jpg, ...) or a video file")
    est.add_argument("--rig", default=str(DEFAULT_RIG_PATH), help="rig TOML file")
    est.add_argument("--json", action="store_true",
                     help="one JSON object per frame (the default output is a short table)")
    est.set_defaults(handler=cmd_estimate)
    cal = vsub.add_parser("calibrate",
                          help="clamp pixel, gravity direction and scale from the hanging arm")
    cal.add_argument("--rig", required=True, help="rig TOML file to start from")
    cal.add_argument("--image", required=True, help="image of the straight, unpressurised arm")
    cal.add_argument("--out", help="rig file to write (default: print the [camera] values)")
    cal.set_defaults(handler=cmd_calibrate)
    vision.set_defaults(handler=lambda a: _help(vision))

    markers = sub.add_parser("markers", help="the four-quadrant markers")
    msub = markers.add_subparsers(dest="markers_command", metavar="SUBCOMMAND")
    sheet = msub.add_parser("sheet", help="print the ten markers at true size")
    sheet.add_argument("--diameter-mm", type=float, default=20.0)
    sheet.add_argument("--out", required=True, help="markers.pdf or markers.png")
    sheet.add_argument("--dpi", type=int, default=300, help="resolution of the sheet (PNG: "
                       "print at this DPI for true size)")
    sheet.add_argument("--count", type=int, default=10)
    sheet.set_defaults(handler=cmd_sheet)
    markers.set_defaults(handler=lambda a: _help(markers))


def _help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _frames(path: Path, fps: float):
    """Frames of an image or a video file."""
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if path.suffix.lower() in _IMAGE_SUFFIXES:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"cannot read image {path}")
        yield Frame(img, 0.0, 0)
        return
    try:
        cam = VideoFileCamera(path, fps)
    except CameraFault as exc:
        raise ValueError(str(exc)) from exc
    try:
        first = cam.grab()
        if first is None:
            raise ValueError(f"cannot read video {path} (no frames)")
        yield first
        while (f := cam.grab()) is not None:
            yield f
    finally:
        cam.close()


def _num(v: float) -> float | None:
    return round(float(v), 6) if math.isfinite(v) else None


def _calibration_hint(est: MarkerEstimator, image, identified: int, rig_arg: str,
                      path: Path) -> str | None:
    """When markers are seen but too few are identified, the likely cause is a camera that is
    not calibrated for this rig (the clamp is not where the rig file puts it): say so."""
    try:
        detected = len(est.detect(image))
    except ValueError:
        return None
    if detected < est.vision.min_markers or identified >= est.vision.min_markers:
        return None
    clamp = est.pixel_map.clamp_px
    return (f"{detected} markers detected but {identified} identified from the clamp: the "
            f"camera is not calibrated for this rig (the rig file puts the clamp at "
            f"({clamp[0]:.0f}, {clamp[1]:.0f}) px). Calibrate it from an image of the arm "
            f"hanging at rest: softarm vision calibrate --rig {rig_arg} --image {path} "
            f"--out {rig_arg}")


def cmd_estimate(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    est = MarkerEstimator(rig)
    path = Path(args.path)
    hinted = False
    for frame in _frames(path, rig.camera.fps):
        e = est.estimate(frame)
        if not e.valid and not hinted and (e.reason or "").startswith("too few markers"):
            hint = _calibration_hint(est, frame.image, e.found, args.rig, path)
            if hint is not None:
                hinted = True
                print(f"softarm vision estimate: {hint}", file=sys.stderr)
        rec = {
            "frame": frame.index,
            "found": e.found,
            "valid": e.valid,
            "markers": [{"x_px": _num(m.x_px), "y_px": _num(m.y_px),
                         "angle_rad": _num(m.angle_rad)} for m in e.markers],
            "theta_markers_rad": (None if e.theta_markers_rad is None
                                  else [_num(v) for v in e.theta_markers_rad]),
        }
        if not e.valid:
            rec["reason"] = e.reason
        if args.json:
            print(json.dumps(rec), flush=True)
        else:
            th = ("-" if e.theta_markers_rad is None
                  else " ".join(f"{math.degrees(v):6.1f}" for v in e.theta_markers_rad))
            print(f"frame {frame.index:5d}  found {e.found:2d}  "
                  f"{'valid' if e.valid else e.reason}  theta_deg {th}", flush=True)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import tomli_w  # only this command writes TOML

    rig_path = Path(args.rig)
    rig = load_rig(rig_path)
    img_path = Path(args.image)
    if not img_path.is_file():
        raise FileNotFoundError(f"no such image: {img_path}")
    img = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {img_path}")
    pmap, rms = calibrate_from_image(rig, img)
    values = {
        "calib_clamp_px": [round(pmap.clamp_px[0], 3), round(pmap.clamp_px[1], 3)],
        "calib_gravity_angle_rad": round(pmap.gravity_angle_rad, 6),
        "calib_scale_m_per_px": float(f"{pmap.scale_m_per_px:.6g}"),
    }
    print(f"clamp at ({values['calib_clamp_px'][0]}, {values['calib_clamp_px'][1]}) px, gravity "
          f"at {math.degrees(pmap.gravity_angle_rad):.2f} deg, "
          f"{pmap.scale_m_per_px * 1e3:.5f} mm/px, fit residual {rms:.2f} px", file=sys.stderr)
    if args.out is None:
        print(tomli_w.dumps({"camera": values}), end="")
        return 0
    raw = tomllib.loads(rig_path.read_text())
    camera = raw.setdefault("camera", {})
    camera.pop("calib_gravity_angle_deg", None)
    camera.update(values)
    out = Path(args.out)
    text = tomli_w.dumps(raw)
    load_rig_text_check(text)
    out.write_text(text)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def load_rig_text_check(text: str) -> None:
    """Refuse to write a rig file that would not load."""
    from core.params import rig_from_dict

    rig_from_dict(tomllib.loads(text))


def cmd_sheet(args: argparse.Namespace) -> int:
    out = Path(args.out)
    suffix = out.suffix.lower()
    if suffix not in (".pdf", ".png"):
        raise ValueError(f"--out must end in .pdf or .png, got {out.name!r}")
    sheet = marker_sheet(args.diameter_mm * 1e-3, args.dpi, args.count)
    if suffix == ".png":
        ok = cv2.imwrite(str(out), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 6])
        if not ok:
            raise ValueError(f"cannot write {out}")
        # PNG carries the DPI only in a pHYs chunk that cv2 does not write: say it.
        print(f"wrote {out}: print at {args.dpi} dpi for {args.diameter_mm:g} mm markers",
              file=sys.stderr)
        return 0
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = sheet.shape[:2]
    fig = plt.figure(figsize=(w / args.dpi, h / args.dpi), dpi=args.dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(sheet[..., ::-1], interpolation="nearest")
    ax.set_axis_off()
    fig.savefig(out, dpi=args.dpi)
    plt.close(fig)
    print(f"wrote {out}: {args.count} markers of {args.diameter_mm:g} mm at true size",
          file=sys.stderr)
    return 0
