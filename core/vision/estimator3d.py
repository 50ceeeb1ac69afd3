"""StereoStateEstimator: one side-by-side stereo Frame -> a 3D StateEstimate (issue 38).

A stereo frame is one ``Frame`` whose image holds the two views side by side: camera 1's view
on the left, camera 2's on the right, each W x H, the frame 2W x H (core/devices/stereo.py
makes them). Everything downstream of a camera (the loop's shared-memory frame block, the
frame store, the dashboard's stream) carries both views unchanged.

Pipeline: the frame's shape checked against the cameras' size, split into its two views,
``StereoEstimator`` (core/vision/stereo.py: markers identified in each view, triangulated,
their tangents from the spline through them), then the estimate in the loop's terms:

- a frame per marker, ``rotations_markers`` (m, 3, 3): the clamp's frame carried along the
  triangulated tangents by parallel transport, each step the minimal rotation taking one
  tangent onto the next (the clamp's tangent before marker 1). Its third column is the
  triangulated tangent exactly. **Twist is not observed**: the markers' centres (and the ball
  markers' look) carry no roll about the tangent (docs/markers.md, "Two cameras"), so these
  frames are the twist-free ones along the measured centreline, not the rod's own. The 3D
  controller (core/controller3d.py) estimates twist in its model but applies no command to it;
  what the loop reads from these frames is their bend;
- the frames on the controller's grid, ``rotations_grid`` (n, 3, 3): geodesic interpolation
  on SO(3) from the clamp's frame (s = 0) through the marker frames, held beyond the last
  marker (core.experiments3d.estimate_rotations' rule: core.rod3d.slerp_profile);
- ``theta_markers_rad`` / ``theta_grid_rad``: each frame's bend angle from the clamp's tangent
  (core.estimation.bend_angles), what the planar plots and records show;
- ``points_m`` and ``confidence`` as the StereoEstimate's (a marker identified in one view
  only, placed on the other's outline or filled in, has half or a quarter of the confidence);
  ``found`` the fewer of the two views' identified markers (each by a blob of its own: an
  estimate whose rod is edge-on to one camera is valid with few found there);
  ``markers`` both views' identified centres (camera 2's x shifted by W, so an overlay drawn
  on the side-by-side image lands on them), ``index`` the marker's number from the clamp
  (``StereoEstimate.identified``: a view may skip one), ``angle_rad`` the image angle of the
  estimated tangent's projection in that view (NaN where not triangulated): the estimate
  drawn back, not a measured axis.

Markers triangulated by only the first k of m (``vision.min_markers`` < m lets a view lose
its last ones) keep NaN points and zero confidence beyond k, and their frames hold the k-th
(the grid's rule beyond the last marker). An estimate is invalid (``StateEstimate.invalid``,
the reason naming the camera where one is to blame) for a frame of the wrong shape or type, a
view with too few markers (neither view's walk reaching ``vision.min_markers``, or the other
view not showing the rod's markers up to it), more than two markers filled in, or identities
that disagree between the views (core/vision/stereo.py, step 3).
"""

from __future__ import annotations

import math

import numpy as np

from core.estimation import MarkerObservation, StateEstimate, bend_angles
from core.kinematics import Grid, make_grid
from core.params import RigError, RigParams
from core.rod3d import planar_rotations, slerp_profile, transport_frames
from core.vision.estimator import validate_image
from core.vision.render3d import sim_camera_pair
from core.vision.stereo import StereoEstimate, StereoEstimator
from core.vision.stereo_calibrate import StereoCalibration, StereoCalibrationError
from core.vision.stereo_camera import PinholeCamera

__all__ = ["StereoStateEstimator", "split_views",
           "stereo_cameras", "view_size"]


def view_size(cameras: tuple[PinholeCamera, PinholeCamera]) -> tuple[int, int]:
    """(W, H) of each view of the pair; ValueError when the two cameras' sizes differ (a
    side-by-side frame needs two views of one size)."""
    a, b = cameras
    if (a.width_px, a.height_px) != (b.width_px, b.height_px):
        raise ValueError(f"the two cameras' images differ in size: camera 1 {a.width_px}x"
                         f"{a.height_px}, camera 2 {b.width_px}x{b.height_px} px; a stereo "
                         "frame holds two views of one size side by side")
    return a.width_px, a.height_px


def split_views(image: np.ndarray, width_px: int, height_px: int
                ) -> tuple[np.ndarray, np.ndarray] | str:
    """(view 1, view 2) of a side-by-side stereo image (views, not copies), or why not."""
    why = validate_image(image)
    if why is not None:
        return f"bad frame: {why}"
    h, w = image.shape[:2]
    if (w, h) != (2 * width_px, height_px):
        return (f"stereo frame is {w}x{h} px, expected {2 * width_px}x{height_px}: the two "
                f"cameras' {width_px}x{height_px} views side by side (camera 1 left, camera 2 "
                "right)")
    return image[:, :width_px], image[:, width_px:]


def stereo_cameras(rig: RigParams) -> tuple[PinholeCamera, PinholeCamera]:
    """The rig's calibrated pair: ``[stereo] calibration`` loaded (StereoCalibration.load),
    else the sim's own pair (render3d.sim_camera_pair) on a sim rig. RigError when a
    hardware rig has no calibration or the file is not one."""
    st = rig.stereo
    if st is not None and st.calibration:
        try:
            return StereoCalibration.load(st.calibration).cameras
        except StereoCalibrationError as exc:
            raise RigError(f"stereo.calibration: {exc}") from exc
    if rig.kind == "sim":
        return sim_camera_pair(rig)
    raise RigError("stereo.calibration: a hardware rig's two cameras need their calibration "
                   "(the JSON file StereoCalibration.save writes), none is given")


