"""One closed-loop procedure, driven by any worker (PyMeasure's Procedure/Worker split).

A ``Procedure`` is asked once per control period: given the newest state estimate (None when no
new frame came, or an invalid one the driver holds through) and the time since it started, it
answers a ``Decision``: the pressures to command, or "done, with this outcome". It holds no
clock, no thread and no device: the server's loop (app/loop/runner.py), the experiments
(core/experiments.py) and the calibration sweep on the CLI (core/calibration.py ``run_sweep``)
drive the same objects, so a trial converges, and a sweep point settles, by one rule each:

- ``ConvergenceRule``: the paper's stopping criterion, ||e_theta|| below ``stop_error``, held
  for ``hold_s`` (time-based, so a late or dropped frame neither shortens nor lengthens it);
  the convergence time is when the held run began.
- ``SettlingRule``: over the last ``window`` estimates the newer half's mean differs from the
  older half's by less than a tolerance at every marker (means, not single frames, keep the
  camera's frame-to-frame noise out of the test).

``TrackingProcedure`` (issue 26) follows a moving target (core/trajectory.py): the control
step each period toward the target ``lead_s`` ahead, with its rate (PD form) and, optionally,
its static pressures as feedforward; it ends ``completed`` at the trajectory's duration, never
by the stopping error, and summarises itself as a core.tracking.TrackingSummary.

Faults that are the rig's (camera silence, the board, an invalid estimate beyond the loop's
grace) stay the driver's rules; a Decision only reports a control-step fault (invalid estimate
given to the QP, solver failure) in ``fault`` with the safe pressure as its command.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from core.controller import QPController
from core.estimation import StateEstimate
from core.loop import StepOutput, Target, VelocityEstimator, control_step, error_norm
from core.sweep_data import SweepData, chord_angles
from core.tracking import TrackingSummary, tracking_summary
from core.trajectory import TargetSample, Trajectory

__all__ = [
    "Outcome",
    "Decision",
    "Procedure",
    "ConvergenceRule",
    "SettlingRule",
    "TrialProcedure",
    "TrackingProcedure",
    "SweepProcedure",
    "SweepAborted",
]

# Time comparisons on sums of 1/30 s periods: a bound met to within this counts as met.
_EPS_S = 1e-9


class SweepAborted(RuntimeError):
    """The sweep stopped on a fault; the board was vented and no data is returned."""


@dataclass(frozen=True)
class Outcome:
    """How a procedure ended: ``status`` is ``converged`` | ``timeout`` (a trial) or
    ``completed`` | ``aborted`` (a sweep); ``time_to_converge_s`` from the procedure's start."""

    status: str
    reason: str | None = None
    time_to_converge_s: float | None = None

    @property
    def holds_command(self) -> bool:
        """A trial's end (converged, timeout): the arm stays at the last command. A sweep's
        end goes back to the safe pressure."""
        return holds_command(self.status)


def holds_command(status: str) -> bool:
    """Whether a record ending with ``status`` leaves the arm at its last command."""
    return status in ("converged", "timeout")


@dataclass(frozen=True)
class Decision:
    """One period's answer. ``command_pa`` (N,) Pa: what to command now (with an outcome: the
    pressures to leave the arm at, None for the safe pressure). ``output``: the control step's
    diagnostics when one ran this period. ``fault``: a control-step fault (the command is then
    the safe pressure); the driver decides what a fault means for it. ``target``: a tracking
    procedure's target at this period's time t (what ``output.error_norm`` is measured
    against, and what the record stores per sample; the controller aimed ``lead_s`` ahead of
    it); None for a static target."""

    command_pa: np.ndarray | None
    outcome: Outcome | None = None
    output: StepOutput | None = None
    fault: str | None = None
    target: TargetSample | None = None

    @property
    def done(self) -> bool:
        return self.outcome is not None


