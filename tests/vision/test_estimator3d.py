"""The stereo estimator in the loop's terms (issue 38): a side-by-side stereo Frame of a known
bent 3D shape (Statics3D on rigs/sim_ring3.toml, both views rendered by the sim's pair) ->
a StateEstimate whose tip, tangents, frames and grid frames match the truth; its refusals (a
view that lost markers, a frame of the wrong size) say what is wrong and where."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from core.devices.base import Frame
from core.estimation import bend_angles
from core.muscle_ring import load_rig3d
from core.params import Rod3DParams
from core.rod3d import Statics3D, so3_exp, so3_log
from core.vision.estimator3d import (
    StereoStateEstimator,
    slerp_profile,
    split_views,
    transport_frames,
)
from core.vision.render import BACKGROUND_BGR
from core.vision.render3d import ViewRenderer, marker_poses, sim_camera_pair
from core.vision.stereo_camera import PinholeCamera

RIG3 = Path(__file__).resolve().parents[2] / "rigs" / "sim_ring3.toml"
# In the plane across both views (muscle 1 alone), and out of it (muscles 1 and 2: the
# shape twists, 2.7 /m at most).
SHAPES_KPA = [(5.0, 0.0, 0.0), (1.5, 1.0, 0.0)]
# The grid's frames against the truth's segment tangents: the geodesic interpolation between
# markers 30 mm apart misses the shape's own bend between them (0.2-0.8 deg on these shapes)
# on top of the markers' tangent error (<= 1.2 deg here).
GRID_TANGENT_TOL_DEG = 2.0


@pytest.fixture(scope="module")
def rig3():
    return load_rig3d(RIG3)


@pytest.fixture(scope="module")
def statics(rig3):
    # The round backbone (J_t = 2 J), not the rig file's stiffened one: its 1.5/1/0 kPa shape
    # twists (what these tests hold the estimator to) and is seen whole by both cameras (the
    # stiffened backbone's bends toward camera 2's azimuth, 140 deg, where its tip markers
    # hide behind each other in that view).
    return Statics3D(rig3, rod3d=Rod3DParams())


@pytest.fixture(scope="module")
def cams(rig3):
    return sim_camera_pair(rig3)


@pytest.fixture(scope="module")
def renderers(rig3, cams):
    return [ViewRenderer.for_rig(c, rig3, seed=100 * v) for v, c in enumerate(cams)]


@pytest.fixture(scope="module")
def estimator(rig3, cams):
    return StereoStateEstimator(rig3, cams)


def _scene(statics, renderers, p_kpa):
    shape = statics.solve(np.array(p_kpa) * 1e3)
    markers = marker_poses(statics.model, shape)
    views, truths = zip(*[r.render_rod(shape.points_m, markers) for r in renderers],
                        strict=True)
    return shape, markers, list(views), truths


def _deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1.0, 1.0)))


@pytest.mark.parametrize("p_kpa", SHAPES_KPA)
def test_estimate_of_a_bent_shape_matches_the_truth(statics, renderers, estimator, p_kpa):
    shape, markers, views, truths = _scene(statics, renderers, p_kpa)
    frame = Frame(np.hstack(views), 12.5, 3)
    est = estimator.estimate(frame)
    assert est.valid, est.reason
    assert est.three_d and est.found == 10 and est.timestamp_s == 12.5
    m, n = 10, statics.model.grid.n
    assert est.rotations_markers.shape == (m, 3, 3) and est.rotations_grid.shape == (n, 3, 3)
    assert est.points_m.shape == (m, 3) and est.confidence.shape == (m,)
    assert np.linalg.norm(est.points_m[-1] - markers.points_m[-1]) < 2e-3
    assert _deg(est.rotations_markers[:, :, 2], markers.tangents).max() < 1.5
    # The frames are rotations whose third axis is the triangulated tangent.
    rot = est.rotations_markers
    assert np.allclose(rot @ np.swapaxes(rot, -1, -2), np.eye(3), atol=1e-10)
    assert np.allclose(np.linalg.det(rot), 1.0)
    assert np.allclose(rot[:, :, 2], estimator.last_stereo.tangents, atol=1e-12)
    # On the grid: the truth's segment tangents, and its bend angles, within the tolerance.
    clamp_t = statics.model.clamp_rotation[:, 2]
    assert _deg(est.rotations_grid[:, :, 2], shape.rotations[:, :, 2]).max() \
        < GRID_TANGENT_TOL_DEG
    assert np.degrees(np.abs(est.theta_grid_rad - bend_angles(shape.rotations, clamp_t))).max() \
        < GRID_TANGENT_TOL_DEG
    assert np.allclose(est.theta_markers_rad, bend_angles(rot, clamp_t))
    assert np.allclose(est.theta_grid_rad, bend_angles(est.rotations_grid, clamp_t))
    # Both views' centres, camera 2's shifted by W, on the markers it drew, numbered.
    w = views[0].shape[1]
    assert len(est.markers) == 2 * m
    assert [o.index for o in est.markers] == list(range(m)) * 2
    for v in (0, 1):
        got = np.array([[o.x_px, o.y_px] for o in est.markers[v * m:(v + 1) * m]])
        assert np.abs(got - truths[v].centres_px - [v * w, 0]).max() < 1.0
        # The tangent drawn back: the image angle of each marker's axis as the view drew it.
        a = np.array([o.angle_rad for o in est.markers[v * m:(v + 1) * m]])
        gap = np.angle(np.exp(1j * (a - truths[v].angles_rad)))
        assert np.degrees(np.abs(gap)).max() < 3.0


def test_frames_are_parallel_transported_and_twist_is_not_observed(statics, renderers,
                                                                   estimator):
    """Each frame is the previous turned about an axis normal to its tangent (no twist added);
    on a twisting shape the truth's frames differ from them by the twist, about the tangent."""
    shape, markers, views, _ = _scene(statics, renderers, SHAPES_KPA[1])
    est = estimator.estimate(Frame(np.hstack(views), 0.0, 0))
    assert est.valid, est.reason
    chain = np.concatenate([statics.model.clamp_rotation[None], est.rotations_markers])
    turns = so3_log(np.swapaxes(chain[:-1], -1, -2) @ chain[1:])  # body frame of each
    assert np.abs(turns[:, 2]).max() < 1e-9
    # The truth twists: its frames are the transported ones turned about the tangent.
    ideal = transport_frames(statics.model.clamp_rotation, markers.tangents)
    rel = so3_log(np.swapaxes(ideal, -1, -2) @ markers.rotations)
    assert np.abs(rel[:, :2]).max() < 1e-6 and np.abs(rel[-1, 2]) > np.radians(10)
    assert np.linalg.norm(so3_log(np.swapaxes(ideal, -1, -2) @ est.rotations_markers),
                          axis=-1).max() < np.radians(1.5)


