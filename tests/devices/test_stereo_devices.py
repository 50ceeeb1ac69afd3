"""Two cameras as one Camera (issue 38): the sim's stereo camera (side-by-side frames of the 3D
plant, SimCamera's latency), two recorded videos paired into stereo frames whose estimates match
the rendered truth, pairs too far apart refused, a silent or mis-sized view a CameraFault naming
it, and the rig file's [stereo] table with its calibration file."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.devices.base import Camera, CameraFault, Frame
from core.devices.camera import VideoFileCamera
from core.devices.stereo import (
    VIEW_SEED_STEP,
    PairedCamera,
    SimStereoCamera,
    StereoRenderer,
    open_stereo_camera,
)
from core.muscle_ring import load_rig3d
from core.params import (
    RigError,
    Rod3DParams,
    StereoParams,
    read_rig_tables,
    rig_from_dict,
    rig_to_dict,
)
from core.rod3d import Statics3D
from core.vision.estimator3d import StereoStateEstimator, stereo_cameras
from core.vision.render3d import ViewRenderer, marker_poses, sim_camera_pair
from core.vision.stereo_calibrate import StereoCalibration, StereoCalibrationError

RIG3 = Path(__file__).resolve().parents[2] / "rigs" / "sim_ring3.toml"
SHAPES_KPA = [(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (5.0, 0.0, 0.0), (1.5, 1.0, 0.0)]


@pytest.fixture(scope="module")
def rig3():
    return load_rig3d(RIG3)


@pytest.fixture(scope="module")
def statics(rig3):
    # The round backbone: its shapes are the ones these recordings were made of, seen whole by
    # both cameras (tests/vision/test_estimator3d.py says why not the rig file's).
    return Statics3D(rig3, rod3d=Rod3DParams())


@pytest.fixture(scope="module")
def shapes(statics):
    return [statics.solve(np.array(p) * 1e3) for p in SHAPES_KPA]


@pytest.fixture(scope="module")
def estimator(rig3):
    return StereoStateEstimator(rig3, sim_camera_pair(rig3))


def _tip_error_m(est, statics, shape):
    return float(np.linalg.norm(est.points_m[-1] - marker_poses(statics.model,
                                                                shape).points_m[-1]))


class _Plant:
    """A 3D plant's state_fn: its shape changes at every call, time in steps of 1/30 s."""

    def __init__(self, shapes, dt=1 / 30):
        self.shapes, self.dt, self.k = shapes, dt, 0

    def state(self):
        k = self.k
        self.k += 1
        return self.shapes[k % len(self.shapes)].rotations, k * self.dt


# -- the sim -------------------------------------------------------------------------------------

def test_renderer_draws_the_two_views_side_by_side(rig3, shapes, statics):
    r = StereoRenderer(rig3, seed=3)
    img = r.render(shapes[2].rotations)
    assert img.shape == (720, 2560, 3) and img.dtype == np.uint8
    markers = marker_poses(statics.model, shapes[2])
    for v, cam in enumerate(sim_camera_pair(rig3)):
        view = ViewRenderer.for_rig(cam, rig3, seed=3 + VIEW_SEED_STEP * v)
        assert np.array_equal(img[:, 1280 * v:1280 * (v + 1)],
                              view.render_rod(shapes[2].points_m, markers)[0])
    with pytest.raises(ValueError, match=r"\(30, 3, 3\) segment rotations"):
        r.render(shapes[2].rotations[:5])