class Procedure(Protocol):
    """What every closed loop runs: ``step(estimate, t_s, reading)`` once per period, ``t_s``
    seconds since the procedure started (non-decreasing). ``reading`` is the board's last
    BoardReading, when the driver has one (a sweep averages it)."""

    def step(self, estimate: StateEstimate | None, t_s: float,
             reading: object | None = None) -> Decision: ...


class ConvergenceRule:
    """||e|| < ``stop_error`` held for ``hold_s``. ``update(error, t)`` with each fresh error;
    ``held(t)`` asks at any time whether the current run below has lasted ``hold_s``."""

    def __init__(self, stop_error: float, hold_s: float) -> None:
        self.stop_error = float(stop_error)
        self.hold_s = float(hold_s)
        self.below_since: float | None = None
        # The start of the first run that was held (experiments keep running after it).
        self.converged_at: float | None = None

    def update(self, error: float, t_s: float) -> None:
        if np.isfinite(error) and error < self.stop_error:
            if self.below_since is None:
                self.below_since = t_s
        else:
            self.below_since = None
        if self.converged_at is None and self.held(t_s):
            self.converged_at = self.below_since

    def held(self, t_s: float) -> bool:
        return self.below_since is not None and t_s - self.below_since >= self.hold_s - _EPS_S


class TrialProcedure:
    """A closed-loop trial toward ``target``: the control step each period, ended by the
    convergence rule or by ``timeout_s``.

    ``stop_at_convergence`` (the server): done the period the rule holds, leaving the arm at the
    last command. Without it (the experiments, whose figures are ||e|| over the whole window)
    the loop runs to ``timeout_s`` and ends ``converged`` when the rule held once and the last
    error is still below ``stop_error``, with the first held run's start as the time."""

    def __init__(self, controller: QPController, target: Target, timeout_s: float,
                 hold_s: float, *, stop_at_convergence: bool = True) -> None:
        self.controller = controller
        self.target = target
        self.timeout_s = float(timeout_s)
        self.rule = ConvergenceRule(controller.config.stop_error, hold_s)
        self.stop_at_convergence = stop_at_convergence
        self.velocity = VelocityEstimator()
        self.last_command = np.asarray(controller.safe_pressures(), dtype=float)
        self.last_error: float | None = None

    def step(self, estimate: StateEstimate | None, t_s: float,
             reading: object | None = None) -> Decision:
        timed_out = t_s >= self.timeout_s - _EPS_S
        if timed_out and not self.stop_at_convergence:
            # The experiments' window is [0, timeout): its last period was the one before.
            return Decision(self.last_command, self._final())
        out = None
        if estimate is not None:  # None: no new frame, hold (the driver checks silence)
            omega = None
            if estimate.valid and estimate.theta_grid_rad is not None:
                omega = self.velocity.update(estimate.theta_grid_rad, estimate.timestamp_s)
            out = control_step(self.controller, estimate, self.target,
                               omega if self.controller.config.mode == "pd" else None)
            if out.fault is not None:
                return Decision(out.command_pa, output=out, fault=out.fault)
            self.last_command = out.command_pa
            self.last_error = out.error_norm
            self.rule.update(out.error_norm, t_s)
        # Converged only on a fresh frame: the hold must not run out while the camera is
        # silent (the trial would be called converged on no data, ahead of the silence fault).
        if self.stop_at_convergence and out is not None and self.rule.held(t_s):
            return Decision(self.last_command, self._converged(), output=out)
        if timed_out:  # the server's last period still controls (and is recorded)
            return Decision(self.last_command, self._final(), output=out)
        return Decision(self.last_command, output=out)

    def _converged(self) -> Outcome:
        return Outcome("converged", None, self.rule.below_since if self.stop_at_convergence
                       else self.rule.converged_at)

    def _final(self) -> Outcome:
        err = self.last_error
        if (not self.stop_at_convergence and self.rule.converged_at is not None
                and err is not None and err < self.rule.stop_error):
            return self._converged()
        return Outcome("timeout", f"not converged within {self.timeout_s:g} s")


