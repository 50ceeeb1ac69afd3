"""The viser 3D view: display only (viser has no authentication, so no control goes through it).

A thread of its own reads the newest published snapshot at ``rate_hz`` and applies each update
inside ``server.atomic()`` so a client shows it at once. It never calls into the loop: the loop
cannot wait for it. While a trial runs it records the scene with viser's serializer and writes
``trial_<id>.viser`` next to the database when the trial ends (GET /api/trials/{id}/replay).

Scene frame: the arm's plane is the world x-z plane; rod y -> world x, rod z (down) -> world -z,
the clamp at height ``CLAMP_HEIGHT_M`` above the grid.

Each of the rig's N muscles is a line along its own span (span_start_m..span_end_m) at its
offset on its side, in its own colour (``MUSCLE_COLOURS``, the dashboard's static/js/muscles.js
list): pale when vented, full at its maximum pressure.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from typing import Any

import numpy as np

from core.estimation import grid_from_markers
from core.kinematics import centreline

__all__ = ["MUSCLE_COLOURS", "TARGET_COLOUR", "SceneView", "hex_rgb", "muscle_colour",
           "muscle_polyline", "muscle_polyline3d", "to_world", "to_world3d", "viser_rgb"]

log = logging.getLogger("softarm.viz")

CLAMP_HEIGHT_M = 0.35
PLAYBACK_IDLE_S = 300.0
FOV_DEG = 40.0  # the embedded view's vertical field of view: little perspective on the plane
# One colour per muscle in channel order, as static/js/muscles.js MUSCLE_COLOURS (checked by
# tests/server/test_viz.py), so a muscle looks the same in the plots, the sliders and here.
MUSCLE_COLOURS = ("#1f77b4", "#d9711c", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf",
                  "#bcbd22")
# The target ghost: a colour no muscle has (it was green, beside muscle 3's green), the same as
# static/js/muscles.js TARGET_COLOUR in the dashboard's charts, preview and legend.
TARGET_COLOUR = "#222222"
BACKBONE_COLOUR = "#8c8c8c"  # the rod estimate (the dashboard's legend says so)
_VENTED_GREY = np.array([185.0, 185.0, 185.0])
_VENTED_TINT = 0.35  # how much of its colour a vented muscle keeps


def to_world(points_yz: np.ndarray) -> np.ndarray:
    """Rod-frame (k, 2) points (y, z down) -> world (k, 3)."""
    p = np.asarray(points_yz, dtype=float).reshape(-1, 2)
    return np.column_stack([p[:, 0], np.zeros(len(p)), CLAMP_HEIGHT_M - p[:, 1]])


def to_world3d(points_xyz: np.ndarray) -> np.ndarray:
    """A 3D rig's rod-frame (k, 3) points (x, y, z down; core/rod3d.py) -> world (k, 3): rod y
    -> world x and rod z -> world -z as ``to_world``, rod x -> world y (a proper rotation)."""
    p = np.asarray(points_xyz, dtype=float).reshape(-1, 3)
    return np.column_stack([p[:, 1], p[:, 0], CLAMP_HEIGHT_M - p[:, 2]])


def muscle_polyline3d(rod_xyz: np.ndarray, length_m: float, span_start_m: float,
                      span_end_m: float, angle_rad: float, offset_m: float,
                      n_segments: int) -> np.ndarray:
    """A 3D rig's muscle line in the rod frame, (n_segments + 1, 3): the centreline plus
    ``offset_m`` along (cos phi, sin phi) of a frame carried from the clamp's by parallel
    transport along the polyline's tangents. The snapshot carries points, not frames, so the
    rod's twist is not drawn (the controller applies none: core/controller3d.py)."""
    rod = np.asarray(rod_xyz, dtype=float).reshape(-1, 3)
    tang = np.diff(rod, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    e1 = np.empty_like(tang)
    a = np.array([1.0, 0.0, 0.0])  # the clamp's body axis 1 (core/rod3d.py: R = I hanging)
    t_prev = np.array([0.0, 0.0, 1.0])
    for k, t in enumerate(tang):
        # Rotate a by the turn from t_prev to t (Rodrigues), then keep it normal to t.
        axis = np.cross(t_prev, t)
        sn, cs = np.linalg.norm(axis), float(np.dot(t_prev, t))
        if sn > 1e-12:
            u = axis / sn
            a = a * cs + np.cross(u, a) * sn + u * np.dot(u, a) * (1 - cs)
        a = a - np.dot(a, t) * t
        a /= max(np.linalg.norm(a), 1e-12)
        e1[k], t_prev = a, t
    e2 = np.cross(tang, e1)
    offsets = offset_m * (np.cos(angle_rad) * e1 + np.sin(angle_rad) * e2)
    s_nodes = np.linspace(0.0, length_m, len(rod))
    s_mid = 0.5 * (s_nodes[:-1] + s_nodes[1:])
    s = np.linspace(span_start_m, min(span_end_m, length_m), n_segments + 1)
    centre = np.stack([np.interp(s, s_nodes, rod[:, i]) for i in range(3)], axis=-1)
    off = np.stack([np.interp(s, s_mid, offsets[:, i]) for i in range(3)], axis=-1)
    return centre + off


def _segments(points: np.ndarray) -> np.ndarray:
    return np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)