def test_sim_stereo_camera_frames_estimate_the_delayed_shape(rig3, shapes, statics, estimator):
    rig = rig3.replace(camera=dataclasses.replace(rig3.camera, latency_s=0.05))
    cam = SimStereoCamera(rig, _Plant(shapes).state, seed=1)
    twin = SimStereoCamera(rig, _Plant(shapes).state, seed=1)
    assert isinstance(cam, Camera)
    frames = [cam.grab(0.1) for _ in range(4)]
    assert all(np.array_equal(f.image, twin.grab(0.1).image) for f in frames)  # seeded
    # 50 ms late at 30 Hz: frame k shows the state of step k - 2 (the oldest at first).
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert [round(f.timestamp_s * 30) for f in frames] == [0, 0, 0, 1]
    for f in frames:
        est = estimator.estimate(f)
        assert est.valid, est.reason
        shown = shapes[round(f.timestamp_s * 30) % len(shapes)]
        assert _tip_error_m(est, statics, shown) < 2e-3
    assert cam.last_truth is not None
    cam.close()
    with pytest.raises(CameraFault, match="closed"):
        cam.grab(0.1)


def test_open_stereo_camera_on_a_sim_rig_is_the_sim(rig3, shapes):
    cam = open_stereo_camera(rig3, _Plant(shapes).state)
    assert isinstance(cam, SimStereoCamera)
    assert cam.grab(0.0).image.shape == (720, 2560, 3)
    with pytest.raises(ValueError, match="state_fn"):
        open_stereo_camera(rig3)


# -- two recorded videos -------------------------------------------------------------------------

def _write_views(tmp_path, rig3, statics, shapes, fps=(30.0, 30.0), codec="FFV1"):
    """Two videos, camera 1's and camera 2's views of ``shapes`` in turn (FFV1: lossless),
    and the views themselves."""
    cams = sim_camera_pair(rig3)
    views = [[], []]
    paths = []
    for v, cam in enumerate(cams):
        r = ViewRenderer.for_rig(cam, rig3, seed=VIEW_SEED_STEP * v)
        path = tmp_path / f"camera{v + 1}.avi"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps[v], (1280, 720))
        assert w.isOpened()
        for shape in shapes:
            img = r.render_rod(shape.points_m, marker_poses(statics.model, shape))[0]
            views[v].append(img)
            w.write(img)
        w.release()
        paths.append(path)
    return paths, views


@pytest.mark.parametrize("codec", ["FFV1", "MJPG"])
def test_paired_recordings_give_the_estimates_of_the_views(tmp_path, rig3, statics, shapes,
                                                           estimator, codec):
    """Lossless recordings (FFV1) give the views' own estimates; MJPG's (the hardware rig's
    usual webcam recording) moves them: centres by < 0.5 mm, the tip's tangent (the spline's
    end) by up to 2 deg, past the 1.5 deg aim, and on the out-of-plane shape (1.5, 1, 0) kPa
    camera 2 loses two markers (8 of 10), so that shape is left out here: record lossless."""
    if codec == "MJPG":
        shapes = shapes[:3]
    paths, views = _write_views(tmp_path, rig3, statics, shapes, codec=codec)
    pair = PairedCamera(VideoFileCamera(paths[0]), VideoFileCamera(paths[1]), 0.02,
                        view_size=(1280, 720))
    assert isinstance(pair, Camera)
    for k, shape in enumerate(shapes):
        f = pair.grab(0.0)
        assert f is not None and f.image.shape == (720, 2560, 3)
        assert f.index == k and f.timestamp_s == pytest.approx(k / 30)
        est = estimator.estimate(f)
        direct = estimator.estimate(Frame(np.hstack([views[0][k], views[1][k]]), 0.0, 0))
        assert est.valid and direct.valid, (est.reason, direct.reason)
        assert _tip_error_m(est, statics, shape) < 2e-3
        gap = np.degrees(np.arccos(np.clip(np.einsum(
            "ij,ij->i", est.rotations_markers[:, :, 2], direct.rotations_markers[:, :, 2]),
            -1, 1)))
        if codec == "FFV1":
            assert np.array_equal(f.image, np.hstack([views[0][k], views[1][k]]))
            assert np.allclose(est.points_m, direct.points_m, atol=1e-12)
            assert np.allclose(est.rotations_grid, direct.rotations_grid, atol=1e-12)
        else:
            assert np.abs(est.points_m - direct.points_m).max() < 0.5e-3
            assert gap[:-1].max() < 1.0 and gap[-1] < 2.5
    assert pair.grab(0.0) is None  # the recordings' end
    assert pair.refused == 0
    pair.close()