# The tracking feedforward's default weight, relative to the L2 fit's curvature in P
# (core/controller.py). Chosen on the chain at 0.2 Hz, P form, lead = tau, seed 0: RMS ||e||
# after the first cycle 0.23 / 0.16 / 0.07 / 0.08 at weights 0.01 / 0.1 / 1 / 3 (docs/results.md
# section 8 has the runs, each departure switched off in turn).
FEEDFORWARD_WEIGHT = 1.0


class TrackingProcedure:
    """A tracking trial along ``trajectory``: each period the control step toward the target
    ``lead_s`` ahead (default: the regulators' time constant, whose first-order lag delays
    every command by about that much at the frequencies the arm can follow), with that target's
    rate as omega* in the PD form (``use_rate``) and, when the trajectory has pressures and
    ``feedforward_weight`` > 0, its static pressures as the QP's feedforward. The error (and
    ``Decision.target``) is against the target at t itself. Ends ``completed`` once
    t >= ``trajectory.duration_s`` (the window is [0, duration): that period does not control);
    a control-step fault is returned like TrialProcedure's (the driver decides)."""

    def __init__(self, controller: QPController, trajectory: Trajectory, *,
                 lead_s: float | None = None, feedforward_weight: float = FEEDFORWARD_WEIGHT,
                 use_rate: bool = True, lowpass_rate: bool = True) -> None:
        self.controller = controller
        self.trajectory = trajectory
        lead = controller.rig.regulator.time_constant_s if lead_s is None else float(lead_s)
        if not (np.isfinite(lead) and lead >= 0):
            raise ValueError(f"lead_s must be a non-negative number of seconds, got {lead_s!r}")
        if not (np.isfinite(feedforward_weight) and feedforward_weight >= 0):
            raise ValueError(f"feedforward_weight must be >= 0, got {feedforward_weight!r}")
        self.lead_s = lead
        self.feedforward_weight = float(feedforward_weight)
        self.use_rate = bool(use_rate)
        self.lowpass_rate = bool(lowpass_rate)
        self._rate: np.ndarray | None = None
        self._rate_t: float | None = None
        self.velocity = VelocityEstimator()
        self.last_command = np.asarray(controller.safe_pressures(), dtype=float)
        self.last_error: float | None = None
        self._t: list[float] = []
        self._err: list[float] = []
        self._meas: list[np.ndarray] = []
        self._goal: list[np.ndarray] = []

    def step(self, estimate: StateEstimate | None, t_s: float,
             reading: object | None = None) -> Decision:
        if t_s >= self.trajectory.duration_s - _EPS_S:
            return Decision(self.last_command, Outcome("completed"))
        now = self.trajectory.at(t_s)
        if estimate is None:  # no new frame: hold (the driver checks silence)
            return Decision(self.last_command, target=now)
        omega = None
        if estimate.valid and estimate.theta_grid_rad is not None:
            omega = self.velocity.update(estimate.theta_grid_rad, estimate.timestamp_s)
        aim = self.trajectory.at(t_s + self.lead_s) if self.lead_s > 0 else now
        pd = self.controller.config.mode == "pd"
        rate = None
        if pd and self.use_rate:
            rate = self._rate_like_omega(aim.rate_grid_rad_s, estimate.timestamp_s)
        out = control_step(self.controller, estimate, aim.as_target(),
                           omega if pd else None,
                           target_rate=rate,
                           feedforward_pa=aim.pressures_pa if self.feedforward_weight > 0
                           else None,
                           feedforward_weight=self.feedforward_weight)
        if estimate.valid and estimate.theta_markers_rad is not None:
            err = error_norm(estimate.theta_markers_rad, now.as_target())
            out = dataclasses.replace(out, error_norm=err)
            self._t.append(float(t_s))
            self._err.append(err)
            self._meas.append(np.asarray(estimate.theta_markers_rad, dtype=float))
            self._goal.append(now.theta_markers_rad)
        if out.fault is not None:
            return Decision(out.command_pa, output=out, fault=out.fault, target=now)
        self.last_command = out.command_pa
        self.last_error = out.error_norm
        return Decision(self.last_command, output=out, target=now)

    def _rate_like_omega(self, rate: np.ndarray, t: float) -> np.ndarray:
        """The target's rate through the velocity estimate's own low-pass (tau_s), so that
        e_w = omega - omega* compares two signals with the same lag: the estimate lags the
        arm's true rate by about tau_s, and an unfiltered omega* would read that lag as an
        error the damping term then acts on. ``lowpass_rate`` False: the exact rate."""
        if not self.lowpass_rate:
            return rate
        if self._rate is None or self._rate_t is None or t <= self._rate_t:
            self._rate, self._rate_t = np.array(rate, dtype=float), t
            return self._rate
        dt = t - self._rate_t
        a = dt / (self.velocity.tau_s + dt)
        self._rate = (1 - a) * self._rate + a * np.asarray(rate, dtype=float)
        self._rate_t = t
        return self._rate

    def summary(self) -> TrackingSummary:
        """RMS error after the first cycle, worst error and lag, from the estimates it saw."""
        m = len(self.controller.model.grid.marker_s_m)
        return tracking_summary(np.array(self._t), np.array(self._err),
                                np.array(self._meas).reshape(-1, m),
                                np.array(self._goal).reshape(-1, m), self.trajectory.cycle_s)


