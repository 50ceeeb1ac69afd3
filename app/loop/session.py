"""A trial's session on the loop thread: what a running trial (or calibration sweep) is,
the fault rules around its procedure's step, its periods' samples and its end.

The runner owns the state and the board; the session owns one trial's lifecycle: it is
made when the trial starts, asked for each period's decision, counts the periods that
commanded the board, and says how the trial ended (``TrialEnd``, for the record). It never
touches the board or the state: the runner acts on what ``step`` says (``Verdict``).
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.loop import snapshot as wire
from core.controller import QPController
from core.devices.base import BoardReading
from core.estimation import StateEstimate
from core.loop import StepOutput, Target
from core.procedure import Decision, Procedure, TrialProcedure, holds_command

__all__ = ["PeriodSample", "TrialEnd", "TrialSpec", "TrialSession", "Verdict", "EVENT_OF"]

log = logging.getLogger("softarm.loop")

# The event each way a trial ends announces (anything else: ``trial_aborted``).
EVENT_OF = {"converged": "trial_converged", "timeout": "trial_timeout",
            "stopped": "trial_stopped", "completed": "trial_completed"}


@dataclass(frozen=True)
class PeriodSample:
    """One period of a trial as the loop lived it, for the listeners that keep records
    (app.server.records.recorder turns it into a database row): the loop knows no schema."""

    trial_id: int
    k: int  # 1, 2, ...: the trial's periods that commanded the board
    t_s: float  # from the trial's start, loop time
    estimate: StateEstimate | None
    output: StepOutput | None
    command_pa: np.ndarray  # (N,) what was written to the board
    reading: BoardReading | None
    # The target this period controlled toward, when the procedure's target moves (a tracking
    # trial: core.trajectory.TargetSample); None for a fixed target (the trial's own).
    target: Any = None
    # A named controller's own record of this period (issue 37: gains, residual, a learning
    # controller's cycle; core.controllers.api.ControllerOutput.record); None for the QP.
    controller_record: Any = None


@dataclass(frozen=True)
class TrialEnd:
    """How a trial (or sweep) ended, for the record."""

    trial_id: int
    status: str
    reason: str | None
    time_to_converge_s: float | None
    final_error: float | None
    final_pressure_pa: np.ndarray  # (N,) the last command
    # More of the record's fields the trial's spec writes at its end (a tracking trial's
    # summary, app.server.records.db.Trial column names), made by the records' writer thread:
    # a long trial's summary takes seconds (its lag search), which the loop must not wait for.
    more: Callable[[], dict[str, Any]] | None = None


@dataclass(frozen=True)
class TrialSpec:
    """What the loop runs for a record: a procedure (core.procedure) the service built. A
    closed-loop trial (``trial``) also becomes the live target; a calibration sweep
    (``sweep``) runs in this same thread, so it loads the loop no more than a trial does.
    ``controller``: whose stopping error the snapshots show. A tracking trial (``tracking``)
    follows a moving target: each period's target comes with its Decision (``target``), is
    shown by the snapshots and recorded with the sample, and never becomes the live target.
    ``end_record``: the record's further fields at the end (called once the procedure is done,
    off the loop thread, by the records' writer; its failure is logged and leaves them out,
    never the end)."""

    id: int
    name: str
    procedure: Procedure
    controller: QPController
    target: Target | None = None
    end_record: Callable[[], dict[str, Any]] | None = None
    kind: str = "trial"  # "trial" | "tracking" | "calibration" (the snapshot says which)

    @classmethod
    def trial(cls, trial_id: int, name: str, target: Target, controller: QPController,
              timeout_s: float, hold_s: float) -> TrialSpec:
        return cls(trial_id, name, TrialProcedure(controller, target, timeout_s, hold_s),
                   controller, target)

    @classmethod
    def tracking(cls, trial_id: int, name: str, procedure: Procedure, controller: QPController,
                 end_record: Callable[[], dict[str, Any]] | None = None) -> TrialSpec:
        """A core.procedure.TrackingProcedure: ends ``completed`` at its trajectory's
        duration; ``end_record`` gives its summary for the record."""
        return cls(trial_id, name, procedure, controller, None, end_record, "tracking")

    @classmethod
    def sweep(cls, trial_id: int, name: str, procedure: Procedure,
              controller: QPController) -> TrialSpec:
        return cls(trial_id, name, procedure, controller, kind="calibration")

    def travelling(self) -> TrialSpec:
        """The spec as it travels to the loop: without the web process's callables (they
        stay with its own spec: ``end_record``, a sweep's ``progress``)."""
        procedure = self.procedure
        if getattr(procedure, "progress", None) is not None:
            procedure = copy.copy(procedure)
            procedure.progress = None
        return dataclasses.replace(self, procedure=procedure, end_record=None)