def test_grid_frames_are_the_geodesic_rule_of_the_3d_experiments(rig3, estimator):
    """The grid frames of given marker frames are experiments3d.estimate_rotations' (held
    beyond the last marker)."""
    pytest.importorskip("elastica")
    from core.experiments3d import estimate_rotations
    from core.rod3d import frames_at

    rng = np.random.default_rng(4)
    grid = estimator.grid
    rot = so3_exp(np.cumsum(rng.normal(0, 0.08, (grid.n, 3)), axis=0))
    clamp = estimator.clamp_rotation
    want, marks = estimate_rotations(grid, rot, clamp, None, 0.0)
    assert np.allclose(marks, frames_at(grid, rot, clamp))
    knots = np.concatenate([clamp[None], marks])
    got = slerp_profile(np.concatenate([[0.0], grid.marker_s_m]), knots,
                        np.minimum(grid.s_nodes, grid.marker_s_m[-1]))
    assert np.allclose(got, want, atol=1e-12)


def _hide_tip(view, truth):
    """``view`` with markers 8 to 10 painted over."""
    hidden = view.copy()
    for c, r in zip(truth.centres_px[7:], truth.radius_px[7:], strict=True):
        cv2.circle(hidden, (int(round(c[0])), int(round(c[1]))), int(2 * r), BACKGROUND_BGR,
                   -1)
    return hidden