def test_open_stereo_camera_pairs_a_hardware_rigs_sources(tmp_path, rig3, statics, shapes):
    paths, _ = _write_views(tmp_path, rig3, statics, shapes[:2])
    cal = tmp_path / "stereo.json"
    StereoCalibration(sim_camera_pair(rig3), (0.1, 0.1), 0.1, (20, 20, 20), 7e-5).save(cal)
    raw = read_rig_tables(RIG3)
    raw.update(kind="hardware", board={"kind": "serial"},
               stereo={"sources": [str(p) for p in paths], "calibration": str(cal),
                       "max_skew_s": 0.01})
    rig = rig_from_dict(raw)
    opened = []

    def open_view(src):
        opened.append(src)
        return VideoFileCamera(src)

    cam = open_stereo_camera(rig, open_view=open_view, cameras=stereo_cameras(rig))
    assert isinstance(cam, PairedCamera) and cam.max_skew_s == 0.01
    assert opened == [str(p) for p in paths] and cam.view_size == (1280, 720)
    est = StereoStateEstimator.for_rig(rig).estimate(cam.grab(0.0))
    assert est.valid, est.reason
    with pytest.raises(ValueError, match="open_view"):
        open_stereo_camera(rig)


def test_pairs_further_apart_than_the_skew_are_refused(tmp_path, rig3, statics, shapes):
    """Camera 2 recorded at 15 fps, camera 1 at 30: its frame k is at k/15 s, so camera 1's
    odd frames have no partner within 20 ms and are dropped."""
    paths, _ = _write_views(tmp_path, rig3, statics, shapes, fps=(30.0, 15.0))
    pair = PairedCamera(VideoFileCamera(paths[0]), VideoFileCamera(paths[1]), 0.02)
    times = []
    while (f := pair.grab(0.0)) is not None:
        times.append(round(f.timestamp_s * 30))
    assert times == [0, 2]  # (a0, b0), (a2, b1); a1 and a3 refused (b2's partner a4 absent)
    assert pair.refused == 2


class _Stub:
    """A Camera giving the frames of a list (None: nothing this call), then None."""

    def __init__(self, frames, clock=None):
        self.frames, self.closed, self.clock = list(frames), False, clock

    def grab(self, timeout_s):
        if self.clock is not None:
            self.clock.t += 0.5
        if not self.frames:
            return None
        f = self.frames.pop(0)
        if isinstance(f, Exception):
            raise f
        return f

    def close(self):
        self.closed = True


class _Clock:
    t = 0.0

    def __call__(self):
        return self.t


def _frame(t, w=64, h=48, k=0, rig_t=None):
    return Frame(np.full((h, w, 3), 10 * k % 256, np.uint8), t, k, rig_t)


