"""Two cameras (issue 38): the camera model, triangulation against known 3D points, the pair's
calibration from rendered boards and its refusals, and the estimate of a rendered 3D static
shape within the issue's aims (tip <= 2 mm, each marker's tangent <= 1.5 deg)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from core.params import load_rig
from core.rod3d import Statics3D, ring_rig
from core.vision.render3d import ViewRenderer, board_poses, marker_poses, sim_camera_pair
from core.vision.stereo import StereoEstimator, reprojection_errors, triangulate
from core.vision.stereo_calibrate import StereoCalibrationError, calibrate_stereo
from core.vision.stereo_camera import BoardSpec, PinholeCamera


@pytest.fixture(scope="module")
def rig():
    return load_rig()


@pytest.fixture(scope="module")
def cams(rig):
    return sim_camera_pair(rig)


@pytest.fixture(scope="module")
def session(rig, cams):
    """A calibration session of the sim pair: 20 shots of the board, in both views, pose 0
    the reference."""
    board = BoardSpec()
    poses = board_poses(board, 20, seed=0, cameras=cams)
    shots = tuple([ViewRenderer.for_rig(c, rig, seed=v).render_board(board, r, t)
                   for r, t in poses] for v, c in enumerate(cams))
    return board, poses, shots


@pytest.fixture(scope="module")
def calibration(session):
    board, poses, shots = session
    return calibrate_stereo(shots, board, *poses[0])


def _points(rng, k):
    """k points in the arm's working volume, world m."""
    return np.column_stack([rng.uniform(-0.15, 0.15, k), rng.uniform(-0.2, 0.2, k),
                            rng.uniform(-0.05, 0.35, k)])


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


def test_projection_is_opencvs_and_undistortion_inverts_it(cams):
    rng = np.random.default_rng(1)
    p = _points(rng, 200)
    for cam in cams:
        ref = cv2.projectPoints(p, cam.rvec(), cam.translation_m, cam.camera_matrix,
                                cam.dist_coeffs)[0].reshape(-1, 2)
        assert np.max(np.abs(cam.project(p) - ref)) < 1e-8
        pc = cam.to_camera(p)
        assert np.max(np.abs(cam.normalised(cam.project(p)) - pc[:, :2] / pc[:, 2:])) < 1e-13


def test_camera_is_validated(cams):
    c = cams[0]
    with pytest.raises(ValueError, match="rotation"):
        PinholeCamera(c.camera_matrix, c.dist_coeffs, 2 * c.rotation, c.translation_m, 1280, 720)
    with pytest.raises(ValueError, match="camera_matrix"):
        PinholeCamera(-c.camera_matrix, c.dist_coeffs, c.rotation, c.translation_m, 1280, 720)
    with pytest.raises(ValueError, match="dist_coeffs"):
        PinholeCamera(c.camera_matrix, [0.1], c.rotation, c.translation_m, 1280, 720)
    assert np.isnan(c.project(c.centre_m[None] - 0.1 * c.rotation[2][None])).all()  # behind


def test_triangulation_of_exact_projections_recovers_the_points(cams):
    rng = np.random.default_rng(2)
    p = _points(rng, 300)
    px = tuple(c.project(p) for c in cams)
    got = triangulate(*cams, *px)
    assert np.max(np.linalg.norm(got - p, axis=1)) < 1e-9
    assert np.max(reprojection_errors(cams, got, px)) < 1e-6


def test_triangulation_error_is_bounded_by_the_pixel_noise(cams):
    rng = np.random.default_rng(3)
    p = _points(rng, 2000)
    sigma = 0.1
    px = tuple(c.project(p) + rng.normal(0.0, sigma, (p.shape[0], 2)) for c in cams)
    err = np.linalg.norm(triangulate(*cams, *px) - p, axis=1)
    # 0.1 px at 0.4-1.0 m and f = 930 px is 0.04-0.11 mm across each ray; the 80 deg
    # baseline makes depth about as good.
    assert np.sqrt(np.mean(err**2)) < 0.15e-3
    assert np.max(err) < 0.6e-3