def test_a_view_with_hidden_markers_is_invalid_naming_that_camera(statics, renderers,
                                                                  estimator):
    _, _, views, truths = _scene(statics, renderers, SHAPES_KPA[0])
    hidden = _hide_tip(views[1], truths[1])
    est = estimator.estimate(Frame(np.hstack([views[0], hidden]), 2.0, 0))
    assert not est.valid and est.rotations_markers is None
    assert est.reason.startswith("camera 2: too few markers: 7 of 10"), est.reason
    assert "camera 1" not in est.reason
    assert est.found == 7 and est.timestamp_s == 2.0
    # What each view did find, for the overlay: camera 1's ten, camera 2's seven.
    assert [o.index for o in est.markers] == list(range(10)) + list(range(7))
    assert min(o.x_px for o in est.markers[10:]) >= views[0].shape[1]
    # Camera 1's view so hidden names camera 1 (the views are matched by their cameras'
    # geometry, so each stays on its own side).
    est = estimator.estimate(Frame(np.hstack([_hide_tip(views[0], truths[0]), views[1]]), 2.0,
                                   0))
    assert not est.valid and est.reason.startswith("camera 1: too few markers: 7 of 10")


def test_a_frame_of_the_wrong_size_is_refused_saying_what_was_expected(statics, renderers,
                                                                       estimator):
    _, _, views, _ = _scene(statics, renderers, SHAPES_KPA[0])
    one = estimator.estimate(Frame(views[0], 1.0, 0))
    assert not one.valid and one.found == 0 and one.timestamp_s == 1.0
    assert one.reason == ("stereo frame is 1280x720 px, expected 2560x720: the two cameras' "
                          "1280x720 views side by side (camera 1 left, camera 2 right)")
    stacked = estimator.estimate(Frame(np.vstack(views), 1.0, 0))
    assert not stacked.valid and "1280x1440 px, expected 2560x720" in stacked.reason
    bad = estimator.estimate(Frame(np.hstack(views).astype(np.float32), 1.0, 0))
    assert not bad.valid and bad.reason.startswith("bad frame: ") and "uint8" in bad.reason
    assert not estimator.estimate(object()).valid
    assert isinstance(split_views(np.hstack(views), 1280, 720), tuple)


def test_cameras_of_two_sizes_are_refused(rig3, cams):
    a = cams[0]
    small = PinholeCamera(a.camera_matrix, a.dist_coeffs, a.rotation, a.translation_m, 640, 360)
    with pytest.raises(ValueError, match="camera 1 1280x720, camera 2 640x360"):
        StereoStateEstimator(rig3, (a, small))


# Issue 38's scan (bench/scan_stereo_shapes.py): bends of the rig's own (stiffened) backbone
# toward 12 directions at 1.5, 3 and 5 kPa. A subset of 12 of its 36 that covers where one
# view sees the rod edge-on: bent toward or away from a camera (its markers' discs overlap
# in that view), curled past horizontal (the rod folds over itself), and bends seen whole by
# both; rendered with a noise seed the scan's figures did not use.
SCAN_SHAPES = ((1.5, 0), (1.5, 30), (1.5, 330), (3.0, 0), (3.0, 30), (3.0, 120),
               (3.0, 210), (3.0, 270), (5.0, 30), (5.0, 60), (5.0, 150), (5.0, 330))


@pytest.fixture(scope="module")
def scan_views(rig3, cams):
    from core.devices.stereo import StereoRenderer
    from core.rod3d import MuscleLayout3D
    from core.target3d import bend_pressures

    layout = MuscleLayout3D.from_rig(rig3)
    stiff = Statics3D(rig3, layout, slack_muscles=False)
    ren = StereoRenderer(rig3, cams, seed=7)
    out = []
    for kpa, deg in SCAN_SHAPES:
        shape = stiff.solve(bend_pressures(rig3, layout, [(np.radians(deg), kpa * 1e3)]))
        image = ren.render(shape.rotations)
        out.append((kpa, deg, image, ren.last_truth[1]))
    return out


