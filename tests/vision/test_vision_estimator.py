"""Rendered frames -> markers -> theta: known renders, occlusion, lost markers, calibration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.devices.base import Frame
from core.vision.calibrate import calibrate_hanging, pixel_map_from_camera
from core.vision.estimator import MarkerEstimator, calibrate_from_image
from core.vision.overlay import draw_overlay
from core.vision.render import Renderer
from tests.helpers.vision_helpers import angle_error, rig_with, shape

DEG = math.pi / 180


def _estimate(rig, theta, est=None, index=0):
    img, truth = Renderer(rig).render(theta)
    est = est or MarkerEstimator(rig)
    return est.estimate(Frame(img, 0.5 * index, index)), truth, est


@pytest.mark.parametrize("method", ["contour", "hough"])
@pytest.mark.parametrize("tip", [0.0, 1.2, -2.0, 2.8])
def test_known_renders_give_known_angles(method, tip):
    rig = rig_with(vision={"method": method})
    theta = shape(rig, tip, wiggle=0.1)
    e, truth, _ = _estimate(rig, theta)
    assert e.valid and e.found == 10, e.reason
    centres = np.array([[m.x_px, m.y_px] for m in e.markers])
    tol_px = 0.5 if method == "contour" else 1.5
    np.testing.assert_allclose(centres, truth.centres_px, atol=tol_px)
    assert [m.index for m in e.markers] == list(range(10))
    angles = np.array([m.angle_rad for m in e.markers])
    assert angle_error(angles, truth.angles_rad).max() < 2.5 * DEG
    assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 2.5 * DEG
    assert e.theta_grid_rad.shape == (rig.grid.n_nodes,)


def test_tracking_gives_the_same_answer_as_the_full_search():
    rig = rig_with()
    r = Renderer(rig)
    est = MarkerEstimator(rig)
    thetas = [shape(rig, 1.0 + 0.02 * k) for k in range(4)]
    paths, errs = [], []
    for k, th in enumerate(thetas):
        img, truth = r.render(th)
        e = est.estimate(Frame(img, k / 30, k))
        paths.append(est.last_path)
        errs.append(angle_error(e.theta_markers_rad, truth.theta_markers_rad).max())
    assert paths == ["coarse", "tracked", "tracked", "tracked"]
    assert max(errs) < 2.5 * DEG


def _summary(e):
    """An estimate as numbers: its markers' (index, x, y, angle, radius) and theta."""
    return (np.array([[m.index, m.x_px, m.y_px, m.angle_rad, m.radius_px] for m in e.markers]),
            e.theta_grid_rad)


@pytest.mark.parametrize("noise", [{}, {"pixel_noise": 6.0, "twist_rad": 0.4, "blur_px": 1.0}])
def test_the_three_searches_give_the_same_estimate(noise):
    """Windows around the track, the shrunk-frame search refined in windows, and the full-size
    search find the same blobs, so the same centres, angles and theta (to rounding)."""
    rig = rig_with(camera=noise)
    r = Renderer(rig)
    first, _ = r.render(shape(rig, 0.9, wiggle=0.05))
    img, truth = r.render(shape(rig, 1.0, wiggle=0.05))
    tracked = MarkerEstimator(rig)
    tracked.estimate(Frame(first, 0.0, 0))
    e_tracked = tracked.estimate(Frame(img, 1 / 30, 1))
    coarse = MarkerEstimator(rig)
    e_coarse = coarse.estimate(Frame(img, 1 / 30, 1))
    full = MarkerEstimator(rig, coarse_search=False)
    e_full = full.estimate(Frame(img, 1 / 30, 1))
    assert (tracked.last_path, coarse.last_path, full.last_path) == ("tracked", "coarse", "full")
    assert e_full.valid and e_full.found == 10
    ref_markers, ref_theta = _summary(e_full)
    for e in (e_tracked, e_coarse):
        markers, theta = _summary(e)
        np.testing.assert_allclose(markers, ref_markers, rtol=0, atol=1e-9)
        np.testing.assert_allclose(theta, ref_theta, rtol=0, atol=1e-9)
    assert angle_error(e_full.theta_markers_rad, truth.theta_markers_rad).max() < 2.5 * DEG


