"""Camera implementations of core.devices.base.Camera: simulated, OpenCV live, video file.

SimCamera renders the plant's shape (core/vision/render.py) so the vision pipeline runs on real
pixels in simulation. OpenCVCamera reads a device or URL on its own thread and keeps only the
newest frame, so the loop never works on a stale one. VideoFileCamera replays a recording.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from core.devices.base import CameraFault, Frame, StateDelay
from core.params import RigParams
from core.vision.render import Renderer, RenderTruth

__all__ = ["SimCamera", "OpenCVCamera", "VideoFileCamera", "open_camera"]


class SimCamera:
    """Renders the plant's current shape, ``camera.latency_s`` late.

    ``state_fn`` returns (theta on the grid (n,), sim time s). Each ``grab`` samples it, keeps a
    short history of (t, theta), and renders the newest state at least ``latency_s`` older than
    the current time (the oldest kept, when none is that old); the Frame's timestamp is the sim
    time of the rendered state. Deterministic for ``camera.seed``. ``last_truth`` holds the
    ground truth of the last frame.
    """

    def __init__(self, rig: RigParams, state_fn: Callable[[], tuple[np.ndarray, float]]) -> None:
        self.rig = rig
        self.renderer = Renderer(rig)
        self._state_fn = state_fn
        self._delayed = StateDelay(rig.camera.latency_s)
        self._index = 0
        self._closed = False
        self.last_truth: RenderTruth | None = None

    def render(self, theta: np.ndarray) -> np.ndarray:
        """The image (H, W, 3) BGR uint8 of the shape ``theta`` (n,)."""
        img, _ = self.renderer.render(theta)
        return img

    def truth(self, theta: np.ndarray) -> RenderTruth:
        """Marker pixel centres and image angles the renderer draws for ``theta``."""
        return self.renderer.truth(theta)

    def grab(self, timeout_s: float = 0.0) -> Frame | None:
        if self._closed:
            raise CameraFault("sim camera is closed")
        theta, t = self._state_fn()
        theta = np.array(theta, dtype=float)
        t = float(t)
        if not math.isfinite(t):
            raise CameraFault(f"sim camera: state time {t!r} is not finite")
        theta_r, t_r = self._delayed(theta, t)
        img, truth = self.renderer.render(theta_r)
        self.last_truth = truth
        frame = Frame(img, t_r, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        self._closed = True


class OpenCVCamera:
    """A live camera (device index or URL) read on its own thread; only the newest frame is kept.

    ``grab`` returns the newest frame not yet returned, waiting at most ``timeout_s``; None when
    no new frame came. The frame's timestamp is ``clock()`` when the read returned, i.e. the
    capture time plus the driver's delivery delay. A camera that stops delivering for
    ``dead_after_s`` makes ``grab`` raise CameraFault.
    """

    def __init__(self, source: str | int, width_px: int | None = None,
                 height_px: int | None = None, fps: float | None = None,
                 clock: Callable[[], float] = time.monotonic, dead_after_s: float = 2.0,
                 capture: cv2.VideoCapture | None = None) -> None:
        src: str | int = int(source) if isinstance(source, str) and source.isdigit() else source
        self._cap = capture if capture is not None else cv2.VideoCapture(src)
        if not self._cap.isOpened():
            raise CameraFault(f"cannot open camera {source!r}")
        if width_px:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width_px)
        if height_px:
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height_px)
        if fps:
            self._cap.set(cv2.CAP_PROP_FPS, fps)
        # One buffered frame at most where the backend allows it: older ones are stale.
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        self._clock = clock
        self._dead_after_s = dead_after_s
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._returned = -1
        self._count = 0
        self._last_ok = clock()
        self._error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="camera-grab", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            ok, img = self._cap.read()
            now = self._clock()
            if not ok or img is None:
                if now - self._last_ok > self._dead_after_s:
                    with self._cond:
                        self._error = "camera delivered no frame for " \
                                      f"{now - self._last_ok:.1f} s"
                        self._cond.notify_all()
                    return
                time.sleep(0.005)
                continue
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            with self._cond:
                self._latest = Frame(img, now, self._count)
                self._count += 1
                self._last_ok = now
                self._cond.notify_all()

    def grab(self, timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while True:
                if self._error is not None:
                    raise CameraFault(self._error)
                f = self._latest
                if f is not None and f.index > self._returned:
                    self._returned = f.index
                    return f
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._cap.release()


class VideoFileCamera:
    """Replays a video file (or a single image) frame by frame, for recorded trials.

    Timestamps are index / fps (the file's fps, else ``fps``); ``grab`` returns None at the end
    (or loops when ``loop``).
    """

    def __init__(self, path: str | Path, fps: float = 30.0, loop: bool = False) -> None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"no such video file: {p}")
        self._cap = cv2.VideoCapture(str(p))
        if not self._cap.isOpened():
            raise CameraFault(f"cannot read video {p}")
        file_fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = file_fps if file_fps and math.isfinite(file_fps) and file_fps > 0 else fps
        self._loop = loop
        self._index = 0

    def grab(self, timeout_s: float = 0.0) -> Frame | None:
        ok, img = self._cap.read()
        if not ok and self._loop and self._index > 0:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, img = self._cap.read()
        if not ok or img is None:
            return None
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        f = Frame(img, self._index / self.fps, self._index)
        self._index += 1
        return f

    def close(self) -> None:
        self._cap.release()


def open_camera(rig: RigParams,
                state_fn: Callable[[], tuple[np.ndarray, float]] | None = None):
    """The rig's camera: "sim" (needs ``state_fn``), a device index or URL, or a video file."""
    src = rig.camera.source
    if src == "sim":
        if state_fn is None:
            raise ValueError("the sim camera needs the plant's state_fn")
        return SimCamera(rig, state_fn)
    if Path(src).is_file():
        return VideoFileCamera(src, rig.camera.fps)
    return OpenCVCamera(src, rig.camera.width_px, rig.camera.height_px, rig.camera.fps)