def hex_rgb(hex_: str) -> tuple[int, int, int]:
    return tuple(int(hex_[k:k + 2], 16) for k in (1, 3, 5))  # type: ignore[return-value]


def muscle_colour(index: int, fraction: float) -> tuple[int, int, int]:
    """Muscle ``index``'s RGB at ``fraction`` of its maximum pressure: its colour mixed with grey,
    ``_VENTED_TINT`` of it when vented, all of it at the maximum (clipped to [0, 1])."""
    hex_ = MUSCLE_COLOURS[index % len(MUSCLE_COLOURS)]
    full = np.array([int(hex_[k:k + 2], 16) for k in (1, 3, 5)], dtype=float)
    f = float(np.clip(fraction if np.isfinite(fraction) else 0.0, 0.0, 1.0))
    w = _VENTED_TINT + (1.0 - _VENTED_TINT) * f
    rgb = np.rint(w * full + (1.0 - w) * _VENTED_GREY)
    return (int(rgb[0]), int(rgb[1]), int(rgb[2]))


def viser_rgb(srgb: tuple[int, int, int]) -> tuple[int, int, int]:
    """The 0-255 values to give viser's line segments so they show as ``srgb`` does on the
    dashboard: viser passes them to three.js as linear vertex colours (value / 255) and the
    renderer encodes its output as sRGB, so an sRGB colour given as is shows paler."""
    c = np.asarray(srgb, dtype=float) / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    rgb = np.rint(255.0 * linear)
    return (int(rgb[0]), int(rgb[1]), int(rgb[2]))


def _segments_along(span_m: float, length_m: float, n_segments: int) -> int:
    """Segments to draw a span with: the rod's resolution, at least one."""
    return max(1, int(round(n_segments * span_m / length_m)))


def muscle_polyline(rod_yz: np.ndarray, length_m: float, span_start_m: float,
                    span_end_m: float, side_offset_m: float, n_segments: int) -> np.ndarray:
    """A muscle's line in the rod frame: (n_segments + 1, 2) points (y, z down) along
    s in [span_start_m, span_end_m], ``side_offset_m`` (side * offset) along the rod's normal.

    ``rod_yz`` is the centreline, (k, 2) points evenly spaced in s from 0 to ``length_m``. The
    normal at s is (cos θ, -sin θ), θ the tangent's angle from hanging straight down (+z), so
    a positive offset lies on the +y side of the straight rod.
    """
    rod = np.asarray(rod_yz, dtype=float).reshape(-1, 2)
    s_nodes = np.linspace(0.0, length_m, len(rod))
    s = np.linspace(span_start_m, min(span_end_m, length_m), n_segments + 1)
    y = np.interp(s, s_nodes, rod[:, 0])
    z = np.interp(s, s_nodes, rod[:, 1])
    theta_mid = np.arctan2(np.diff(rod[:, 0]), np.diff(rod[:, 1]))
    # Interpolate the tangent angle unwrapped, so a coiled rod's normal does not flip.
    theta = np.interp(s, 0.5 * (s_nodes[:-1] + s_nodes[1:]), np.unwrap(theta_mid))
    normal = np.column_stack([np.cos(theta), -np.sin(theta)])
    return np.column_stack([y, z]) + side_offset_m * normal