def test_a_marker_leaving_its_window_falls_back_to_the_full_size_search():
    """A marker not in its window (here hidden: the same arm with marker 4 occluded) ends the
    track; the shrunk-frame search then misses it too, so the full-size search decides, and
    the answer is the full-size search's of that frame."""
    rig = rig_with(vision={"min_markers": 9})
    hidden = rig_with(camera={"occluded_markers": (4,)}, vision={"min_markers": 9})
    theta = shape(rig, 1.2)
    est = MarkerEstimator(rig)
    est.estimate(Frame(Renderer(rig).render(theta)[0], 0.0, 0))
    assert est.last_path == "coarse"
    img, truth = Renderer(hidden).render(theta)
    e = est.estimate(Frame(img, 1 / 30, 1))
    assert est.last_path == "full"
    ref = MarkerEstimator(rig, coarse_search=False).estimate(Frame(img, 1 / 30, 1))
    assert e.valid and e.found == 9 and [m.index for m in e.markers] == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    for a, b in zip(_summary(e), _summary(ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 3 * DEG
    # Back in view: the next frame is found whole again (shrunk-frame search), then tracked.
    est.estimate(Frame(Renderer(rig).render(theta)[0], 2 / 30, 2))
    assert est.last_path == "coarse"
    est.estimate(Frame(Renderer(rig).render(theta)[0], 3 / 30, 3))
    assert est.last_path == "tracked"


def test_a_jump_falls_back_to_the_full_search():
    rig = rig_with()
    r = Renderer(rig)
    est = MarkerEstimator(rig)
    est.estimate(Frame(r.render(shape(rig, -1.5))[0], 0.0, 0))
    img, truth = r.render(shape(rig, 1.5))
    e = est.estimate(Frame(img, 0.1, 1))
    assert est.last_path == "coarse"
    assert e.valid
    assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 2.5 * DEG


def test_one_occluded_marker_is_invalid_by_default_and_interpolated_when_allowed():
    theta = None
    for min_markers, valid in ((10, False), (9, True)):
        rig = rig_with(camera={"occluded_markers": (4,)}, vision={"min_markers": min_markers})
        theta = shape(rig, 1.5) if theta is None else theta
        e, truth, _ = _estimate(rig, theta)
        assert e.found == 9
        assert e.valid is valid
        if not valid:
            assert e.reason == "too few markers: 9 of 10"
            assert e.theta_markers_rad is None and e.theta_grid_rad is None
        else:
            assert [m.index for m in e.markers] == [0, 1, 2, 3, 5, 6, 7, 8, 9]
            assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 3 * DEG


def test_three_occluded_markers_keep_identities():
    rig = rig_with(camera={"occluded_markers": (0, 5, 6)}, vision={"min_markers": 7})
    e, truth, _ = _estimate(rig, shape(rig, -1.8))
    assert e.valid and e.found == 7
    assert [m.index for m in e.markers] == [1, 2, 3, 4, 7, 8, 9]
    assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 4 * DEG


def test_all_markers_gone_is_invalid_with_reason():
    rig = rig_with(camera={"occluded_markers": tuple(range(10))})
    e, _, est = _estimate(rig, shape(rig, 1.0))
    assert not e.valid and e.found == 0 and e.theta_markers_rad is None
    assert e.reason == "too few markers: 0 of 10"
    blank = np.full((720, 1280, 3), 200, np.uint8)
    assert not est.estimate(Frame(blank, 1.0, 1)).valid


@pytest.mark.parametrize("image", [
    None,
    np.zeros((720, 1280), np.uint8),
    np.zeros((720, 1280, 3), np.float32),
    np.zeros((720, 1280, 4), np.uint8),
    np.zeros((4, 4, 3), np.uint8),
    "not an image",
])
def test_bad_frames_are_invalid_not_a_crash(image):
    est = MarkerEstimator(rig_with())
    e = est.estimate(Frame(image, 2.0, 0))
    assert not e.valid and e.reason.startswith("bad frame") and e.timestamp_s == 2.0


def test_twist_and_noise_and_lighting_still_estimate():
    rig = rig_with(camera={"twist_rad": 0.5, "pixel_noise": 6.0, "blur_px": 1.0,
                           "lighting_gradient": 0.35})
    e, truth, _ = _estimate(rig, shape(rig, 2.0))
    assert e.valid, e.reason
    assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 4 * DEG


def test_rotated_camera_after_calibration():
    rig = rig_with(camera={"roll_rad": 12 * DEG, "look_at_y_m": 0.03, "look_at_z_m": 0.15})
    r = Renderer(rig)
    hanging, _ = r.render(np.zeros(rig.grid.n_nodes))
    pmap, rms = calibrate_from_image(rig, hanging)
    exact = pixel_map_from_camera(rig.camera)
    assert rms < 1.0
    assert pmap.gravity_angle_rad == pytest.approx(exact.gravity_angle_rad, abs=0.3 * DEG)
    assert pmap.scale_m_per_px == pytest.approx(exact.scale_m_per_px, rel=3e-3)
    np.testing.assert_allclose(pmap.clamp_px, exact.clamp_px, atol=1.5)
    # A camera-model-free estimator from the calibration alone.
    est = MarkerEstimator(rig, pmap)
    img, truth = r.render(shape(rig, 1.6))
    e = est.estimate(Frame(img, 0.0, 0))
    assert e.valid
    assert angle_error(e.theta_markers_rad, truth.theta_markers_rad).max() < 2.5 * DEG


def test_calibration_needs_every_marker():
    rig = rig_with()
    grid_m = len(rig.grid.marker_s_m)
    with pytest.raises(ValueError):
        calibrate_hanging(rig, np.zeros((grid_m - 1, 2)), np.zeros(grid_m - 1))


def test_pixel_map_round_trip():
    pm = pixel_map_from_camera(rig_with(camera={"roll_rad": 0.4}).camera)
    pts = np.random.default_rng(1).normal(0, 0.1, (20, 2))
    np.testing.assert_allclose(pm.to_rod(pm.to_image(pts)), pts, atol=1e-12)
    th = np.linspace(-3, 3, 7)
    np.testing.assert_allclose(pm.theta_from_image_angle(pm.image_angle_from_theta(th)), th)


def test_overlay_draws_on_a_copy():
    rig = rig_with()
    img, _ = Renderer(rig).render(shape(rig, 1.0))
    e = MarkerEstimator(rig).estimate(Frame(img, 0.0, 0))
    out = draw_overlay(img, e)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.count_nonzero(np.any(out != img, axis=2)) > 500
    # Red circle pixels at the first marker's rim.
    m = e.markers[0]
    x, y = int(round(m.x_px + m.radius_px)), int(round(m.y_px))
    assert tuple(out[y, x]) != tuple(img[y, x])