class StereoStateEstimator:
    """A 3D rig's estimator in the planar one's contract: ``estimate(frame) -> StateEstimate``.

    ``cameras`` are the pair the views come from (``stereo_cameras(rig)``: the calibration,
    or the sim's truth), camera 1 the frame's left half; ``grid`` the controller's
    (``make_grid(rig)`` unless given). Keeps no state between frames (no tracking), so a
    frame's estimate is its own; ``reset`` is the planar estimator's, for the loop.
    """

    def __init__(self, rig: RigParams, cameras: tuple[PinholeCamera, PinholeCamera],
                 grid: Grid | None = None, **stereo_options) -> None:
        if len(cameras) != 2:
            raise ValueError(f"need two cameras, got {len(cameras)}")
        self.rig = rig
        self.cameras = (cameras[0], cameras[1])
        self.width_px, self.height_px = view_size(self.cameras)
        self.grid = grid if grid is not None else make_grid(rig)
        self.stereo = StereoEstimator(rig, self.cameras, **stereo_options)
        self.n_markers = self.stereo.n_markers
        if self.grid.marker_s_m.shape != self.stereo.s_m.shape or not np.allclose(
                self.grid.marker_s_m, self.stereo.s_m):
            raise ValueError("the grid's markers are not the rig's")
        self.clamp_rotation = planar_rotations(rig.rod.clamp_angle_rad)
        self.clamp_tangent = self.clamp_rotation[:, 2]
        self._knots_s = np.concatenate([[0.0], self.grid.marker_s_m])
        self._query_s = np.minimum(self.grid.s_nodes, self._knots_s[-1])
        self.last_stereo: StereoEstimate | None = None

    @classmethod
    def for_rig(cls, rig: RigParams, grid: Grid | None = None) -> StereoStateEstimator:
        """The estimator of ``rig``'s own pair (``stereo_cameras``)."""
        return cls(rig, stereo_cameras(rig), grid)

    def reset(self) -> None:
        """Nothing to forget (no track); the planar estimator's call, for the loop."""

    def _observations(self, st: StereoEstimate) -> tuple[MarkerObservation, ...]:
        out: list[MarkerObservation] = []
        for view, (cam, centres) in enumerate(zip(self.cameras, st.centres_px, strict=False)):
            shift = view * self.width_px
            index = st.identified[view] if len(st.identified) > view else \
                np.arange(len(centres))
            angles = np.full(len(centres), np.nan)
            # The marker's image radius at its triangulated depth (the detector's expected
            # one where not triangulated): the blobs' own are not kept by the StereoEstimate.
            radii = np.full(len(centres), self.stereo._radius_px[view])
            if st.points_m is not None and len(centres):
                p, t = st.points_m[index], st.tangents[index]
                ok = np.all(np.isfinite(p), axis=1)
                if ok.any():
                    c = cam.project(p[ok])
                    d = cam.project(p[ok] + 1e-3 * t[ok]) - c
                    angles[ok] = np.arctan2(d[:, 0], d[:, 1])
                z = cam.depth_m(p)
                with np.errstate(invalid="ignore", divide="ignore"):
                    r = cam.focal_px * self.stereo.marker_radius_m / z
                radii = np.where(np.isfinite(r) & (r > 0), r, radii)
            for i, (x, y) in enumerate(centres):
                out.append(MarkerObservation(float(x) + shift, float(y), float(angles[i]),
                                             float(radii[i]), int(index[i])))
        return tuple(out)

    def estimate(self, frame: object) -> StateEstimate:
        """The StateEstimate of one side-by-side stereo Frame (anything with .image and
        .timestamp_s)."""
        ts = getattr(frame, "timestamp_s", math.nan)
        try:
            ts = float(ts)
        except (TypeError, ValueError):
            ts = math.nan
        views = split_views(getattr(frame, "image", None), self.width_px, self.height_px)
        if isinstance(views, str):
            self.last_stereo = None
            return StateEstimate.invalid(views, 0, ts)
        st = self.stereo.estimate(views, ts)
        self.last_stereo = st
        obs = self._observations(st)
        found = min(st.found) if len(st.found) == 2 else 0
        if not st.valid:
            return StateEstimate.invalid(st.reason or "stereo estimate invalid", found, ts, obs)
        assert st.tangents is not None and st.points_m is not None
        k = int(np.sum(np.all(np.isfinite(st.tangents), axis=1)))
        frames = transport_frames(self.clamp_rotation, st.tangents[:k])
        markers = np.concatenate([frames, np.broadcast_to(frames[-1], (self.n_markers - k,
                                                                       3, 3))])
        knots = np.concatenate([self.clamp_rotation[None], markers])
        grid_rot = slerp_profile(self._knots_s, knots, self._query_s)
        return StateEstimate(
            True, None, found, ts,
            theta_markers_rad=bend_angles(markers, self.clamp_tangent),
            theta_grid_rad=bend_angles(grid_rot, self.clamp_tangent),
            markers=obs, rotations_markers=markers, rotations_grid=grid_rot,
            points_m=st.points_m, confidence=st.confidence)
