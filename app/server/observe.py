"""The loop's view of the arm each period: the newest camera frame turned into an estimate
of theta (core.vision's MarkerEstimator), or, with ``state_source="truth"``, the sim plant's
true shape with measurement noise. Camera silence beyond its limit is a CameraFault here; what
a fault does is the runner's business.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.server.loop_timing import PeriodTimer
from core.devices.base import CameraFault, Frame
from core.estimation import StateEstimate, truth_estimate
from core.kinematics import Grid
from core.rig import Rig

__all__ = ["Observer"]


class Observer:
    def __init__(self, rig: Rig, state_source: str, estimator: Any, *, grab_timeout_s: float,
                 camera_silence_s: float, truth_noise_rad: float, seed: int) -> None:
        if state_source == "truth" and not rig.has_truth:
            raise ValueError("state_source 'truth' needs the sim rig")
        if state_source == "vision" and estimator is None:
            raise ValueError("state_source 'vision' needs an estimator")
        self.rig = rig
        self.state_source = state_source
        self.estimator = estimator
        self.grab_timeout_s = grab_timeout_s
        self.camera_silence_s = camera_silence_s
        self.truth_noise_rad = truth_noise_rad
        self.rng = np.random.default_rng(seed)
        # The newest frame with its own estimate, swapped whole (the camera stream, frames).
        self.latest_view: tuple[Frame, StateEstimate] | None = None
        self._last_frame_t: float | None = None

    def observe(self, t: float, timer: PeriodTimer, model_grid: Grid) -> StateEstimate | None:
        """The newest estimate at loop time ``t``, or None when no frame came this period
        (silence within limits). Raises CameraFault when the camera has been silent too long.
        ``model_grid``: the controller's grid, onto which a truth estimate is sampled."""
        if self.state_source == "truth":
            snap = self.rig.true_theta()
            if snap is None:
                raise CameraFault("the twin's true shape is not available")
            theta, ts = snap
            self._last_frame_t = t
            timer.frame_in_hand = timer.mark("grab")
            est = truth_estimate(self.rig.plant_grid, theta, ts, self.rng, self.truth_noise_rad,
                                 model_grid=model_grid)
            timer.mark("estimate")
            return est
        frame = self.rig.camera.grab(self.grab_timeout_s)
        timer.frame_in_hand = timer.mark("grab")
        if frame is None:
            timer.frame_in_hand = None
            if self._last_frame_t is None:
                self._last_frame_t = t
            silent = t - self._last_frame_t
            if silent > self.camera_silence_s:
                raise CameraFault(f"camera silent for {silent:.2f} s")
            return None
        self._last_frame_t = t
        estimate = self.estimator.estimate(frame)
        timer.mark("estimate")
        self.latest_view = (frame, estimate)
        return estimate
