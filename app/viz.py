"""The viser 3D view: display only (viser has no authentication, so no control goes through it).

A thread of its own reads the newest published snapshot at ``rate_hz`` and applies each update
inside ``server.atomic()`` so a client shows it at once. It never calls into the loop: the loop
cannot wait for it. While a trial runs it records the scene with viser's serializer and writes
``trial_<id>.viser`` next to the database when the trial ends (GET /api/trials/{id}/replay).

Scene frame: the arm's plane is the world x-z plane; rod y -> world x, rod z (down) -> world -z,
the clamp at height ``CLAMP_HEIGHT_M`` above the grid.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from core.estimation import grid_from_markers
from core.kinematics import centreline

__all__ = ["SceneView", "to_world"]

log = logging.getLogger("softarm.viz")

CLAMP_HEIGHT_M = 0.35
PLAYBACK_IDLE_S = 300.0


def to_world(points_yz: np.ndarray) -> np.ndarray:
    """Rod-frame (k, 2) points (y, z down) -> world (k, 3)."""
    p = np.asarray(points_yz, dtype=float).reshape(-1, 2)
    return np.column_stack([p[:, 0], np.zeros(len(p)), CLAMP_HEIGHT_M - p[:, 1]])


def _segments(points: np.ndarray) -> np.ndarray:
    return np.stack([points[:-1], points[1:]], axis=1).astype(np.float32)


def _pressure_colour(fraction: float) -> tuple[int, int, int]:
    f = float(np.clip(fraction, 0.0, 1.0))
    return (int(120 + 135 * f), int(120 * (1 - f)), int(120 * (1 - f)))


class SceneView:
    def __init__(self, lab: Any, host: str = "127.0.0.1", port: int = 8080,
                 rate_hz: float = 15.0) -> None:
        import viser

        self.lab = lab
        self.period_s = 1.0 / rate_hz
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        # Display only: no controls live in viser, so its panel starts minimised, out of the
        # way of the scene when embedded in the dashboard.
        self.server.gui.configure_theme(control_width="small", show_share_button=False,
                                        show_logo=False)
        self.server.gui.main_panel.minimize()
        # Face the arm's plane (world x-z, the rod frame's y and -z) from the front.
        centre = (0.0, 0.0, CLAMP_HEIGHT_M - 0.15)
        self.server.initial_camera.position = (0.0, -0.5, centre[2] + 0.02)
        self.server.initial_camera.look_at = centre
        self.port = self.server.get_port()
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        self.url = f"http://{shown}:{self.port}/"
        grid = lab.rig_params.grid
        self._n = lab.rig_params.grid.n_nodes
        self._grid = lab.rig.grid
        self._offsets = {m.side: m.offset_m for m in lab.rig_params.muscles}
        self._p_max = max(lab.rig_params.max_pressures_pa)
        self._m = len(grid.marker_s_m)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="softarm-viser", daemon=True)
        self._recording: tuple[int, Any] | None = None
        self._last_t = time.monotonic()
        self.updates = 0
        # Playback (app/playback.py): a recorded instant shown instead of the live arm, until
        # cleared, a trial starts, or PLAYBACK_IDLE_S pass without a new instant.
        self._playback: tuple[int, dict, float] | None = None
        self._playback_version = 0
        self.playback_drawn = 0  # the version of the last instant drawn (tests wait on it)
        self._build()

    def _build(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        sc.add_grid("/ground", width=0.6, height=0.6, cell_size=0.05)
        sc.add_box("/clamp", color=(60, 60, 70), dimensions=(0.06, 0.04, 0.02),
                   position=(0.0, 0.0, CLAMP_HEIGHT_M + 0.01))
        straight = to_world(np.column_stack([np.zeros(self._n + 1),
                                             np.linspace(0, self._grid.length_m, self._n + 1)]))
        seg = _segments(straight)
        self.backbone = sc.add_line_segments("/arm/backbone", seg, (230, 230, 230),
                                             thickness=0.012)
        self.ghost = sc.add_line_segments("/arm/target", seg, (80, 200, 120), thickness=0.006,
                                          visible=False)
        self.muscles = {side: sc.add_line_segments(f"/arm/muscle{1 if side > 0 else 2}", seg,
                                                   _pressure_colour(0.0), thickness=0.006)
                        for side in (1, -1)}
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
                        self.update(pb[1])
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
        if tid is not None and self._recording is None:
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
    def update(self, snap: dict) -> None:
        now = time.monotonic()
        if self._recording is not None:
            self._recording[1].insert_sleep(max(now - self._last_t, 0.0))
        self._last_t = now
        with self.server.atomic():
            points = snap.get("points_m")
            if points:
                rod = np.asarray(points, dtype=float)
                world = to_world(rod)
                self.backbone.points = _segments(world)
                theta = np.arctan2(np.diff(rod[:, 0]), np.diff(rod[:, 1]))
                normal = np.column_stack([np.cos(theta), -np.sin(theta)])
                mid = 0.5 * (rod[:-1] + rod[1:])
                cmd = snap.get("command_kpa") or [0.0, 0.0]
                for k, side in enumerate((1, -1)):
                    off = mid + side * self._offsets[side] * normal
                    self.muscles[side].points = _segments(to_world(off))
                    self.muscles[side].colors = np.tile(
                        np.array(_pressure_colour(1e3 * (cmd[k] or 0.0) / self._p_max),
                                 np.uint8), (len(mid), 2, 1))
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