def test_paired_camera_rules_with_stub_views():
    # In step: the later timestamp, both views side by side in order, rig time the later.
    a = _Stub([_frame(1.000, k=1, rig_t=5.0)])
    b = _Stub([_frame(1.015, k=2, rig_t=5.01)])
    f = PairedCamera(a, b, 0.02).grab(0.1)
    assert f.timestamp_s == 1.015 and f.rig_time_s == 5.01 and f.image.shape == (48, 128, 3)
    assert (f.image[:, :64] == 10).all() and (f.image[:, 64:] == 20).all()
    # 30 ms apart, nothing newer: refused, None (the loop's silence rule judges).
    pair = PairedCamera(_Stub([_frame(1.0)]), _Stub([_frame(1.03)]), 0.02)
    assert pair.grab(0.1) is None and pair.refused == 1
    # Sizes that differ, or not the calibration's.
    with pytest.raises(CameraFault, match="camera 1 64x48, camera 2 32x48"):
        PairedCamera(_Stub([_frame(1.0)]), _Stub([_frame(1.0, w=32)]), 0.02).grab(0.1)
    with pytest.raises(CameraFault, match="camera 2: its frames are 64x48 px, the "
                       "calibration's 1280x720"):
        PairedCamera(_Stub([_frame(1.0, w=1280, h=720)]), _Stub([_frame(1.0)]), 0.02,
                     view_size=(1280, 720)).grab(0.1)
    # A view's own fault, named.
    with pytest.raises(CameraFault, match="camera 2: camera delivered no frame for 2.1 s"):
        PairedCamera(_Stub([_frame(1.0)]), _Stub([CameraFault("camera delivered no frame "
                                                              "for 2.1 s")]), 0.02).grab(0.1)
    # One view silent while the other delivers: a fault once dead_after_s has passed.
    clock = _Clock()
    a = _Stub([_frame(0.1 * k, k=k) for k in range(20)], clock)
    b = _Stub([_frame(0.0)], clock)
    pair = PairedCamera(a, b, 0.02, dead_after_s=2.0, clock=clock)
    assert pair.grab(0.0) is not None
    with pytest.raises(CameraFault, match=r"camera 2: no frame for 2\.\d s while camera 1 "
                       "delivers"):
        for _ in range(10):
            assert pair.grab(0.0) is None
    pair.close()
    assert a.closed and b.closed
    with pytest.raises(CameraFault, match="closed"):
        pair.grab(0.0)
    with pytest.raises(ValueError, match="max_skew_s"):
        PairedCamera(a, b, 0.0)


# -- the rig file's [stereo] table and its calibration file --------------------------------------

def _rig_text(extra):
    return RIG3.read_text() + "\n" + extra


@pytest.mark.parametrize("table, needle", [
    ('sources = ["0"]', "stereo.sources must list two cameras' sources"),
    ('sources = "0"', "stereo.sources must list two cameras' sources"),
    ('sources = ["0", ""]', "stereo.sources[1] (camera 2) must be a device index"),
    ('sources = ["0", 1.5]', "stereo.sources[1] (camera 2) must be a device index"),
    ('sources = ["sim", "1"]', "\"sim\" is both cameras' source or neither's"),
    ("calibration = 3", "stereo.calibration must be a file path"),
    ("max_skew_s = 0", "stereo.max_skew_s must be a positive finite number"),
    ("max_skew_s = -0.01", "stereo.max_skew_s must be a positive finite number"),
    ("max_skew_s = true", "stereo.max_skew_s must be a positive number of seconds"),
    ("max_skew_s = 2.0", "stereo.max_skew_s must be at most 1 s"),
    ('max_skew_s = "0.02"', "stereo.max_skew_s must be a positive finite number"),
    ("skew = 0.02", "stereo.skew: unknown key (known: calibration, max_skew_s, sources)"),
])
def test_stereo_table_errors_name_the_field(tmp_path, table, needle):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text(f"[stereo]\n{table}\n"))
    with pytest.raises(RigError) as exc:
        load_rig3d(p)
    assert needle in str(exc.value)


def test_stereo_table_is_read_and_kept_through_rig_to_dict(tmp_path):
    p = tmp_path / "rig.toml"
    p.write_text(_rig_text('[stereo]\nsources = [0, "rtsp://cam2/stream"]\n'
                           'calibration = "cal/stereo.json"\nmax_skew_s = 0.01\n'))
    rig = load_rig3d(p)
    assert rig.stereo == StereoParams(("0", "rtsp://cam2/stream"), "cal/stereo.json", 0.01)
    again = rig_from_dict(json.loads(json.dumps(rig_to_dict(rig))))
    assert again.stereo == rig.stereo
    assert load_rig3d(RIG3).stereo is None
    assert rig_from_dict(json.loads(json.dumps(rig_to_dict(load_rig3d(RIG3))))).stereo is None


