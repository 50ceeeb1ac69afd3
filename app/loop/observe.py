"""The loop's view of the arm each period: the newest camera frame turned into an estimate
of theta (core.vision's MarkerEstimator), or, with ``state_source="truth"``, the sim plant's
true shape with measurement noise. Camera silence beyond its limit is a CameraFault here; what
a fault does is the runner's business.

Silence is judged in the rig's terms, not the host's (issue 22): the camera is silent when the
loop has polled it for at least ``camera_silence_s`` worth of its own periods without a frame
*and* that much time has passed on the rig's clock since the last one. A server that was off
the CPU has run few periods, so it does not fault itself; the twin's frames carry its plant
time, and a twin starved of CPU slows its plant with its camera, so a slow twin is not a
silent one. A twin that does not advance at all is caught otherwise: killed or stopped
(SIGSTOP) by its supervisor at once (app/server/supervision/twin_supervisor.py), frozen otherwise
by its
heartbeat, its side channel (written by the plant thread every few ms) growing older than
``twin_stall_s``.

That age is judged in the twin's terms where the host lets us see them: the time since the
heartbeat's stamp during which the twin was runnable but waiting for a CPU (Linux schedstat:
the most any one of its threads waited, because a plant thread waiting for the GIL sleeps
while the thread that holds it waits on the run queue) is not stale. The supervisor samples
those waits a few times a second (``TwinSupervisor.waited_since``), so the time before the
server itself first looked counts too: a server kept off the CPU as long as its twin does not
fault it on its first look. A twin frozen by a bug sleeps or spins: its threads do not wait
for a CPU, so it is caught at ``twin_stall_s`` (a busy host stretches that by the share of time
its threads wait, and never past ``twin_stall_max_s`` of the host's clock). A running twin
kept off the CPU (seen at a load of 31 on 2 cores: its plant thread 0.7 s without the CPU)
waits on the run queue the whole time, so it is not stale. Without that view (an ExternalTwin
in another container, a kernel without schedstats) the age is the host's, as before.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.loop.timing import PeriodTimer
from core.devices.base import CameraFault, Frame
from core.estimation import StateEstimate, truth_estimate
from core.estimation3d import truth_estimate3d
from core.kinematics import Grid
from core.plants import rotations_of_state
from core.rig import Rig
from core.rod3d import planar_rotations

__all__ = ["Observer"]


class Observer:
    def __init__(self, rig: Rig, state_source: str, estimator: Any, *, grab_timeout_s: float,
                 camera_silence_s: float, truth_noise_rad: float, seed: int,
                 period_s: float = 0.0, twin_stall_s: float = 1.5,
                 twin_stall_max_s: float = 10.0, host_clock=time.monotonic,
                 twin_waited_since: Callable[[float], float | None] | None = None
                 ) -> None:
        if state_source == "truth" and not rig.has_truth:
            raise ValueError("state_source 'truth' needs the sim rig")
        if state_source == "vision" and estimator is None:
            raise ValueError("state_source 'vision' needs an estimator")
        self.state_source = state_source
        self.estimator = estimator
        self.grab_timeout_s = grab_timeout_s
        self.camera_silence_s = camera_silence_s
        self.truth_noise_rad = truth_noise_rad
        self.rng = np.random.default_rng(seed)
        # The newest frame with its own estimate, swapped whole (the camera stream, frames).
        self.latest_view: tuple[Frame, StateEstimate] | None = None
        self._last_frame_t: float | None = None
        self._last_frame_rig_t: float | None = None
        self.silent_periods = 0
        # Silence must span this many of the loop's own periods, besides the time.
        self.silence_periods = (max(1, math.ceil(camera_silence_s / period_s - 1e-9))
                                if period_s > 0 else 1)
        self.twin_stall_s = twin_stall_s
        self.twin_stall_max_s = twin_stall_max_s
        self._host_clock = host_clock
        # Host time -> the most any twin thread has waited for a CPU since then (s)
        # (TwinSupervisor.waited_since), where the twin is a local process; None: the
        # heartbeat's age is the host's.
        self.twin_waited_since = twin_waited_since
        self.rebind(rig)

    def rebind(self, rig: Rig) -> None:
        """Read ``rig``'s devices (at start, and after a restarted twin swapped them)."""
        self.rig = rig
        # The twin's side channel (its plant time and heartbeat): only when the plant runs in
        # another process; the in-process sim's time is the loop's own.
        self._twin_truth = rig.truth if rig.plant is None else None
        self.reset()

    def reset(self) -> None:
        """Forget the last frame (after a resume: silence counts from now)."""
        self._last_frame_t = self._last_frame_rig_t = None
        self.silent_periods = 0

    def rig_time(self) -> float | None:
        """The twin's plant time (s), or None where the rig has no clock of its own."""
        clock = self._twin_clock()
        return None if clock is None else clock[0]

    def _twin_clock(self) -> tuple[float, float, float] | None:
        """(plant time, heartbeat age on the host's clock, heartbeat stamp) of the twin."""
        if self._twin_truth is None:
            return None
        sample = self._twin_truth.read()
        if sample is None:
            return None
        _theta, plant_t, _rtf, _commands, stamp = sample
        return plant_t, self._host_clock() - stamp, stamp

    def _check_twin_alive(self, clock: tuple[float, float, float] | None) -> None:
        if clock is None:
            return
        _plant_t, age, stamp = clock
        if age <= self.twin_stall_s:
            return
        starved = None if self.twin_waited_since is None else self.twin_waited_since(stamp)
        starved = min(starved or 0.0, age)
        if age - starved > self.twin_stall_s or age > self.twin_stall_max_s:
            waited = f", {starved:.1f} s of it waiting for a CPU" if starved > 0 else ""
            raise CameraFault(
                f"the digital twin stopped responding (no sign of life for {age:.1f} s"
                f"{waited}: its process is frozen or starved of CPU). "
                "Check that the twin process is running (restart the server if it is not), "
                "then press Resume")

    def _silence(self, t: float) -> None:
        """A period without a frame: raise CameraFault when the silence is real."""
        self.silent_periods += 1
        clock = self._twin_clock()
        self._check_twin_alive(clock)
        if self._last_frame_t is None:
            self._last_frame_t = t
        silent = t - self._last_frame_t
        if clock is not None:
            if self._last_frame_rig_t is None:
                self._last_frame_rig_t = clock[0]
            silent = clock[0] - self._last_frame_rig_t
        if self.silent_periods >= self.silence_periods and silent > self.camera_silence_s:
            raise CameraFault(
                f"camera silent for {silent:.2f} s ({self.silent_periods} periods without a "
                "frame). Check that the camera is connected, lit and "
                "not held by another program, then press Resume")

    def observe(self, t: float, timer: PeriodTimer, model_grid: Grid) -> StateEstimate | None:
        """The newest estimate at loop time ``t``, or None when no frame came this period
        (silence within limits). Raises CameraFault when the camera has been silent too long.
        ``model_grid``: the controller's grid, onto which a truth estimate is sampled."""
        if self.state_source == "truth":
            snap = self.rig.true_theta()
            if snap is None:
                raise CameraFault("the twin's true shape is not available")
            theta, ts = snap
            self._check_twin_alive(self._twin_clock())
            self._last_frame_t = t
            timer.frame_in_hand = timer.mark("grab")
            if getattr(self.rig, "three_d", False):  # the plant's frames, whole (core.plants)
                # The rig's clamp frame anchors the frames (core/rod3d.py).
                clamp = planar_rotations(self.rig.params.rod.clamp_angle_rad)
                est = truth_estimate3d(self.rig.plant_grid, rotations_of_state(theta), clamp,
                                       ts, self.rng, self.truth_noise_rad,
                                       model_grid=model_grid)
            else:
                est = truth_estimate(self.rig.plant_grid, theta, ts, self.rng,
                                     self.truth_noise_rad, model_grid=model_grid)
            timer.mark("estimate")
            return est
        frame = self.rig.camera.grab(self.grab_timeout_s)
        timer.frame_in_hand = timer.mark("grab")
        if frame is None:
            timer.frame_in_hand = None
            self._silence(t)
            return None
        self.silent_periods = 0
        self._last_frame_t = t
        self._last_frame_rig_t = frame.rig_time_s
        if self._twin_truth is not None and frame.rig_time_s is None:
            clock = self._twin_clock()
            self._last_frame_rig_t = clock[0] if clock is not None else None
        estimate = self.estimator.estimate(frame)
        timer.mark("estimate")
        self.latest_view = (frame, estimate)
        return estimate