def test_calibration_recovers_each_camera_and_the_pair(calibration, cams):
    cal = calibration
    assert cal.shots == (20, 20, 20)
    assert max(cal.intrinsic_rms_px) < 0.3 and cal.stereo_rms_px < 0.3
    assert cal.square_error_m < 0.2e-3
    for got, true in zip(cal.cameras, cams, strict=True):
        k, kt = got.camera_matrix, true.camera_matrix
        assert abs(k[0, 0] / kt[0, 0] - 1) < 0.005 and abs(k[1, 1] / kt[1, 1] - 1) < 0.005
        assert np.hypot(*(k[:2, 2] - kt[:2, 2])) < 6.0
        assert np.linalg.norm(got.centre_m - true.centre_m) < 8e-3
        turn = np.linalg.norm(cv2.Rodrigues(got.rotation @ true.rotation.T)[0])
        assert math.degrees(turn) < 0.6
    # The pair's relative pose: the baseline and the turn between the cameras.
    base, base_t = (np.linalg.norm(a.centre_m - b.centre_m) for a, b in
                    (cal.cameras, cams))
    assert abs(base / base_t - 1) < 0.01
    rel = cal.cameras[1].rotation @ cal.cameras[0].rotation.T
    rel_t = cams[1].rotation @ cams[0].rotation.T
    # Measured: 0.56 deg, the principal points' error (~8 px ~ 0.5 deg) traded against the
    # turn: the boards' reach to the images' edges limits both, not the pair's consistency
    # (the squares' 0.07 mm).
    assert math.degrees(np.linalg.norm(cv2.Rodrigues(rel @ rel_t.T)[0])) < 0.8


def test_calibration_with_one_cameras_shots_out_of_step_is_refused(session):
    board, poses, shots = session
    swapped = (shots[0], shots[1][1:] + shots[1][:1])
    with pytest.raises(StereoCalibrationError,
                       match=r"views disagree: stereo reprojection error \d+\.\d+ px exceeds "
                             r"the limit 1 px"):
        calibrate_stereo(swapped, board, *poses[0])


def test_calibration_without_boards_is_refused(session):
    board, poses, shots = session
    blank = [np.full_like(im, 200) for im in shots[1]]
    with pytest.raises(StereoCalibrationError, match="camera 2: the board was found in 0 of 20"):
        calibrate_stereo((shots[0], blank), board, *poses[0])
    # A camera whose error exceeds its limit names both.
    with pytest.raises(StereoCalibrationError,
                       match=r"camera 1: reprojection error 0\.\d+ px exceeds the limit 0\.01 px"):
        calibrate_stereo(shots, board, *poses[0], max_rms_px=0.01)
    with pytest.raises(StereoCalibrationError, match="same number of shots"):
        calibrate_stereo((shots[0], shots[1][:3]), board, *poses[0])


@pytest.fixture(scope="module")
def bent(rig):
    """A ring of three muscles (muscle 1 toward +y, across both views) with muscle 1 at 2 kPa,
    and two views of it."""
    ring, layout = ring_rig(rig, 3, math.pi / 2)
    statics = Statics3D(ring, layout)
    shape = statics.solve([2e3, 0.0, 0.0])
    return ring, marker_poses(statics.model, shape), shape


def test_rendered_3d_shape_is_estimated_within_the_aims(bent, cams, calibration):
    ring, markers, shape = bent
    views = [ViewRenderer.for_rig(c, ring, seed=10 + v).render_rod(shape.points_m, markers)[0]
             for v, c in enumerate(cams)]
    est = StereoEstimator(ring, calibration.cameras).estimate(views, 1.5)
    assert est.valid, est.reason
    assert est.found == (10, 10) and est.timestamp_s == 1.5
    assert np.linalg.norm(est.tip_m - shape.tip_m) < 2e-3
    assert np.max(_angle_deg(est.tangents, markers.tangents)) < 1.5
    assert np.all(est.confidence > 0.5) and np.all(est.confidence <= 1.0)
    assert np.max(est.reprojection_px) < 1.0


def test_a_view_that_loses_markers_is_a_fault_naming_it(bent, cams):
    ring, markers, shape = bent
    r = [ViewRenderer.for_rig(c, ring, seed=v) for v, c in enumerate(cams)]
    views = [r[v].render_rod(shape.points_m, markers)[0] for v in range(2)]
    truth = r[1].truth(markers)
    hidden = views[1].copy()
    for c, rad in zip(truth.centres_px[7:], truth.radius_px[7:], strict=True):
        cv2.circle(hidden, (int(c[0]), int(c[1])), int(rad + 3), (200, 200, 200), -1)
    est = StereoEstimator(ring, cams).estimate([views[0], hidden])
    assert not est.valid and est.points_m is None
    assert est.reason == "camera 2: too few markers: 7 of 10"
    assert est.found == (10, 7)
    bad = StereoEstimator(ring, cams).estimate([np.zeros((4, 4), np.uint8), views[1]])
    assert not bad.valid and bad.reason.startswith("camera 1: bad frame:")