@dataclass(frozen=True)
class Verdict:
    """What one period of the procedure asks of the runner: command ``decision`` (None:
    nothing this period), or enter ``fault`` (vent, abort the trial with the reason), or
    end the trial ``aborted`` with ``abort`` (a bug in the procedure: the rig is fine)."""

    decision: Decision | None = None
    fault: str | None = None
    abort: str | None = None


class TrialSession:
    """One running trial. ``started_t``: loop time at its start; ``grace_periods``: invalid
    estimates in a row held through (the procedure sees no frame) before it is a fault."""

    def __init__(self, spec: TrialSpec, started_t: float, n_muscles: int,
                 grace_periods: int) -> None:
        self.spec = spec
        self.started_t = started_t
        self.grace_periods = grace_periods
        self.last_command = np.zeros(n_muscles)  # Pa: the last pressures commanded
        self.k = 0  # periods that commanded the board
        self.last_error: float | None = None
        self.moving_target: Any = None  # the last period's target of a tracking trial
        self._invalid_run = 0
        self._recorded: Any = None  # the controller's record already given to a sample

    @property
    def id(self) -> int:
        return self.spec.id

    def step(self, estimate: StateEstimate | None, t: float,
             reading: BoardReading | None) -> Verdict:
        """This period's decision under the fault rules (an invalid estimate after the
        grace, the procedure's own fault, a bug in the procedure)."""
        if estimate is not None and not estimate.valid:
            self._invalid_run += 1
            if self._invalid_run > self.grace_periods:
                return Verdict(fault=estimate.reason or "invalid estimate")
            estimate = None
        elif estimate is not None:
            self._invalid_run = 0
        try:
            decision = self.spec.procedure.step(estimate, t - self.started_t, reading)
        except Exception as exc:  # noqa: BLE001 - a bug in a sweep ends it, not the loop
            log.exception("procedure step failed")
            return Verdict(abort=f"{type(exc).__name__}: {exc}")
        if decision.fault is not None:
            return Verdict(decision, fault=decision.fault)
        if decision.command_pa is not None:
            self.last_command = np.asarray(decision.command_pa, dtype=float)
        if decision.output is not None:
            self.last_error = decision.output.error_norm
        moving = getattr(decision, "target", None)
        if moving is not None:
            self.moving_target = moving
        return Verdict(decision)

    def sample(self, estimate: StateEstimate | None, output: StepOutput | None,
               command: np.ndarray, reading: BoardReading | None, t: float,
               target: Any = None) -> PeriodSample:
        """The record of a period that commanded the board (counted)."""
        self.k += 1
        # This period's record only: a period the controller was not asked (no new frame)
        # leaves the procedure's last one in place, which belongs to an earlier sample.
        record = getattr(self.spec.procedure, "last_record", None)
        if record is self._recorded:
            record = None
        else:
            self._recorded = record
        return PeriodSample(self.spec.id, self.k, t - self.started_t, estimate, output,
                            command, reading, target, dict(record) if record else None)

    def end(self, status: str, reason: str | None,
            time_to_converge_s: float | None = None) -> TrialEnd:
        return TrialEnd(self.spec.id, status, reason, time_to_converge_s, self.last_error,
                        self.last_command, self.spec.end_record)

    def hold_pa(self, status: str, max_pa: np.ndarray) -> np.ndarray | None:
        """The pressures held after an end of ``status``: the last command (the arm stays
        where the trial left it) for an end that holds it, else None (the safe pressure)."""
        if not holds_command(status):
            return None
        return np.clip(self.last_command, 0.0, max_pa)

    def view(self, t: float) -> dict[str, Any]:
        """The snapshot's ``trial`` (with a named controller's last record: the dashboard
        shows a learning controller's per-cycle RMS live)."""
        view = {"id": self.spec.id, "name": self.spec.name, "status": "running",
                "elapsed_s": round(t - self.started_t, 3), "kind": self.spec.kind}
        record = getattr(self.spec.procedure, "last_record", None)
        if record:
            view["controller"] = wire.plain(record)
        return view
