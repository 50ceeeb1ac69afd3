"""The one protocol between the web process and the loop process: every message, both ways.

Like viser's wire messages, every command, reply, event and status is a frozen dataclass
declared here and nowhere else; both sides send these objects (pickled on a
``multiprocessing.connection`` pipe) and match on their types. Adding a command is one
dataclass here and one ``case`` in the loop's handler (app/loop/handlers.py,
``LoopCommands.run``); tests/server/test_loop_protocol.py fails for a command without a case.

Deadlines: every ``Call`` carries ``deadline``, a time on the host's monotonic clock
(CLOCK_MONOTONIC is one clock for every process of a Linux host). The loop carries a command
out only while its deadline has not passed, checked on the loop thread just before it acts
(app/loop/commands.py): a command the web side gave up on (its caller got a 503 and moved on)
is never carried out later, whatever held it in the pipe (a stopped or starved loop process).

Commands down (web → loop): the ``Command`` subclasses, each inside a ``Call``; ``EStop`` and
``ReportFault`` are handled at once on the loop process's reader thread, never behind a call.
Messages up (loop → web): ``Ready`` or ``BootFailed`` first, then ``Period`` each period,
``Event``, ``SampleRow``, ``Progress``, ``TrialEnded`` and a ``Reply`` for each ``Call``.
Every message up that changes the loop's state carries the whole ``LoopStatus``, which the web
side replaces whole (never a field-by-field mirror).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

__all__ = [
    "LoopStatus", "Command", "SetTarget", "SetOpenLoop", "SetController", "ApplyModel",
    "StartTrial", "StopTrial", "Resume", "SwapTwin", "RaiseInStep", "EStop", "ReportFault",
    "Stop", "Call", "Ready", "BootFailed", "Period", "Event", "SampleRow", "Progress",
    "TrialEnded", "Reply", "EStopDone", "COMMANDS", "deadline_in", "DeadlinePassed",
    "LoopState", "RunnerError", "IDLE", "RUNNING", "FAULT", "ESTOP",
]


class LoopState(StrEnum):
    """The loop's state (a str: the snapshot and /api/state carry its value)."""

    IDLE = "idle"  # open loop: the operator's setpoints (vented at start)
    RUNNING = "running"  # a procedure (trial or sweep) commands the board
    FAULT = "fault"  # vented after a fault; only an operator's resume re-arms
    ESTOP = "estop"  # vented by the e-stop; only an operator's resume re-arms


IDLE, RUNNING, FAULT, ESTOP = (LoopState.IDLE, LoopState.RUNNING, LoopState.FAULT,
                               LoopState.ESTOP)


class RunnerError(RuntimeError):
    """A command the loop refuses in its current state (the API answers 409)."""


class DeadlinePassed(RunnerError):
    """A command reached the loop after its deadline: it was not carried out."""


def deadline_in(seconds: float) -> float:
    """The deadline ``seconds`` from now on the host's monotonic clock."""
    return time.monotonic() + float(seconds)


# -- the loop's status, replaced whole -----------------------------------------------------
@dataclass(frozen=True)
class LoopStatus:
    """What the web process knows of the loop: its state, its fault, the running trial, the
    live target, the last trial's end reason and the idle setpoints (Pa, one per muscle)."""

    state: LoopState = LoopState.IDLE
    fault: dict[str, str] | None = None
    trial_id: int | None = None
    target: Any = None  # core.loop.Target
    last_end_reason: str | None = None
    open_loop_pa: tuple[float, ...] = ()


# -- commands (web → loop), each inside a Call ---------------------------------------------
@dataclass(frozen=True)
class Command:
    """A command the loop thread carries out (its ``case`` in app/loop/handlers.py)."""


@dataclass(frozen=True)
class SetTarget(Command):
    target: Any  # core.loop.Target


@dataclass(frozen=True)
class SetOpenLoop(Command):
    pressures_pa: tuple[float, ...]


@dataclass(frozen=True)
class SetController(Command):
    controller: Any  # core.controller.QPController (travels as its construction)


@dataclass(frozen=True)
class ApplyModel(Command):
    controller: Any
    rig_params: Any  # core.params.RigParams


@dataclass(frozen=True)
class StartTrial(Command):
    spec: Any  # app.loop.runner.TrialSpec, without the web process's callables


@dataclass(frozen=True)
class StopTrial(Command):
    trial_id: int


@dataclass(frozen=True)
class Resume(Command):
    clear: str | None = None


@dataclass(frozen=True)
class SwapTwin(Command):
    endpoints: Any  # core.twin.TwinEndpoints
    pid: int | None = None


@dataclass(frozen=True)
class RaiseInStep(Command):
    """Test hook: every period raises ``exc`` until cleared (None)."""

    exc: BaseException | None = None


# Every command declared above (a new one is listed by being declared: no list to keep).
COMMANDS: tuple[type[Command], ...] = tuple(Command.__subclasses__())


@dataclass(frozen=True)
class Call:
    """One command with its request number and its deadline (host monotonic clock)."""

    req: int
    command: Command
    deadline: float


# -- handled at once, on the loop process's reader thread ----------------------------------
@dataclass(frozen=True)
class EStop:
    """Vent now; answered with ``EStopDone`` once the vent is on the board (or failed)."""

    req: int
    reason: str = "e-stop"


@dataclass(frozen=True)
class ReportFault:
    """A fault found in the web process (the records cannot be written, a twin's death):
    the loop vents and enters ``fault`` with ``reason``."""

    reason: str


@dataclass(frozen=True)
class Stop:
    """Stop the loop (it vents on its way out) and exit."""


# -- messages up (loop → web) --------------------------------------------------------------
@dataclass(frozen=True)
class Ready:
    max_pressures_pa: tuple[float, ...]
    dt: float
    heartbeat_name: str  # the shared-memory block the loop thread stamps each period
    scheduling: str = ""  # the scheduling the loop's threads were granted, in words
    loop_tid: int = 0  # the loop thread's Linux thread id (a stall's words read its state)


@dataclass(frozen=True)
class BootFailed:
    why: str


@dataclass(frozen=True)
class Period:
    snap: dict[str, Any]
    status: LoopStatus
    estimate: Any = None  # core.estimation.StateEstimate
    view: tuple[int, Any] | None = None  # (frame index, its estimate): the frame is in shm


@dataclass(frozen=True)
class Event:
    event: str
    trial_id: int | None = None
    reason: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SampleRow:
    period: Any  # app.loop.runner.PeriodSample


@dataclass(frozen=True)
class Progress:
    trial_id: int
    done: int
    total: int


@dataclass(frozen=True)
class TrialEnded:
    end: Any  # app.loop.runner.TrialEnd
    procedure: Any  # the procedure as it ended (a tracking trial's history, a sweep's data)
    events: tuple[Event, ...]
    status: LoopStatus


@dataclass(frozen=True)
class Reply:
    req: int
    ok: bool
    value: Any
    status: LoopStatus


@dataclass(frozen=True)
class EStopDone:
    """The loop vented (``vented``), or says what failed (``error``)."""

    req: int
    vented: bool
    error: str | None
    status: LoopStatus
