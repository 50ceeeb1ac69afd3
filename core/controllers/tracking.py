"""A tracking trial (a moving target, core/trajectory.py) run by any controller on the interface
(issue 37), under the rules ControllerProcedure applies to posture trials, the same for every
controller: built from its choice where the loop runs, one pressure check on what it returns,
a raise or its own fault is a fault, overrunning its period budget is a fault
(core/controllers/procedure.py has the rules and their reasons).

Each period with a valid estimate the controller is given the target at t (``target``, what
the error is measured against), its rate on the grid (``target_rate_rad_s``) and the
trajectory itself (``trajectory``: a controller may look ahead, as the paper's forms do by the
regulators' lag, or learn per cycle). The trial ends ``completed`` at the trajectory's duration
(the window is [0, duration)), never by the stopping error, and summarises itself as
TrackingProcedure does (core.tracking.TrackingSummary), from the errors the procedure computes
itself, never ones the controller reports. ``cycle_rms()`` gives the RMS ||e_theta|| of each
cycle of a periodic trajectory (the first one from rest included).

The server builds it with ``tracking_procedure`` (the one constructor)."""

from __future__ import annotations

import numpy as np

from core.controllers.api import Controller, ControllerContext, ControllerInput
from core.controllers.procedure import BUDGET_FRACTION, OVERRUN_LIMIT, ControllerProcedure
from core.controllers.registry import ControllerChoice, build
from core.estimation import StateEstimate
from core.loop import StepOutput, error_norm
from core.params import ControllerParams, RigParams
from core.procedure import _EPS_S, Decision, Outcome
from core.tracking import TrackingSummary, tracking_summary
from core.trajectory import Trajectory

__all__ = ["ControllerTrackingProcedure", "tracking_procedure", "cycle_rms"]


def cycle_rms(t_s, error_norms, cycle_s: float | None) -> list[float]:
    """RMS of ||e|| per cycle [k cycle, (k + 1) cycle) of the samples there (non-finite left
    out); a last cycle with fewer than half its samples' time is left out."""
    t = np.asarray(t_s, dtype=float)
    err = np.asarray(error_norms, dtype=float)
    if cycle_s is None or t.size == 0:
        return []
    k = np.floor(t / cycle_s + 1e-9).astype(int)
    out = []
    dt = float(np.median(np.diff(t))) if t.size > 1 else cycle_s
    for c in range(int(k.max()) + 1):
        sel = (k == c) & np.isfinite(err)
        if not sel.any() or sel.sum() * dt < 0.5 * cycle_s - 1e-9:
            continue
        out.append(float(np.sqrt(np.mean(err[sel] ** 2))))
    return out


class ControllerTrackingProcedure(ControllerProcedure):
    """A tracking trial along ``trajectory`` by the controller ``choice`` names (see the
    module's doc). ``end_summary``: what the controller's ``end_of_trial`` returned (on
    ``completed`` or on its fault); ``last_record``: its last period's record."""

    def __init__(self, choice: ControllerChoice, context: ControllerContext,
                 trajectory: Trajectory, *, budget_fraction: float = BUDGET_FRACTION,
                 overrun_limit: int = OVERRUN_LIMIT) -> None:
        first = trajectory.at(0.0).as_target()
        super().__init__(choice, context, first, trajectory.duration_s, 1.0,
                         stop_at_convergence=False, budget_fraction=budget_fraction,
                         overrun_limit=overrun_limit)
        self.trajectory = trajectory
        self._t: list[float] = []
        self._err: list[float] = []
        self._meas: list[np.ndarray] = []
        self._goal: list[np.ndarray] = []

    @property
    def controller(self) -> Controller:
        """Built, reset and given the trajectory (``Controller.prepare_trajectory``) on first
        use; ``prepare()`` does it in the caller's thread."""
        if self._controller is None:
            controller = build(self.choice, self.context)
            controller.reset()
            controller.prepare_trajectory(self.trajectory)
            self._controller = controller
        return self._controller

    def step(self, estimate: StateEstimate | None, t_s: float,
             reading: object | None = None) -> Decision:
        if t_s >= self.trajectory.duration_s - _EPS_S:
            return self._end(Decision(self.last_command, Outcome("completed")))
        now = self.trajectory.at(t_s)
        if estimate is None:  # no new frame: hold (the driver checks silence)
            return Decision(self.last_command, target=now)
        if not estimate.valid or estimate.theta_grid_rad is None:
            reason = estimate.reason or "invalid estimate"
            return Decision(self.safe_pa, output=StepOutput(self.safe_pa, float("nan"), None,
                                                            reason), fault=reason, target=now)
        omega = self.velocity.update(estimate.theta_grid_rad, estimate.timestamp_s)
        target = now.as_target()
        err = error_norm(estimate.theta_markers_rad, target)
        self._t.append(float(t_s))
        self._err.append(err)
        self._meas.append(np.asarray(estimate.theta_markers_rad, dtype=float))
        self._goal.append(now.theta_markers_rad)
        measured = getattr(reading, "measured_pa", None)
        inp = ControllerInput(
            t_s=float(t_s), period_s=self.context.period_s, estimate=estimate,
            omega_rad_s=omega, target=target, target_rate_rad_s=now.rate_grid_rad_s,
            error_norm=err,
            measured_pa=None if measured is None else np.asarray(measured, float),
            last_command_pa=self.last_command.copy(), rig=self.context.rig,
            limits=self.context.limits, trajectory=self.trajectory)
        command, fault = self._call(inp)
        if fault is not None:
            decision = self._fault(fault, err)
            return Decision(decision.command_pa, output=decision.output, fault=fault,
                            target=now)
        self.last_command = command
        self.last_error = err
        return Decision(command, output=StepOutput(command, err, None, None), target=now)

    def summary(self) -> TrackingSummary:
        """RMS error after the first cycle, worst error and lag, from the estimates it saw
        (TrackingProcedure.summary's measures)."""
        m = len(self.target.theta_markers_rad)
        return tracking_summary(np.array(self._t), np.array(self._err),
                                np.array(self._meas).reshape(-1, m),
                                np.array(self._goal).reshape(-1, m), self.trajectory.cycle_s)

    def cycle_rms(self) -> list[float]:
        """RMS ||e_theta|| of each cycle so far (``cycle_rms``)."""
        return cycle_rms(self._t, self._err, self.trajectory.cycle_s)


def tracking_procedure(choice: ControllerChoice, rig: RigParams, config: ControllerParams,
                       trajectory: Trajectory, *, budget_fraction: float = BUDGET_FRACTION,
                       overrun_limit: int = OVERRUN_LIMIT) -> ControllerTrackingProcedure:
    """The tracking trial the server's loop drives for a named controller: ``choice`` (a
    checked core.controllers.registry.ControllerChoice), the rig and the QP settings it runs
    under (rate, cap, the paper forms' gains), the trajectory. ``prepare()`` builds the
    controller in the caller's thread; ``step(estimate, t_s, reading)`` each period;
    ``end_summary`` / ``last_record`` / ``summary()`` / ``cycle_rms()`` after."""
    return ControllerTrackingProcedure(choice, ControllerContext.of(rig, config), trajectory,
                                       budget_fraction=budget_fraction,
                                       overrun_limit=overrun_limit)