class SettlingRule:
    """The shape has settled when, over the last ``window`` estimates (>= 2), the mean of the
    newer half differs from the older half's by less than ``tolerance_rad`` at every marker."""

    def __init__(self, window: int, tolerance_rad: float) -> None:
        self.window = max(2, int(window))
        self.tolerance_rad = float(tolerance_rad)
        self._recent: list[np.ndarray] = []

    def reset(self) -> None:
        self._recent.clear()

    def update(self, theta_markers_rad: np.ndarray) -> bool:
        self._recent.append(np.asarray(theta_markers_rad, dtype=float))
        if len(self._recent) > self.window:
            self._recent.pop(0)
        if len(self._recent) < self.window:
            return False
        half = self.window // 2
        older = np.mean(self._recent[:half], axis=0)
        newer = np.mean(self._recent[half:], axis=0)
        return bool(np.max(np.abs(newer - older)) < self.tolerance_rad)


def _kpa(p: Sequence[float]) -> str:
    return "(" + ", ".join(f"{v / 1e3:g}" for v in p) + ") kPa"


class SweepProcedure:
    """A calibration sweep: each pressure vector (one per muscle) held until the shape settles, then
    ``average_frames`` estimates averaged. ``spec`` is a core.calibration.CalibrationSpec.

    The first step only commands point 0 (its estimate shows the arm before the sweep). Ends
    ``completed`` after the last point, ``aborted`` when a point does not settle within
    ``spec.settle_timeout_s`` or the estimate stays invalid for ``spec.max_invalid_s``; with
    an outcome the command is None (the driver returns the arm to the safe pressure).
    ``points_of(est)``, when given, maps an estimate to its rod-frame marker centres (m, 2) or
    None (chords for the fit). ``data()`` gives the SweepData once completed."""

    def __init__(self, points_pa: Sequence[Sequence[float]], spec, period_s: float,
                 progress: Callable[[int, int], None] | None = None,
                 points_of: Callable[[StateEstimate], np.ndarray | None] | None = None) -> None:
        self.points = [np.array([float(v) for v in p]) for p in points_pa]
        if not self.points:
            raise ValueError("the sweep needs at least one pressure vector")
        if len({p.shape for p in self.points}) != 1:
            raise ValueError("the sweep's pressure vectors must all have one entry per muscle")
        for p in self.points:
            if not (np.all(np.isfinite(p)) and np.all(p >= 0)):
                raise ValueError(f"sweep pressures must be finite values >= 0, got {p.tolist()}")
        self.spec = spec
        self.period_s = float(period_s)
        self.progress = progress
        self.points_of = points_of
        self.settling = SettlingRule(round(spec.settle_window_s / self.period_s),
                                     spec.settle_tolerance_rad)
        self.j = 0
        self._started = False
        self._thetas: list[np.ndarray] = []
        self._stds: list[np.ndarray] = []
        self._frames: list[int] = []
        self._measured: list[np.ndarray] = []
        self._chords: list[np.ndarray | None] = []
        self._point_t0 = 0.0
        self._invalid_since: float | None = None
        self._reset_point(0.0)

    def _reset_point(self, t_s: float) -> None:
        self.settling.reset()
        self._averaged: list[np.ndarray] = []
        self._readings: list[np.ndarray] = []
        self._chord_frames: list[np.ndarray] = []
        self._settled = False
        self._point_t0 = t_s

    @property
    def total(self) -> int:
        return len(self.points)

    @property
    def done(self) -> int:
        return len(self._thetas)

    def step(self, estimate: StateEstimate | None, t_s: float,
             reading: object | None = None) -> Decision:
        if not self._started:
            self._started = True
            self._reset_point(t_s)
            return Decision(self.points[0])
        p = self.points[self.j]
        if estimate is not None and not (estimate.valid
                                          and estimate.theta_markers_rad is not None):
            if self._invalid_since is None:
                self._invalid_since = t_s - self.period_s
            invalid_for = t_s - self._invalid_since
            if invalid_for > self.spec.max_invalid_s + _EPS_S:
                return self._abort(f"point {self.j} ({_kpa(p)}): the estimate stayed invalid "
                                   f"for {invalid_for:.1f} s ({estimate.reason})")
            estimate = None
        elif estimate is not None:
            self._invalid_since = None
        if estimate is None:
            return self._check_timeout(p, t_s) or Decision(p)
        th = np.asarray(estimate.theta_markers_rad, dtype=float)
        if self._settled:
            self._averaged.append(th)
            measured = getattr(reading, "measured_pa", None)
            if measured is not None:
                self._readings.append(np.asarray(measured, dtype=float))
            pts = self.points_of(estimate) if self.points_of is not None else None
            if pts is not None:

                self._chord_frames.append(chord_angles(pts))
            if len(self._averaged) >= self.spec.average_frames:
                return self._finish_point(t_s)
            return Decision(p)
        aborted = self._check_timeout(p, t_s)
        if aborted is not None:
            return aborted
        self._settled = self.settling.update(th)
        return Decision(p)

    def _check_timeout(self, p: np.ndarray, t_s: float) -> Decision | None:
        if not self._settled and t_s - self._point_t0 > self.spec.settle_timeout_s + _EPS_S:
            return self._abort(f"point {self.j} ({_kpa(p)}): the shape did not settle within "
                               f"{self.spec.settle_timeout_s:g} s")
        return None

    @staticmethod
    def _abort(reason: str) -> Decision:
        return Decision(None, Outcome("aborted", reason))

    def _finish_point(self, t_s: float) -> Decision:
        stack = np.array(self._averaged)
        self._thetas.append(stack.mean(axis=0))
        self._stds.append(stack.std(axis=0))
        self._frames.append(len(self._averaged))
        self._measured.append(np.mean(self._readings, axis=0)
                              if len(self._readings) == len(self._averaged)
                              else np.full(len(self.points[0]), np.nan))
        # Chords only where every averaged frame had them, so each point means one thing.
        self._chords.append(np.mean(self._chord_frames, axis=0)
                            if len(self._chord_frames) == len(self._averaged) else None)
        self.j += 1
        if self.progress is not None:
            self.progress(self.done, self.total)
        if self.j >= len(self.points):
            return Decision(None, Outcome("completed"))
        self._reset_point(t_s)
        return Decision(self.points[self.j])

    def data(self):
        """The settled shapes as core.sweep_data.SweepData (after the last point)."""

        if self.done != self.total:
            raise SweepAborted(f"the sweep has {self.done} of {self.total} points")
        chord = (np.array(self._chords) if all(c is not None for c in self._chords) else None)
        return SweepData(np.array(self.points), np.array(self._thetas), np.array(self._stds),
                         np.array(self._frames), np.array(self._measured), chord)