def test_a_marker_hidden_in_one_view_lowers_only_its_confidence(bent, cams):
    ring, markers, shape = bent
    r = [ViewRenderer.for_rig(c, ring, seed=v) for v, c in enumerate(cams)]
    views = [r[v].render_rod(shape.points_m, markers)[0] for v in range(2)]
    c, rad = r[0].truth(markers).centres_px[4], r[0].truth(markers).radius_px[4]
    # A third of marker 5 covered in camera 1: its centre comes from the rest of its rim.
    cv2.rectangle(views[0], (int(c[0] + rad / 3), int(c[1] - rad - 2)),
                  (int(c[0] + rad + 2), int(c[1] + rad + 2)), (200, 200, 200), -1)
    est = StereoEstimator(ring, cams).estimate(views)
    assert est.valid, est.reason
    others = np.delete(est.confidence, 4)
    assert est.confidence[4] < 0.85 < others.min()
    assert np.linalg.norm(est.points_m[4] - markers.points_m[4]) < 1e-3


def _hidden(bent, cams, index, views_hidden=(1,), min_markers=9):
    """The estimate with marker ``index`` painted over in the views ``views_hidden``
    (0: camera 1), ``min_markers`` enough."""
    ring, markers, shape = bent
    lenient = ring.replace(vision=dataclasses.replace(ring.vision, min_markers=min_markers))
    r = [ViewRenderer.for_rig(c, ring, seed=v) for v, c in enumerate(cams)]
    views = [r[v].render_rod(shape.points_m, markers)[0] for v in range(2)]
    for v in views_hidden:
        t = r[v].truth(markers)
        c, rad = t.centres_px[index], t.radius_px[index]
        cv2.circle(views[v], (int(c[0]), int(c[1])), int(rad + 3), (200, 200, 200), -1)
    return StereoEstimator(lenient, cams).estimate(views)


def _hidden_in_camera_2(bent, cams, index):
    return _hidden(bent, cams, index)


@pytest.mark.parametrize("view", [0, 1])
def test_a_marker_lost_in_one_view_is_filled_in_from_the_other(bent, cams, view):
    """Marker 3 painted over in one view, all ten required: that view's walk skips it
    (its identities from there on are wrong), but each of the other view's rays finds its
    own blob there, and marker 3, alone between two it shows, is put on its ray in the
    other view where the spline through the rest passes: valid, marker 3 at a quarter of the
    confidence, not counted as identified in that view."""
    markers = bent[1]
    est = _hidden(bent, cams, 2, views_hidden=(view,), min_markers=10)
    assert est.valid, est.reason
    found = [10, 10]
    found[view] = 9
    assert est.found == tuple(found)
    assert 2 not in est.identified[view] and len(est.identified[1 - view]) == 10
    assert est.support.tolist() == [2, 2, 0] + [2] * 7
    assert est.confidence[2] < 0.3 < 0.85 < np.delete(est.confidence, 2).min()
    assert np.max(np.linalg.norm(est.points_m - markers.points_m, axis=1)) < 1e-3
    assert np.max(_angle_deg(est.tangents, markers.tangents)) < 1.5


def test_identities_that_disagree_along_the_rod_are_refused(bent, cams):
    # Marker 3 lost in both views (9 of 10 enough): both walks step from marker 2 to marker
    # 4, which the rays put 60 mm from marker 2.
    est = _hidden(bent, cams, 2, views_hidden=(0, 1))
    assert not est.valid and est.points_m is None
    assert est.reason.startswith("identities disagree between the views: marker 2 and marker 3 "
                                 "triangulated 60 mm apart"), est.reason


def test_views_are_deterministic_for_their_seed(bent, cams):
    ring, markers, shape = bent
    a = ViewRenderer.for_rig(cams[0], ring, seed=4).render_rod(shape.points_m, markers)[0]
    b = ViewRenderer.for_rig(cams[0], ring, seed=4).render_rod(shape.points_m, markers)[0]
    c = ViewRenderer.for_rig(cams[0], ring, seed=5).render_rod(shape.points_m, markers)[0]
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_with_fewer_markers_allowed_a_lost_tip_leaves_the_rest(bent, cams):
    markers = bent[1]
    est = _hidden_in_camera_2(bent, cams, 9)
    assert est.valid and est.found == (10, 9)
    assert np.isnan(est.tip_m).all() and est.confidence[9] == 0.0
    assert np.max(np.linalg.norm(est.points_m[:9] - markers.points_m[:9], axis=1)) < 1e-3
    assert np.max(_angle_deg(est.tangents[:9], markers.tangents[:9])) < 1.5
