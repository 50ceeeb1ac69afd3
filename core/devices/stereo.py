"""Two cameras as one Camera (issue 38): stereo frames, the two views side by side.

A stereo frame is one ``Frame`` whose image holds camera 1's view on the left and camera 2's
on the right, each W x H (the frame 2W x H), so everything downstream of a camera (the loop's
shared-memory block, the frame store, the dashboard's stream) carries both views unchanged and
core/vision/estimator3d.py's ``StereoStateEstimator`` splits them again.

- ``StereoRenderer``: the side-by-side image of the 3D rod in given segment frames (one
  render3d.ViewRenderer per view), for the twin's camera thread and the in-process sim.
- ``SimStereoCamera``: the ``SimCamera`` of a 3D plant (its ``state_fn`` gives the segment
  frames and the sim time), the same latency rule and timestamps.
- ``PairedCamera``: the hardware rig's two devices (each a ``Camera``: core/devices/camera.py's
  OpenCVCamera or VideoFileCamera) as one, pairing frames no further apart than
  ``max_skew_s``.
- ``open_stereo_camera``: the rig's pair from its ``[stereo]`` table.

No device imports another (tests/test_layers.py): the two views' devices are made by an
``open_view(source)`` the caller gives (the loop passes core/devices/camera.py's opener).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from core.devices.base import Camera, CameraFault, Frame, StateDelay
from core.params import RigError, RigParams, StereoParams
from core.rod3d import Rod3DModel, StaticShape3D
from core.vision.render3d import (
    MarkerPoses,
    ViewRenderer,
    ViewTruth,
    marker_poses,
    sim_camera_pair,
)
from core.vision.stereo_camera import PinholeCamera

__all__ = ["StereoRenderer", "SimStereoCamera", "PairedCamera", "open_stereo_camera",
           "VIEW_SEED_STEP"]

# Camera 2's noise seed is camera 1's + this (bench/bench_stereo.py's rule), so the two views'
# noise is independent and each deterministic.
VIEW_SEED_STEP = 100


class StereoRenderer:
    """Draws the side-by-side stereo image of ``rig``'s rod as ``cameras`` see it.

    ``cameras`` default to the sim's pair (render3d.sim_camera_pair); they must share one
    image size. ``seed`` seeds camera 1's pixel noise, camera 2's ``seed + VIEW_SEED_STEP``.
    ``last_truth`` holds what the last render drew (each view's ViewTruth, the markers'
    poses)."""

    def __init__(self, rig: RigParams, cameras: tuple[PinholeCamera, PinholeCamera] | None = None,
                 seed: int = 0) -> None:
        cams = tuple(cameras) if cameras is not None else sim_camera_pair(rig)
        if len(cams) != 2:
            raise ValueError(f"need two cameras, got {len(cams)}")
        a, b = cams
        if (a.width_px, a.height_px) != (b.width_px, b.height_px):
            raise ValueError(f"the two cameras' images differ in size: camera 1 {a.width_px}x"
                             f"{a.height_px}, camera 2 {b.width_px}x{b.height_px} px")
        self.rig = rig
        self.cameras = (a, b)
        self.width_px, self.height_px = a.width_px, a.height_px
        self.model = Rod3DModel(rig)
        self.views = tuple(ViewRenderer.for_rig(c, rig, seed=seed + VIEW_SEED_STEP * v)
                           for v, c in enumerate(self.cameras))
        self.last_truth: tuple[tuple[ViewTruth, ViewTruth], MarkerPoses] | None = None

    def markers(self, rotations: np.ndarray) -> tuple[np.ndarray, MarkerPoses]:
        """(centreline (n+1, 3), marker poses) of the shape with segment frames ``rotations``
        (n, 3, 3) on the rig's grid."""
        rot = np.asarray(rotations, float)
        n = self.model.grid.n
        if rot.shape != (n, 3, 3) or not np.all(np.isfinite(rot)):
            raise ValueError(f"need finite ({n}, 3, 3) segment rotations, got {rot.shape}")
        points = self.model.centreline(rot)
        shape = StaticShape3D((), rot, points, self.model.curvature(rot), 0, 0.0)
        return points, marker_poses(self.model, shape)

    def render(self, rotations: np.ndarray) -> np.ndarray:
        """The BGR uint8 (H, 2W, 3) side-by-side image of the rod in ``rotations``."""
        points, markers = self.markers(rotations)
        out = np.empty((self.height_px, 2 * self.width_px, 3), np.uint8)
        truths = []
        for v, view in enumerate(self.views):
            img, truth = view.render_rod(points, markers)
            out[:, v * self.width_px:(v + 1) * self.width_px] = img
            truths.append(truth)
        self.last_truth = ((truths[0], truths[1]), markers)
        return out


