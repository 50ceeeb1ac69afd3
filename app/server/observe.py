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
(SIGSTOP) by its supervisor at once (app/server/twin_supervisor.py), frozen otherwise by its
heartbeat, its side channel (written by the plant thread every few ms) growing older than
``twin_stall_s``.

That age is judged in the twin's terms where the host lets us see them: a heartbeat that has
not moved for ``_STALL_LOOK_S`` is watched, and from then on the time the twin's threads spent
runnable but waiting for a CPU (Linux schedstat, the most any one thread waited: a plant
thread waiting for the GIL sleeps while the thread that holds it waits on the run queue) is
not counted as stale. A twin frozen by a bug sleeps or spins: its threads do not wait for a
CPU, so it is caught at ``twin_stall_s`` (a busy host stretches that by the share of time its
threads wait, and never past ``twin_stall_max_s`` of the host's clock). A running twin kept
off the CPU (seen at a load of 31 on 2 cores: its plant thread 0.7 s without the CPU) waits on
the run queue the whole time, so it is not stale. Without that view (an ExternalTwin in
another container, a kernel without schedstats) the age is the host's, as before.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.server.loop_timing import PeriodTimer
from core.devices.base import CameraFault, Frame
from core.estimation import StateEstimate, truth_estimate
from core.kinematics import Grid
from core.rig import Rig

__all__ = ["Observer"]

# A heartbeat this old (host clock) is watched: from here on its threads' waits for a CPU are
# measured (reading /proc every period would cost the loop ~0.1 ms a period for nothing).
_STALL_LOOK_S = 0.25


class Observer:
    def __init__(self, rig: Rig, state_source: str, estimator: Any, *, grab_timeout_s: float,
                 camera_silence_s: float, truth_noise_rad: float, seed: int,
                 period_s: float = 0.0, twin_stall_s: float = 1.5,
                 twin_stall_max_s: float = 10.0, host_clock=time.monotonic,
                 twin_run_delays: Callable[[], dict[int, float] | None] | None = None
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
        # The twin's threads -> their run-queue waits (s) (TwinSupervisor.run_delays), set
        # where the twin is a local process; None: its heartbeat's age is the host's.
        self.twin_run_delays = twin_run_delays
        self._stall_watch: tuple[float, dict[int, float]] | None = None  # (stamp, waits)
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
        self._stall_watch = None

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

    def _starved_s(self, stamp: float, age: float) -> float:
        """How long the twin waited for a CPU while its heartbeat ``stamp`` stood still, as
        far as has been watched (0 before the watch starts or without the view)."""
        if age <= _STALL_LOOK_S or self.twin_run_delays is None:
            self._stall_watch = None
            return 0.0
        waits = self.twin_run_delays()
        if waits is None:
            return 0.0
        watch = self._stall_watch
        if watch is None or watch[0] != stamp:
            # Nothing forgiven before the watch: a twin frozen is caught a little early, never
            # late.
            self._stall_watch = (stamp, waits)
            return 0.0
        before = watch[1]
        return max([w - before.get(tid, w) for tid, w in waits.items()] + [0.0])

    def _check_twin_alive(self, clock: tuple[float, float, float] | None) -> None:
        if clock is None:
            return
        _plant_t, age, stamp = clock
        starved = self._starved_s(stamp, age)
        if age - starved > self.twin_stall_s or age > self.twin_stall_max_s:
            waited = f", {starved:.1f} s of it waiting for a CPU" if starved > 0 else ""
            raise CameraFault(
                f"the digital twin stopped responding (no sign of life for {age:.1f} s"
                f"{waited}: its process is frozen or starved of CPU). The board was vented. "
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
                "frame). The board was vented. Check that the camera is connected, lit and "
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
            est = truth_estimate(self.rig.plant_grid, theta, ts, self.rng, self.truth_noise_rad,
                                 model_grid=model_grid)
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