class SceneView:
    def __init__(self, lab: Any, host: str = "127.0.0.1", port: int = 8080,
                 rate_hz: float = 15.0, record: bool = True) -> None:
        import viser

        self.lab = lab
        self.period_s = 1.0 / rate_hz
        # Each trial's scene recorded for its 3D replay (settings.viser_replays).
        self.record = record
        # viser prints a box of its own URLs (and "Server stopped") whatever ``verbose`` says;
        # `softarm serve` prints the 3D view's URL itself, once.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        # Display only: no controls live in viser, so its panel starts minimised, floated at
        # the top right: the dashboard's iframe crops that corner and the top-left one (viser's
        # notices) out of sight (static/style.css, .viser-scene), so neither covers the arm.
        self.server.gui.configure_theme(control_width="small", show_share_button=False,
                                        show_logo=False)
        self.server.gui.main_panel.float(x=-12, y=12)
        self.server.gui.main_panel.minimize()
        self._frame_camera(lab.rig.grid.length_m)
        self.port = self.server.get_port()
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        self.url = f"http://{shown}:{self.port}/"
        grid = lab.rig_params.grid
        self._n = lab.rig_params.grid.n_nodes
        self._grid = lab.rig.grid
        self._muscle_params = tuple(lab.rig_params.muscles)
        self._channel_max_pa = lab.rig_params.max_pressures_pa  # full colour at the limit
        self._m = len(grid.marker_s_m)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="softarm-viser", daemon=True)
        self._recording: tuple[int, Any] | None = None
        self._last_t = time.monotonic()
        self.updates = 0
        # Playback (app/server/records/playback.py): a recorded instant shown instead of the live
        # arm, until
        # cleared, a trial starts, or PLAYBACK_IDLE_S pass without a new instant.
        self._playback: tuple[int, dict, float] | None = None
        self._playback_version = 0
        self.playback_drawn = 0  # the version of the last instant drawn (tests wait on it)
        self._build()

    def _frame_camera(self, length_m: float) -> None:
        """Face the arm's plane (world x-z, the rod frame's y and -z) from the front, framing
        its whole height: from above the clamp (an arm curled up past it at full pressure)
        down to the tip hanging straight, centred. viser's default 75 degree view from 0.5 m
        left the arm small in the top half of the embedded view, over a wide floor grid."""
        fov = np.deg2rad(FOV_DEG)
        top = CLAMP_HEIGHT_M + 0.08
        bottom = CLAMP_HEIGHT_M - length_m - 0.03
        centre = (0.0, 0.0, 0.5 * (top + bottom))
        distance = 0.5 * (top - bottom) / np.tan(0.5 * fov)
        cam = self.server.initial_camera
        cam.fov = float(fov)
        cam.position = (0.0, -float(distance), centre[2])
        cam.look_at = centre

    def _build(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        sc.add_grid("/ground", width=0.6, height=0.6, cell_size=0.05)
        sc.add_box("/clamp", color=(60, 60, 70), dimensions=(0.06, 0.04, 0.02),
                   position=(0.0, 0.0, CLAMP_HEIGHT_M + 0.01))
        straight_rod = np.column_stack([np.zeros(self._n + 1),
                                        np.linspace(0, self._grid.length_m, self._n + 1)])
        seg = _segments(to_world(straight_rod))
        # Mid grey: the old near-white backbone vanished on viser's white background.
        self.backbone = sc.add_line_segments("/arm/backbone", seg,
                                             viser_rgb(hex_rgb(BACKBONE_COLOUR)),
                                             thickness=0.012)
        self.ghost = sc.add_line_segments("/arm/target", seg, viser_rgb(hex_rgb(TARGET_COLOUR)),
                                          thickness=0.006, visible=False)
        # One line per muscle, in channel order (the two-muscle arm's /arm/muscle1 and 2).
        self.muscles = []
        self._muscle_segments = []
        for i, m in enumerate(self._muscle_params):
            k = _segments_along(m.span_end_m - m.span_start_m, self._grid.length_m, self._n)
            line = muscle_polyline(straight_rod, self._grid.length_m, m.span_start_m,
                                   m.span_end_m, m.side * m.offset_m, k)
            self._muscle_segments.append(k)
            self.muscles.append(sc.add_line_segments(
                f"/arm/muscle{i + 1}", _segments(to_world(line)),
                viser_rgb(muscle_colour(i, 0.0)), thickness=0.006))
        wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (self._m, 1))
        pos = to_world(np.zeros((self._m, 2)))
        self.markers = sc.add_batched_axes("/arm/markers", wxyz, pos, axes_length=0.015,
                                           axes_radius=0.0015)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(3.0)
        self._finish_recording()
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
        except Exception:  # noqa: BLE001
            log.exception("viser stop failed")

    def show_playback(self, snap: dict | None) -> None:
        """Show a recorded instant (a snapshot-shaped dict: points_m, theta_markers_rad,
        target_markers_rad, command_kpa), or None to go back to the live arm."""
        self._playback_version += 1
        self._playback = None if snap is None else (self._playback_version, snap,
                                                    time.monotonic())

    @property
    def showing_playback(self) -> bool:
        return self._playback is not None

    def _playback_snap(self, live: dict | None) -> tuple[int, dict] | None:
        pb = self._playback
        if pb is None:
            return None
        if (live is not None and live.get("trial")) or \
                time.monotonic() - pb[2] > PLAYBACK_IDLE_S:
            self._playback = None  # the live arm wins while a trial runs
            return None
        return pb[0], pb[1]

    def _run(self) -> None:
        last_seq = -1
        last_playback = -1
        while not self._stop.wait(self.period_s):
            snap = self.lab.hub.latest
            try:
                pb = self._playback_snap(snap)
                if pb is not None:
                    if pb[0] != last_playback:
                        last_playback = pb[0]
                        self.update(pb[1], playback=True)
                        self.playback_drawn = pb[0]
                    last_seq = -1  # back to live: redraw at once
                    continue
                last_playback = -1
                if snap is None or snap.get("seq") == last_seq:
                    continue
                last_seq = snap["seq"]
                self._track_recording(snap)
                self.update(snap)
            except Exception:  # noqa: BLE001 - the view must not die of one bad snapshot
                log.exception("viser update failed")

    # -- recording ---------------------------------------------------------------------------
    def _track_recording(self, snap: dict) -> None:
        trial = snap.get("trial")
        tid = trial["id"] if trial else None
        if self._recording is not None and self._recording[0] != tid:
            self._finish_recording()
        if tid is not None and self._recording is None and self.record:
            self._recording = (tid, self.server.get_scene_serializer())
            self._last_t = time.monotonic()

    def _finish_recording(self) -> None:
        if self._recording is None:
            return
        tid, serializer = self._recording
        self._recording = None
        try:
            data = serializer.serialize()
            path = self.lab.replay_path(tid)
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(data)
            tmp.replace(path)
        except Exception:  # noqa: BLE001
            log.exception("could not write the replay of trial %s", tid)

    # -- one grouped update ------------------------------------------------------------------
    def update(self, snap: dict, playback: bool = False) -> None:
        """Draw one snapshot. Live, a period without an estimate keeps the last shape drawn
        (the estimate is a frame late at most); in playback an instant without one hides the
        arm, which otherwise showed whatever was drawn before (the live arm) at that instant."""
        now = time.monotonic()
        if self._recording is not None:
            self._recording[1].insert_sleep(max(now - self._last_t, 0.0))
        self._last_t = now
        with self.server.atomic():
            if snap.get("points3d_m") is not None or snap.get("target_points3d_m") is not None:
                self._update3d(snap, playback)
                self.updates += 1
                return
            points = snap.get("points_m")
            if playback:
                for line in (self.backbone, *self.muscles, self.markers):
                    line.visible = bool(points)
            if points:
                rod = np.asarray(points, dtype=float)
                world = to_world(rod)
                self.backbone.points = _segments(world)
                cmd = snap.get("command_kpa") or []
                for i, m in enumerate(self._muscle_params):
                    k = self._muscle_segments[i]
                    line = muscle_polyline(rod, self._grid.length_m, m.span_start_m,
                                           m.span_end_m, m.side * m.offset_m, k)
                    self.muscles[i].points = _segments(to_world(line))
                    p_kpa = cmd[i] if i < len(cmd) and cmd[i] is not None else 0.0
                    self.muscles[i].colors = np.tile(
                        np.array(viser_rgb(muscle_colour(i, 1e3 * p_kpa / self._channel_max_pa[i])),
                                 np.uint8),
                        (k, 2, 1))
            theta_m = snap.get("theta_markers_rad")
            if theta_m and points and None not in theta_m:
                s = self._grid.marker_s_m
                th = np.asarray(theta_m, float)
                s_pts = np.linspace(0.0, self._grid.length_m, len(rod))
                rod_pts = np.column_stack([np.interp(s, s_pts, rod[:, 0]),
                                           np.interp(s, s_pts, rod[:, 1])])
                half = -0.5 * th  # rotation about world +y turning the frame with the tangent
                wxyz = np.column_stack([np.cos(half), np.zeros_like(th), np.sin(half),
                                        np.zeros_like(th)])
                self.markers.batched_positions = to_world(rod_pts).astype(np.float32)
                self.markers.batched_wxyzs = wxyz.astype(np.float32)
            target = snap.get("target_markers_rad")
            if target and None not in target:
                tgrid = grid_from_markers(self._grid, np.asarray(target, float))
                self.ghost.points = _segments(to_world(centreline(self._grid, tgrid)))
                self.ghost.visible = True
            else:
                self.ghost.visible = False
        self.updates += 1

    def _update3d(self, snap: dict, playback: bool) -> None:
        """A 3D rig's snapshot (app/loop/snapshot.py's 3D fields): the rod and its muscles
        from ``points3d_m``, the markers at their triangulated centres, the target's ghost."""
        points = snap.get("points3d_m")
        if playback:
            for line in (self.backbone, *self.muscles, self.markers):
                line.visible = bool(points)
        if points:
            rod = np.asarray(points, dtype=float)
            self.backbone.points = _segments(to_world3d(rod))
            cmd = snap.get("command_kpa") or []
            for i, m in enumerate(self._muscle_params):
                k = self._muscle_segments[i]
                line = muscle_polyline3d(rod, self._grid.length_m, m.span_start_m, m.span_end_m,
                                         m.phi_rad, m.offset_m, k)
                self.muscles[i].points = _segments(to_world3d(line))
                p_kpa = cmd[i] if i < len(cmd) and cmd[i] is not None else 0.0
                self.muscles[i].colors = np.tile(
                    np.array(viser_rgb(muscle_colour(i, 1e3 * p_kpa / self._channel_max_pa[i])),
                             np.uint8), (k, 2, 1))
        markers = snap.get("markers3d_m")
        if markers and all(r is not None and None not in r for r in markers):
            self.markers.batched_positions = to_world3d(np.asarray(markers, float)).astype(
                np.float32)
        target = snap.get("target_points3d_m")
        if target:
            self.ghost.points = _segments(to_world3d(np.asarray(target, float)))
            self.ghost.visible = True
        else:
            self.ghost.visible = False