class SimStereoCamera:
    """The 3D plant's rendered stereo camera, ``camera.latency_s`` late (SimCamera's rule).

    ``state_fn`` returns (segment rotations (n, 3, 3) on the rig's grid, sim time s). Each
    ``grab`` samples it, keeps a short history, and renders the newest state at least
    ``latency_s`` older than the current time (the oldest kept when none is that old); the
    Frame's timestamp is the sim time of the rendered state. Deterministic for ``seed``.
    ``last_truth`` is the renderer's (what the last frame drew)."""

    def __init__(self, rig: RigParams, state_fn: Callable[[], tuple[np.ndarray, float]],
                 cameras: tuple[PinholeCamera, PinholeCamera] | None = None,
                 seed: int = 0) -> None:
        self.rig = rig
        self.renderer = StereoRenderer(rig, cameras, seed)
        self._state_fn = state_fn
        self._delayed = StateDelay(rig.camera.latency_s)
        self._index = 0
        self._closed = False

    @property
    def last_truth(self):
        return self.renderer.last_truth

    def render(self, rotations: np.ndarray) -> np.ndarray:
        """The side-by-side image of ``rotations`` (no latency, no frame counted)."""
        return self.renderer.render(rotations)

    def grab(self, timeout_s: float = 0.0) -> Frame | None:
        if self._closed:
            raise CameraFault("sim stereo camera is closed")
        rot, t = self._state_fn()
        rot = np.array(rot, dtype=float)
        t = float(t)
        if not math.isfinite(t):
            raise CameraFault(f"sim stereo camera: state time {t!r} is not finite")
        rot_r, t_r = self._delayed(rot, t)
        try:
            img = self.renderer.render(rot_r)
        except ValueError as exc:
            raise CameraFault(f"sim stereo camera: {exc}") from exc
        frame = Frame(img, t_r, self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        self._closed = True


class PairedCamera:
    """Two cameras as one: each ``grab`` returns a side-by-side Frame of one frame of each.

    Each view's newest frame is held until it is paired. Two frames pair when their
    timestamps are at most ``max_skew_s`` apart (both views' timestamps must be on one clock:
    two live devices, on the host's, or two recordings, index / fps); otherwise the older is
    dropped and that view's next frame awaited, within the call's ``timeout_s`` (``refused``
    counts the frames so dropped). The pair's timestamp is the later of the two (its
    ``rig_time_s`` too, when both have one), its index the pairs given so far.

    Faults (CameraFault, naming the camera): a view's own fault (an OpenCVCamera silent past
    its ``dead_after_s``), a view that gives no frame for ``dead_after_s`` of ``clock`` while
    the other delivers, views whose sizes differ, or a view not of ``view_size`` (W, H) when
    given (the calibration's). ``grab`` returns None when no pair came in time: the loop's
    camera-silence rule judges that.
    """

    def __init__(self, camera_a: Camera, camera_b: Camera, max_skew_s: float, *,
                 view_size: tuple[int, int] | None = None, dead_after_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (isinstance(max_skew_s, int | float) and math.isfinite(max_skew_s)
                and max_skew_s > 0):
            raise ValueError(f"max_skew_s must be positive, got {max_skew_s!r}")
        if not (math.isfinite(dead_after_s) and dead_after_s > 0):
            raise ValueError(f"dead_after_s must be positive, got {dead_after_s!r}")
        self.cameras = (camera_a, camera_b)
        self.max_skew_s = float(max_skew_s)
        self.view_size = None if view_size is None else (int(view_size[0]), int(view_size[1]))
        self.dead_after_s = float(dead_after_s)
        self._clock = clock
        now = clock()
        self._held: list[Frame | None] = [None, None]
        self._last_frame = [now, now]
        self._index = 0
        self.refused = 0
        self.last_skew_s = math.nan
        self._closed = False

    def _fetch(self, v: int, timeout_s: float) -> Frame | None:
        try:
            f = self.cameras[v].grab(timeout_s)
        except CameraFault as exc:
            raise CameraFault(f"camera {v + 1}: {exc}") from exc
        now = self._clock()
        if f is None:
            other = 1 - v
            silent = now - self._last_frame[v]
            if silent > self.dead_after_s and self._last_frame[other] > self._last_frame[v]:
                raise CameraFault(f"camera {v + 1}: no frame for {silent:.1f} s while camera "
                                  f"{other + 1} delivers")
            return None
        img = f.image
        if not (isinstance(img, np.ndarray) and img.ndim == 3 and img.shape[2] == 3
                and img.dtype == np.uint8):
            raise CameraFault(f"camera {v + 1}: frame is not a BGR uint8 (H, W, 3) image")
        h, w = img.shape[:2]
        if self.view_size is not None and (w, h) != self.view_size:
            raise CameraFault(f"camera {v + 1}: its frames are {w}x{h} px, the calibration's "
                              f"{self.view_size[0]}x{self.view_size[1]}")
        self._last_frame[v] = now
        return f

    def grab(self, timeout_s: float) -> Frame | None:
        if self._closed:
            raise CameraFault("paired camera is closed")
        deadline = self._clock() + max(0.0, timeout_s)
        while True:
            for v in (0, 1):
                if self._held[v] is None:
                    f = self._fetch(v, max(0.0, deadline - self._clock()))
                    if f is None:
                        return None
                    self._held[v] = f
            a, b = self._held
            assert a is not None and b is not None
            if a.image.shape != b.image.shape:
                raise CameraFault(f"the views differ in size: camera 1 {a.image.shape[1]}x"
                                  f"{a.image.shape[0]}, camera 2 {b.image.shape[1]}x"
                                  f"{b.image.shape[0]} px; a stereo frame needs two of one "
                                  "size")
            skew = a.timestamp_s - b.timestamp_s
            if not math.isfinite(skew):
                raise CameraFault("a view's timestamp is not finite")
            if abs(skew) <= self.max_skew_s:
                self._held = [None, None]
                self.last_skew_s = abs(skew)
                return self._pair(a, b)
            # Too far apart: the older frame can have no partner any more; await that
            # view's next.
            self._held[0 if skew < 0 else 1] = None
            self.refused += 1

    def _pair(self, a: Frame, b: Frame) -> Frame:
        h, w = a.image.shape[:2]
        img = np.empty((h, 2 * w, 3), np.uint8)
        img[:, :w] = a.image
        img[:, w:] = b.image
        rig_t = None
        if a.rig_time_s is not None and b.rig_time_s is not None:
            rig_t = max(a.rig_time_s, b.rig_time_s)
        frame = Frame(img, max(a.timestamp_s, b.timestamp_s), self._index, rig_t)
        self._index += 1
        return frame

    def close(self) -> None:
        self._closed = True
        errors = []
        for v, cam in enumerate(self.cameras):
            try:
                cam.close()
            except Exception as exc:  # noqa: BLE001 - close both, report after
                errors.append(f"camera {v + 1}: {exc}")
        if errors:
            raise CameraFault("; ".join(errors))


def open_stereo_camera(rig: RigParams,
                       state_fn: Callable[[], tuple[np.ndarray, float]] | None = None, *,
                       open_view: Callable[[str], Camera] | None = None,
                       cameras: tuple[PinholeCamera, PinholeCamera] | None = None,
                       seed: int | None = None) -> Camera:
    """The rig's stereo camera from its ``[stereo]`` table (a sim rig without one: the sim).

    Sources "sim": a SimStereoCamera of the plant's ``state_fn`` (its views drawn by the sim's
    own pair unless ``cameras`` say otherwise; ``seed`` default ``camera.seed``). Otherwise a
    PairedCamera of ``open_view(source)`` per source (the caller's opener: a device index, a
    URL or a video file, e.g. core/devices/camera.py's open_camera on the rig with that
    source), each view held to ``cameras``' size when given (the calibration's), frames
    paired within ``max_skew_s``. A view that cannot be opened closes the other."""
    st = rig.stereo
    if st is None:
        if rig.kind != "sim":
            raise RigError("stereo: a hardware rig's two cameras need a [stereo] table "
                           "(sources, calibration, max_skew_s)")
        st = StereoParams()
    if st.simulated:
        if state_fn is None:
            raise ValueError("the sim stereo camera needs the 3D plant's state_fn")
        return SimStereoCamera(rig, state_fn, cameras,
                               rig.camera.seed if seed is None else seed)
    if open_view is None:
        raise ValueError("a stereo rig's devices need open_view(source) -> Camera")
    first = open_view(st.sources[0])
    try:
        second = open_view(st.sources[1])
    except BaseException:
        first.close()
        raise
    size = None if cameras is None else (cameras[0].width_px, cameras[0].height_px)
    return PairedCamera(first, second, st.max_skew_s, view_size=size)
