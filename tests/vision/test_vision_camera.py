"""The camera devices: SimCamera (latency, determinism), OpenCVCamera (newest frame only),
VideoFileCamera (a clip recorded from the sim camera, replayed through the estimator)."""

from __future__ import annotations

import math
import threading
import time

import cv2
import numpy as np
import pytest

from core.devices.base import Camera, CameraFault
from core.devices.camera import OpenCVCamera, SimCamera, VideoFileCamera
from core.vision.estimator import MarkerEstimator
from tests.helpers.vision_helpers import angle_error, rig_with, shape


class _Clock:
    def __init__(self, rig, dt=1 / 30):
        self.t = 0.0
        self.dt = dt
        self.rig = rig

    def state(self):
        th = shape(self.rig, 0.5 + self.t)
        self.t += self.dt
        return th, self.t - self.dt


def test_sim_camera_is_a_camera_and_deterministic():
    rig = rig_with(camera={"seed": 7, "pixel_noise": 3.0})
    a, b = SimCamera(rig, _Clock(rig).state), SimCamera(rig, _Clock(rig).state)
    assert isinstance(a, Camera)
    for _ in range(3):
        fa, fb = a.grab(0.1), b.grab(0.1)
        assert np.array_equal(fa.image, fb.image)
    other = SimCamera(rig_with(camera={"seed": 8, "pixel_noise": 3.0}), _Clock(rig).state)
    assert not np.array_equal(other.grab(0.1).image, fa.image)
    a.close()
    with pytest.raises(CameraFault):
        a.grab(0.1)


def test_sim_camera_honours_latency():
    rig = rig_with(camera={"latency_s": 0.1, "pixel_noise": 0.0})
    clock = _Clock(rig)
    cam = SimCamera(rig, clock.state)
    stamps = [cam.grab(0.1).timestamp_s for _ in range(10)]
    # Before 0.1 s of history exists the oldest state is shown; then the state 0.1 s old.
    assert stamps[0] == 0.0
    np.testing.assert_allclose(stamps[4:], np.arange(4, 10) / 30 - 0.1, atol=1 / 30 + 1e-9)
    assert all(t <= (k / 30) - 0.1 + 1e-9 for k, t in enumerate(stamps) if k >= 3)
    # The frame shows the shape at its own timestamp.
    f = cam.grab(0.1)
    th_then = shape(rig, 0.5 + f.timestamp_s)
    np.testing.assert_allclose(cam.last_truth.centres_px, cam.truth(th_then).centres_px)


def test_recorded_clip_replays_through_the_estimator(tmp_path):
    rig = rig_with(camera={"width_px": 640, "height_px": 480, "focal_px": 700.0,
                           "distance_m": 0.6})
    clock = _Clock(rig, dt=0.05)
    cam = SimCamera(rig, clock.state)
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    assert writer.isOpened()
    truths = []
    for _ in range(6):
        f = cam.grab(0.1)
        writer.write(f.image)
        truths.append(cam.last_truth)
    writer.release()
    video = VideoFileCamera(path)
    est = MarkerEstimator(rig)
    n = 0
    while (f := video.grab(0.0)) is not None:
        e = est.estimate(f)
        assert e.valid, e.reason
        assert f.timestamp_s == pytest.approx(n / 30)
        # MJPG halves the chroma resolution: looser than on raw frames.
        err = angle_error(e.theta_markers_rad, truths[n].theta_markers_rad)
        assert err.max() < math.radians(4.5)
        n += 1
    assert n == 6
    video.close()


def test_video_file_camera_refuses_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        VideoFileCamera(tmp_path / "nope.avi")


class _FakeCapture:
    """A VideoCapture stand-in delivering numbered frames every ``period_s``."""

    def __init__(self, period_s=0.002, fail_after=None):
        self.period_s = period_s
        self.count = 0
        self.fail_after = fail_after
        self.released = False
        self.lock = threading.Lock()

    def isOpened(self):
        return True

    def set(self, prop, value):
        return True

    def read(self):
        time.sleep(self.period_s)
        if self.fail_after is not None and self.count >= self.fail_after:
            return False, None
        img = np.full((20, 30, 3), self.count % 256, np.uint8)
        self.count += 1
        return True, img

    def release(self):
        self.released = True


def test_opencv_camera_returns_only_the_newest_frame():
    cap = _FakeCapture()
    cam = OpenCVCamera(0, capture=cap)
    first = cam.grab(1.0)
    assert first is not None
    time.sleep(0.05)  # many frames arrive; only the newest may come back
    second = cam.grab(1.0)
    assert second.index > first.index + 3
    assert second.timestamp_s >= first.timestamp_s
    third = cam.grab(1.0)
    assert third.index > second.index  # never the same frame twice
    cam.close()
    assert cap.released


def test_opencv_camera_faults_when_the_device_goes_silent():
    cam = OpenCVCamera(0, capture=_FakeCapture(fail_after=2), dead_after_s=0.05)
    deadline = time.monotonic() + 2.0
    with pytest.raises(CameraFault):
        while time.monotonic() < deadline:
            cam.grab(0.05)
    cam.close()