def test_the_bends_of_the_scan_are_estimated_within_the_aims(estimator, scan_views):
    """Every shape of the subset valid (the default pair lost 11 of these 12 before the
    two-view identification: a view with fewer than ten markers of its own walk), the tip
    within 2 mm and each estimated marker's tangent within 1.5 deg; a marker not identified
    in a view has at most half the confidence, and ``found`` counts the fewer identified."""
    one_view = 0
    for kpa, deg, image, truth in scan_views:
        est = estimator.estimate(Frame(image, 0.0, 0))
        assert est.valid, (kpa, deg, est.reason)
        st = estimator.last_stereo
        assert np.all(st.support >= 0)
        assert np.linalg.norm(est.points_m[-1] - truth.points_m[-1]) < 2e-3, (kpa, deg)
        assert _deg(est.rotations_markers[:, :, 2], truth.tangents).max() < 1.5, (kpa, deg)
        assert est.found == min(len(i) for i in st.identified)
        assert est.found == int(np.sum(st.support == 2))
        assert np.all(est.confidence[st.support < 2] <= 0.5)
        one_view += int(np.sum(st.support < 2))
        # The overlay: each view's identified markers, numbered by the rod's markers.
        for v in (0, 1):
            idx = [o.index for o in est.markers if (o.x_px >= 1280) == (v == 1)]
            assert idx == st.identified[v].tolist()
    assert one_view >= 30  # the subset exercises the one-view path, not only clear views


def test_a_marker_hidden_in_one_view_still_estimates_at_lower_confidence(statics, renderers,
                                                                         estimator):
    shape, markers, views, truths = _scene(statics, renderers, SHAPES_KPA[0])
    hidden = views[1].copy()
    c, r = truths[1].centres_px[4], truths[1].radius_px[4]
    cv2.circle(hidden, (int(round(c[0])), int(round(c[1]))), int(r + 3), BACKGROUND_BGR, -1)
    est = estimator.estimate(Frame(np.hstack([views[0], hidden]), 3.0, 0))
    assert est.valid, est.reason
    assert est.found == 9  # camera 2 identified 9
    assert estimator.last_stereo.support.tolist() == [2] * 4 + [0] + [2] * 5
    assert est.confidence[4] < 0.3 < 0.8 < np.delete(est.confidence, 4).min()
    assert np.linalg.norm(est.points_m[-1] - markers.points_m[-1]) < 2e-3
    assert _deg(est.rotations_markers[:, :, 2], markers.tangents).max() < 1.5
    assert [o.index for o in est.markers] == list(range(10)) + [0, 1, 2, 3, 5, 6, 7, 8, 9]


def test_a_view_that_lost_half_the_rod_is_invalid_naming_that_camera(statics, renderers,
                                                                     estimator):
    _, _, views, truths = _scene(statics, renderers, SHAPES_KPA[0])
    cropped = views[0].copy()
    y = int(round(0.5 * (truths[0].centres_px[4, 1] + truths[0].centres_px[5, 1])))
    cropped[y:] = BACKGROUND_BGR  # markers 6 to 10 out of camera 1's picture
    est = estimator.estimate(Frame(np.hstack([cropped, views[1]]), 4.0, 0))
    assert not est.valid and est.rotations_markers is None
    assert est.reason == "camera 1: too few markers: 5 of 10", est.reason
    assert est.found == 5


def test_a_marker_slid_off_its_outline_is_refused(estimator, scan_views):
    """The outline check (StereoEstimator._check_rims): a one-view marker moved 10 mm along
    its guide ray (where a fit slid onto other markers' circles would put it) no longer has
    its exposed rim on the other view's outline; in place it does."""
    st_est = estimator.stereo
    kpa, deg, image, truth = scan_views[3]  # 3 kPa toward 0 deg: camera 1 edge-on
    est = estimator.estimate(Frame(image, 0.0, 0))
    assert est.valid, est.reason
    st = estimator.last_stereo
    o = 0 if len(st.identified[0]) < len(st.identified[1]) else 1
    g = 1 - o
    view = np.ascontiguousarray(image[:, o * 1280:(o + 1) * 1280])
    outline = st_est._outline(st_est._view(o, view))
    k = int(np.sum(st.support >= 0))
    pts, sup = st.points_m[:k].copy(), st.support[:k].copy()
    assert st_est._check_rims(o, pts, sup, outline) is None
    i = int(np.flatnonzero(sup == 1)[-2])
    ray = pts[i] - estimator.cameras[g].centre_m
    pts[i] += 0.01 * ray / np.linalg.norm(ray)
    why = st_est._check_rims(o, pts, sup, outline)
    assert why is not None and why.startswith(f"camera {o + 1}: marker {i + 1} does not fit "
                                              "its outline there"), why
