"""A recorded trial at one instant: the sample at or before ``t_s``, the rod it describes, the
target's ghost and the camera frame taken then (app/server/records/frames.py). The dashboard's
trial view
scrubs through these; the viser scene shows the same instant (SceneView.show_playback).

A 3D trial's instant (issue 38) adds the sample's markers: ``rotvec_markers_rad`` (m rotation
vectors, core/rod3d.py's world frame), ``points_markers_m`` (their centres, m) and
``confidence``, and the target's ``target_rotvec_markers_rad``; a planar instant is as before.

One trial's samples are kept in memory (the last one asked for), so scrubbing at 10 Hz reads
the database once per trial, not once per step.
"""

from __future__ import annotations

import bisect
import json
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlmodel import Session, select

from app.server.records.db import Sample, Trial, vector_of
from app.server.records.frames import FrameRecord, read_index
from app.server.records.three_d import sample_fields
from core.estimation import grid_from_markers
from core.kinematics import centreline
from core.loop import centreline3d
from core.rod3d import so3_exp

__all__ = ["TrialTimeline", "PlaybackCache"]


@dataclass
class TrialTimeline:
    trial_id: int
    status: str
    t_s: list[float]
    samples: list[Sample]
    target: list[float] | None
    frames: list[FrameRecord]
    directory: Path | None = None  # where the frames are
    # A 3D trial's target frames (its record's rotation vectors, issue 38); None when planar.
    target_rotvec: list | None = None
    # ... and its frames on the grid, for its ghost in 3D (None when planar or not recorded).
    target_rotvec_grid: list | None = None

    @property
    def duration_s(self) -> float:
        ends = [self.t_s[-1] if self.t_s else 0.0, self.frames[-1].t_s if self.frames else 0.0]
        return max(ends)

    def frame_at(self, t_s: float) -> FrameRecord | None:
        """The last frame taken at or before t (the first one before it was taken)."""
        if not self.frames:
            return None
        i = bisect.bisect_right([f.t_s for f in self.frames], t_s + 1e-9) - 1
        return self.frames[max(i, 0)]

    def instant(self, t_s: float, grid) -> dict[str, Any]:
        """The trial at t: the sample at or before it, its rod, the target's, the frame."""
        i = max(bisect.bisect_right(self.t_s, t_s + 1e-9) - 1, 0)
        out: dict[str, Any] = {"trial_id": self.trial_id, "t_s": round(float(t_s), 4),
                               "duration_s": self.duration_s,
                               "target_markers_rad": self.target}
        # A tracking trial's target moves: the sample's own is the target at that instant.
        moving = self.samples[i].target_theta_markers_json if self.samples else None
        if moving:
            out["target_markers_rad"] = json.loads(moving)
        if self.target_rotvec is not None:
            out["target_rotvec_markers_rad"] = self.target_rotvec
        frame = self.frame_at(t_s)
        out["frame"] = None if frame is None else frame.n
        out["frame_t_s"] = None if frame is None else frame.t_s
        if not self.samples:
            out.update(k=None, sample_t_s=None, theta_markers_rad=None, points_m=None,
                       command_kpa=None, measured_kpa=None, error_norm=None)
            return out
        s = self.samples[i]
        command = vector_of(s.command_pa_json, 1e-3, 4) or []
        theta = json.loads(s.theta_markers_json) if s.theta_markers_json else None
        points = None
        if theta is not None:
            rod = centreline(grid, grid_from_markers(grid, np.asarray(theta, float)))
            points = [[round(float(y), 5), round(float(z), 5)] for y, z in rod]
        out.update(k=s.k, sample_t_s=s.t_s, theta_markers_rad=theta, points_m=points,
                   command_kpa=command,
                   measured_kpa=vector_of(s.measured_pa_json, 1e-3, 4) or [None] * len(command),
                   error_norm=s.error_norm)
        three = sample_fields(s)  # a 3D sample's markers (nothing for a planar one)
        out.update(three)
        if three.get("points_markers_m"):
            # The viser view's 3D rod (app/server/viz.py, as a live snapshot's ``points3d_m``):
            # the clamp and the markers' triangulated centres (the grid's frames are not
            # recorded); its side view (y, z) for the planar drawing.
            pts = [[0.0, 0.0, 0.0]] + [p for p in three["points_markers_m"] if p is not None]
            out["points3d_m"] = pts
            out["points_m"] = [[p[1], p[2]] for p in pts]
        if self.target_rotvec_grid is not None:
            rot = so3_exp(np.asarray(self.target_rotvec_grid, float))
            out["target_points3d_m"] = [[round(float(v), 5) for v in row]
                                        for row in centreline3d(grid.ds, rot)]
        return out


class PlaybackCache:
    """The timeline of the trial last asked for; rebuilt when another is asked for or the
    cached one was still running."""

    def __init__(self, lab: Any) -> None:
        self.lab = lab
        self._lock = threading.Lock()
        self._timeline: TrialTimeline | None = None
        self.shown: dict[str, Any] | None = None  # the instant viser shows (None: live)

    def forget(self, trial_id: int) -> None:
        with self._lock:
            if self._timeline is not None and self._timeline.trial_id == trial_id:
                self._timeline = None
            if self.shown is not None and self.shown.get("trial_id") == trial_id:
                self.shown = None
                if self.lab.viz is not None:
                    self.lab.viz.show_playback(None)

    def timeline(self, trial_id: int) -> TrialTimeline | None:
        with self._lock:
            tl = self._timeline
            if tl is not None and tl.trial_id == trial_id and tl.status != "running":
                return tl
            lab = self.lab
            with Session(lab.engine) as session:
                row = session.get(Trial, trial_id)
                if row is None:
                    return None
                samples = list(session.exec(select(Sample).where(Sample.trial_id == trial_id)
                                            .order_by(Sample.k)).all())
                for s in samples:
                    session.expunge(s)
                status, frames_dir = row.status, row.frames_dir
                record = json.loads(row.target_json)
                target = record.get("theta_markers_rad")
                target_rotvec = record.get("rotvec_markers_rad") or None
                target_grid = record.get("rotvec_grid_rad") or None
            directory = lab.frames_path(frames_dir)
            frames = read_index(directory) if directory is not None else []
            tl = TrialTimeline(trial_id, status, [s.t_s for s in samples], samples, target,
                               frames, directory, target_rotvec, target_grid)
            self._timeline = tl
            return tl
