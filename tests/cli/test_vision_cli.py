"""`softarm vision estimate|calibrate` and `softarm markers sheet` (app/cli/vision.py).

The group is driven through its own parser so that these tests do not depend on the other
groups' modules."""

from __future__ import annotations

import argparse
import json
import math

import cv2
import numpy as np
import pytest

from app.cli import vision as cli_vision
from core.params import DEFAULT_RIG_PATH, load_rig
from core.vision.calibrate import pixel_map_from_camera
from core.vision.render import Renderer
from tests.helpers.vision_helpers import rig_with, shape


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="softarm")
    sub = parser.add_subparsers(dest="command")
    cli_vision.register(sub)
    args = parser.parse_args(argv)
    return int(args.handler(args) or 0)


def test_estimate_prints_one_json_object_per_frame(tmp_path, capsys):
    rig = rig_with()
    img, truth = Renderer(rig).render(shape(rig, 1.2))
    path = tmp_path / "arm.png"
    cv2.imwrite(str(path), img)
    assert run(["vision", "estimate", str(path), "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    rec = json.loads(lines[0])
    assert rec["frame"] == 0 and rec["found"] == 10 and rec["valid"] is True
    assert set(rec["markers"][0]) == {"x_px", "y_px", "angle_rad"}
    np.testing.assert_allclose(rec["theta_markers_rad"], truth.theta_markers_rad, atol=0.05)


def test_estimate_of_an_empty_image_says_why(tmp_path, capsys):
    path = tmp_path / "empty.png"
    cv2.imwrite(str(path), np.full((720, 1280, 3), 200, np.uint8))
    assert run(["vision", "estimate", str(path), "--json"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["valid"] is False and rec["theta_markers_rad"] is None
    assert rec["reason"] == "too few markers: 0 of 10"


def test_estimate_on_an_uncalibrated_camera_says_how_to_calibrate(tmp_path, capsys):
    """Markers in view but the arm elsewhere than the rig file's clamp (a camera moved or never
    calibrated): the reason stays, and one line says to calibrate and how."""
    rig = rig_with()
    img, _truth = Renderer(rig).render(shape(rig, 0.3))
    path = tmp_path / "moved.png"
    cv2.imwrite(str(path), np.roll(img, (-150, 250), axis=(0, 1)))
    assert run(["vision", "estimate", str(path), "--json"]) == 0
    out, err = capsys.readouterr()
    rec = json.loads(out)
    assert rec["valid"] is False and rec["reason"].startswith("too few markers")
    assert "markers detected but" in err and "not calibrated" in err
    assert f"softarm vision calibrate --rig {DEFAULT_RIG_PATH} --image {path}" in err


def test_estimate_refuses_missing_and_unreadable_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        run(["vision", "estimate", str(tmp_path / "none.png")])
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(ValueError):
        run(["vision", "estimate", str(bad)])
    bad_video = tmp_path / "bad.avi"
    bad_video.write_bytes(b"not a video")
    with pytest.raises(ValueError):
        run(["vision", "estimate", str(bad_video)])


def test_calibrate_writes_a_rig_that_loads(tmp_path):
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text('[camera]\nroll_deg = 8.0\nlook_at_y_m = 0.02\n')
    rig = load_rig(rig_file)
    img, _ = Renderer(rig).render(np.zeros(rig.grid.n_nodes))
    image = tmp_path / "hanging.png"
    cv2.imwrite(str(image), img)
    out = tmp_path / "calibrated.toml"
    assert run(["vision", "calibrate", "--rig", str(rig_file), "--image", str(image),
                "--out", str(out)]) == 0
    cal = load_rig(out).camera
    exact = pixel_map_from_camera(rig.camera)
    assert cal.calib_gravity_angle_rad == pytest.approx(math.radians(8.0), abs=math.radians(0.3))
    assert cal.calib_scale_m_per_px == pytest.approx(exact.scale_m_per_px, rel=3e-3)
    np.testing.assert_allclose(cal.calib_clamp_px, exact.clamp_px, atol=1.5)
    assert cal.roll_rad == pytest.approx(math.radians(8.0))


def test_calibrate_refuses_an_image_without_markers(tmp_path):
    image = tmp_path / "empty.png"
    cv2.imwrite(str(image), np.full((720, 1280, 3), 200, np.uint8))
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text("")
    with pytest.raises(ValueError, match="needs all 10 markers"):
        run(["vision", "calibrate", "--rig", str(rig_file), "--image", str(image)])


def test_marker_sheet_png_is_true_size(tmp_path):
    out = tmp_path / "markers.png"
    assert run(["markers", "sheet", "--diameter-mm", "20", "--dpi", "200", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, (0, 90, 40), (180, 255, 255))
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask)
    widths = stats[1:, cv2.CC_STAT_WIDTH]
    assert n - 1 == 10
    np.testing.assert_allclose(widths, 20 / 25.4 * 200, atol=2)


def test_marker_sheet_pdf_and_bad_suffix(tmp_path):
    out = tmp_path / "markers.pdf"
    assert run(["markers", "sheet", "--out", str(out), "--dpi", "100"]) == 0
    assert out.read_bytes().startswith(b"%PDF")
    with pytest.raises(ValueError):
        run(["markers", "sheet", "--out", str(tmp_path / "m.svg")])