def test_a_hardware_rig_needs_devices_and_a_calibration(tmp_path):
    hw = 'kind = "hardware"\n'
    for table, needle in [
        ('[stereo]\nsources = ["0", "1"]\n', "stereo.calibration: a hardware rig's two cameras "
                                             "need their calibration file"),
        ('[stereo]\ncalibration = "c.json"\n', "stereo.sources: a hardware rig's cameras are "
                                               "devices, URLs or videos, not \"sim\""),
    ]:
        text = RIG3.read_text().replace('kind = "sim"\n', hw, 1) + "\n" + table
        with pytest.raises(RigError, match=needle):
            rig_from_dict(tomllib.loads(text))
    raw = read_rig_tables(RIG3)
    raw["kind"] = "hardware"
    with pytest.raises(RigError, match="a hardware rig's two cameras need their calibration"):
        stereo_cameras(rig_from_dict(raw))
    with pytest.raises(RigError, match="need a \\[stereo\\] table"):
        open_stereo_camera(rig_from_dict(raw), open_view=lambda s: None)


def test_calibration_file_round_trip_and_refusals(tmp_path, rig3):
    cams = sim_camera_pair(rig3)
    cal = StereoCalibration(cams, (0.105, 0.103), 0.108, (20, 20, 20), 6.8e-5)
    path = cal.save(tmp_path / "stereo.json")
    back = StereoCalibration.load(path)
    for a, b in zip(cal.cameras, back.cameras, strict=True):
        for name in ("camera_matrix", "dist_coeffs", "rotation", "translation_m"):
            assert np.array_equal(getattr(a, name), getattr(b, name))
        assert (a.width_px, a.height_px) == (b.width_px, b.height_px)
    assert (back.intrinsic_rms_px, back.stereo_rms_px, back.shots, back.square_error_m) == \
        (cal.intrinsic_rms_px, cal.stereo_rms_px, cal.shots, cal.square_error_m)
    # The rig reads it through [stereo] calibration.
    raw = read_rig_tables(RIG3)
    raw["stereo"] = {"calibration": str(path)}
    loaded = stereo_cameras(rig_from_dict(raw))
    assert np.array_equal(loaded[1].rotation, cams[1].rotation)
    # Files that are not a calibration.
    good = json.loads(path.read_text())
    cases = {
        "missing.json": (None, "cannot read the stereo calibration"),
        "text.json": ("not json at all", "not a stereo calibration (not JSON"),
        "rig.json": (json.dumps({"rod": {}}), "not a stereo calibration (no \"format\""),
        "v2.json": (json.dumps({**good, "version": 2}), "version 2, this softarm reads"),
        "one.json": (json.dumps({**good, "cameras": good["cameras"][:1]}), "two cameras"),
        "lacks.json": (json.dumps({**good, "cameras": [{"width_px": 5}, good["cameras"][1]]}),
                       "camera 1 lacks camera_matrix, dist_coeffs, rotation, translation_m, "
                       "height_px"),
        "rot.json": (json.dumps({**good, "cameras": [good["cameras"][0], {
            **good["cameras"][1], "rotation": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}]}),
            "camera 2: rotation must be a proper"),
        "fit.json": (json.dumps({k: v for k, v in good.items() if k != "shots"}),
                     "its fit figures"),
    }
    for name, (text, needle) in cases.items():
        p = tmp_path / name
        if text is not None:
            p.write_text(text)
        with pytest.raises(StereoCalibrationError, match=None) as exc:
            StereoCalibration.load(p)
        assert needle in str(exc.value) and str(p) in str(exc.value), str(exc.value)
        raw["stereo"] = {"calibration": str(p)}
        with pytest.raises(RigError, match="^stereo.calibration: "):
            stereo_cameras(rig_from_dict(raw))
