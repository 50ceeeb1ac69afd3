"""One simulated trial as a picklable task, for ``app.cli.cluster.run_tasks``.

A ``TrialTask`` carries everything its result depends on: the rig (plant and model), the target
(computed once per target by whoever plans the tasks, so every worker gets the same one), the
trial spec with its own seed, and the controller configuration. Nothing about a trial depends on
which worker runs it or when, which is what makes a sweep's results the same bit for bit on any
number of workers. ``group`` places the result in the experiment's tables (e.g. the sweep point
index and the target pressure); ``label`` names it in a failure report.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from core.experiments import (
    TrackingOptions,
    TrackingResult,
    TrialResult,
    TrialSpec,
    run_tracking,
    run_trial,
)
from core.loop import Target
from core.params import ControllerParams, RigParams
from core.trajectory import Trajectory

__all__ = ["TrialTask", "run_task", "task_label", "TrackingTask", "run_tracking_task"]


@dataclass(frozen=True)
class TrialTask:
    group: tuple[Any, ...]
    label: str
    rig: RigParams
    target: Target
    spec: TrialSpec
    controller: ControllerParams | None = None

    def describe(self) -> dict[str, Any]:
        """The task as plain data, for a failure's record in the results JSON."""
        out = {"label": self.label, "seed": self.spec.seed,
               "spec": dataclasses.asdict(self.spec)}
        if self.controller is not None:
            out["controller"] = dataclasses.asdict(self.controller)
        return out


def run_task(task: TrialTask) -> TrialResult:
    return run_trial(task.rig, task.target, task.spec, task.controller)


def task_label(task: TrialTask) -> str:
    return f"{task.label} (seed {task.spec.seed})"


@dataclass(frozen=True)
class TrackingTask:
    """A tracking trial (issue 26) as a picklable task: like ``TrialTask``, with the trajectory
    (its table of shapes computed once by the planner) and the tracking options."""

    group: tuple[Any, ...]
    label: str
    rig: RigParams
    trajectory: Trajectory
    spec: TrialSpec
    controller: ControllerParams | None = None
    options: TrackingOptions = TrackingOptions()

    def describe(self) -> dict[str, Any]:
        out = {"label": self.label, "seed": self.spec.seed,
               "spec": dataclasses.asdict(self.spec), "trajectory": self.trajectory.spec(),
               "options": dataclasses.asdict(self.options)}
        if self.controller is not None:
            out["controller"] = dataclasses.asdict(self.controller)
        return out


def run_tracking_task(task: TrackingTask) -> TrackingResult:
    return run_tracking(task.rig, task.trajectory, task.spec, task.controller, task.options)
