"""The web process's side of its control loop: ``LoopClient`` (``Lab.runner``).

One client, one protocol (app/loop/protocol.py), whichever link carries it
(app/server/supervision/links.py: the loop's own process in production, a thread of this
process over an in-memory channel for the in-process sim). The service, the routes, the
queue, the recorder, the frame store and the calibration use its surface: the loop's status
(``state``, ``fault``, ``target``, ``running_trial_id``, ``latest_estimate``, ``latest_view``)
replaced whole by each message that carries one, the commands (``set_target``,
``start_trial``, ``estop``, ...) sent with a deadline and answered (app/loop/child.py runs
them), and the listeners (``period_listeners``, ``trial_end_listeners``) called here, on the
reader thread (app/server/supervision/inbox.py).

A trial's spec travels pickled: its procedure with a fresh controller (core.controller's
``__reduce__``), without the web process's callables (``end_record``, a sweep's ``progress``),
which stay here and are called here: the recorder calls ``end_record`` once the trial's end
came back with the procedure's final state (a tracking trial's history, a sweep's data),
adopted into the spec's own procedure object first.

Every command carries a deadline, and the loop carries out none after it, so a caller that
got a 503 is never acted for later. The arm's safety does not rest on the loop alone: this
process judges it by its heartbeat and acts for it when it stalls, dies or does not confirm
an e-stop (app/server/supervision/guard.py).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from app.loop import protocol as p
from app.loop.child import Boot
from app.loop.heartbeat import Heartbeat
from app.loop.protocol import ESTOP, LoopState, RunnerError
from app.loop.session import TrialSpec
from app.server.supervision.guard import LoopGuard
from app.server.supervision.inbox import Inbox
from app.server.supervision.links import ProcessLink, ThreadLink
from app.server.supervision.views import LoopViews
from core.devices.base import Frame

__all__ = ["LoopClient", "LoopProcessError", "EStopOutcome"]

log = logging.getLogger("softarm.loop")

_views = itertools.count(1)
IN_PROCESS_STALL_S = 2.0  # the stall rule's floor for the loop as a thread of this process
# ... and for the lock-step sim, whose plant steps only with the loop's periods: a starved loop
# leaves its simulated arm where it is. CI at load 16 held one 4.4 s (a collection of a process
# full of test servers); a deadlocked loop is still caught, 10 s later.
LOCK_STEP_STALL_S = 10.0


class LoopProcessError(RuntimeError):
    """The loop process did not start (the message says why)."""


@dataclasses.dataclass(frozen=True)
class EStopOutcome:
    """What an e-stop did: ``vented`` once a vent was confirmed, by ``by`` ("loop": the loop
    process's reply; "web": this process, through its own handle to the board), with the
    words for the operator (``detail``: what was done, and what failed)."""

    vented: bool
    by: str
    detail: str




class LoopClient:
    """``in_process``: the loop as a thread of this process (``ThreadLink``) rather than a
    process of its own (``ProcessLink``); everything else is the same."""

    def __init__(self, boot: Boot, hub: Any, *, controller: Any, recorder: Any = None,
                 estimator: Any = None, in_process: bool = False, lock_step: bool = False,
                 start_timeout_s: float = 60.0, call_timeout_s: float = 3.0,
                 stall_s: float = 0.2, estop_confirm_s: float = 0.1) -> None:
        self.boot, self.hub, self.recorder, self.controller = boot, hub, recorder, controller
        self.estimator = estimator  # this process's copy (the calibration's rod points)
        self.in_process = in_process
        self.start_timeout_s, self.call_timeout_s = start_timeout_s, call_timeout_s
        # A loop thread of this process waits on its GIL and its collections (20-335 ms holds,
        # bench/README.md issue 22; 0.34 s seen beside Chromium): a longer stall rule there.
        floor = LOCK_STEP_STALL_S if lock_step else IN_PROCESS_STALL_S if in_process else 0.0
        self.stall_s, self.estop_confirm_s = max(stall_s, floor), estop_confirm_s
        self.rate_hz = float(controller.config.rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.n_muscles = int(boot.rig_params.n_muscles)
        self.max_pressures_pa = tuple(float(v) for v in boot.rig_params.max_pressures_pa)
        self.period_listeners: list[Callable[[dict], None]] = []
        self.trial_end_listeners: list[Callable[[int, str], None]] = []
        self.health_checks: list[Callable[[], str | None]] = []  # judged in this process
        # The loop's status, replaced whole by each message that carries it.
        self.status = p.LoopStatus(open_loop_pa=(0.0,) * self.n_muscles)
        self.latest_estimate = None
        self.scheduling: str | None = None  # what the loop's threads were granted
        self.views = LoopViews("")  # the newest frame, from shared memory (named per start)
        self.specs: dict[int, TrialSpec] = {}  # this process's specs of running trials
        self._abandoned: set[int] = set()  # trials whose start this process gave up on
        self._send_lock, self._req = threading.Lock(), itertools.count(1)
        self.link: Any = None
        self._conn_out = self._conn_in = None  # commands to the loop; what it publishes
        self.heartbeat: Heartbeat | None = None
        self.ready_at, self.loop_tid = 0.0, 0  # its Ready: when, and its loop thread's id
        self.stopping, self.dead = False, None  # dead: why not running (resume restarts)
        self.inbox, self.guard = Inbox(self), LoopGuard(self)
        self.pid: int | None = None

    # -- the status --------------------------------------------------------------------------
    @property
    def state(self) -> LoopState:
        return self.status.state

    @property
    def fault(self) -> dict[str, str] | None:
        return self.status.fault

    @property
    def target(self) -> Any:
        return self.status.target

    @property
    def running_trial_id(self) -> int | None:
        return self.status.trial_id

    @property
    def last_end_reason(self) -> str | None:
        return self.status.last_end_reason

    @property
    def open_loop_pa(self) -> np.ndarray:
        return np.array(self.status.open_loop_pa, dtype=float)

    @property
    def local(self) -> Any:
        """The loop's own LoopRunner where it runs in this process (tests reach into its
        rig); None for the loop's own process."""
        return self.link.local if self.link is not None else None

    def take_status(self, status: p.LoopStatus | None) -> None:
        """The loop's word on its status, unless this process has acted for a dead or stalled
        loop (its own status stands until the resume starts a new one)."""
        if status is None or self.dead is not None:
            return
        self.status = status
        if status.trial_id is not None and status.trial_id in self._abandoned:
            # A start this process answered 503 for, run anyway: never under a record that
            # says it did not start (the deadline rule makes this a bug, so stop it loudly).
            self._abandoned.discard(status.trial_id)
            log.error("the loop runs trial %d, whose start was given up; aborting it",
                      status.trial_id)
            self.report_fault(f"trial {status.trial_id} ran after its start was given up")

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the loop and wait for its rig (LoopProcessError: why not). Shared memory is
        named per start: a replaced loop thread removes its own on its way out, not ours."""
        self.boot = dataclasses.replace(
            self.boot, view_name=f"softarm-view-{os.getpid()}-{next(_views)}")
        self.views = LoopViews(self.boot.view_name)
        link = ThreadLink() if self.in_process else ProcessLink()
        conn_out, conn_in = link.open()
        first: Any = None
        try:
            conn_out.send(self.boot)
            deadline = time.monotonic() + self.start_timeout_s
            while time.monotonic() < deadline:
                if conn_in.poll(0.2):
                    msg = conn_in.recv()
                    if isinstance(msg, (p.Ready, p.BootFailed)):
                        first = msg
                        break
                    continue  # periods before Ready: the status comes with the next ones
                if link.poll() is not None:
                    break
        except (EOFError, OSError):
            first = None
        if not isinstance(first, p.Ready):
            why = (first.why if isinstance(first, p.BootFailed)
                   else f"exited with code {link.poll()}" if link.poll() is not None
                   else f"was not ready within {self.start_timeout_s:g} s")
            link.kill()
            for conn in (conn_out, conn_in):
                conn.close()
            raise LoopProcessError(f"{link.name} did not start: {why}")
        self.link, self._conn_out, self._conn_in = link, conn_out, conn_in
        self.pid = link.pid
        self.scheduling = first.scheduling or None
        self.heartbeat = Heartbeat(first.heartbeat_name) if first.heartbeat_name else None
        self.ready_at, self.loop_tid = time.monotonic(), first.loop_tid
        self.dead, self.stopping = None, False
        self.status = p.LoopStatus(open_loop_pa=(0.0,) * self.n_muscles)
        threading.Thread(target=self.inbox.read, args=(link, conn_in),
                         name="softarm-loop-reader", daemon=True).start()
        self.guard.watch()
        log.info("%s; its threads run at %s", link.who,
                 self.scheduling or "an unknown scheduling")

    def stop(self, timeout_s: float = 5.0) -> None:
        self.stopping = True
        link = self.link
        if link is None:
            return
        try:
            self.send(p.Stop())
        except RunnerError:
            pass
        link.stop(timeout_s)
        self.views.close()
        self.inbox.fail_pending("the control loop stopped")

    def close_channel(self) -> None:
        """Before a restart: the old loop's channel, heartbeat and view closed."""
        for conn in (self._conn_out, self._conn_in):
            if conn is not None:
                conn.close()
        if self.heartbeat is not None:
            self.heartbeat.close()
            self.heartbeat = None
        self.views.close()

    @property
    def alive(self) -> bool:
        """True while the loop runs, and while it is dead and awaits the operator's resume
        (the routes answer, show the fault and take the resume that restarts it)."""
        return self.link is not None and not self.stopping and (
            self.dead is not None or self.link.poll() is None)

    @property
    def state_source(self) -> str:
        return self.boot.state_source

    @property
    def latest_view(self) -> tuple[Frame, Any] | None:
        """The newest frame with its own estimate (app/server/supervision/views.py)."""
        return self.views.latest() if self.boot.state_source == "vision" else None

    @latest_view.setter
    def latest_view(self, view: Any) -> None:
        self.views.forget()

    # -- commands ----------------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        conn = self._conn_out
        if conn is None:
            raise RunnerError("the control loop is not running")
        try:
            with self._send_lock:
                conn.send(msg)
        except (BrokenPipeError, EOFError, OSError) as exc:
            raise RunnerError(f"the control loop is gone ({exc})") from exc

    def call(self, command: p.Command, timeout_s: float | None = None) -> Any:
        """Send ``command`` with a deadline ``timeout_s`` from now and wait for its reply.
        TimeoutError when none came: the loop carries out nothing after the deadline; a start
        it made just before and answered too late is stopped when its status shows it
        (``_abandoned``), and a loop that went silent is acted for by the stall rule."""
        if self.dead is not None:
            raise RunnerError(f"the loop is in state {self.state} ({self.dead}); resume first")
        timeout = self.call_timeout_s if timeout_s is None else timeout_s
        req = next(self._req)
        done, box = self.inbox.expect(req)
        try:
            self.send(p.Call(req, command, p.deadline_in(timeout)))
            # Half a second past the deadline for a reply already on its way; a start the loop
            # made just before it and answered later still is caught by its status.
            if not done.wait(timeout + 0.5):
                raise TimeoutError(f"the control loop did not answer "
                                   f"{type(command).__name__} before its deadline; it was "
                                   "not carried out")
        finally:
            self.inbox.forget(req)
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def set_target(self, target: Any) -> None:
        self.call(p.SetTarget(target))

    def set_open_loop(self, pressures_pa: tuple[float, ...]) -> None:
        """Setpoints (N,), Pa, held while idle (checked by the service, and by the loop)."""
        self.call(p.SetOpenLoop(tuple(float(v) for v in pressures_pa)))

    def set_controller(self, controller: Any) -> None:
        self.call(p.SetController(controller))
        self.controller = controller

    def apply_model(self, controller: Any, rig_params: Any) -> None:
        """A calibration's model for the loop's controller and estimator."""
        self.call(p.ApplyModel(controller, rig_params))
        self.controller = controller
        self.boot = dataclasses.replace(self.boot, rig_params=rig_params,
                                        controller_config=controller.config)
        if self.estimator is not None:
            from core.vision.estimator import MarkerEstimator

            self.estimator = MarkerEstimator(rig_params)

    def swap_twin(self, endpoints: Any, pid: int | None) -> None:
        """A restarted twin's devices for the loop (a dead loop gets them when the resume
        starts it again)."""
        if self.dead is None:
            self.call(p.SwapTwin(endpoints, pid), timeout_s=15.0)
        self.boot = dataclasses.replace(self.boot, endpoints=endpoints, twin_pid=pid)

    def start_trial(self, spec: TrialSpec) -> None:
        self.specs[spec.id] = spec
        try:
            self.call(p.StartTrial(spec.travelling()))
        except TimeoutError:
            # Given up: the loop will not start it after its deadline; should it have started
            # it just before, its status says so and the trial is stopped (take_status).
            self.specs.pop(spec.id, None)
            self._abandoned.add(spec.id)
            raise
        except BaseException:
            self.specs.pop(spec.id, None)
            raise

    def raise_in_step(self, exc: BaseException | None) -> None:
        """Test hook: the loop's periods raise ``exc`` (None clears it; a BaseException ends
        the loop thread, and with it the loop process)."""
        self.call(p.RaiseInStep(exc))

    def stop_trial(self, trial_id: int) -> bool:
        return bool(self.call(p.StopTrial(trial_id)))

    def resume(self, clear: str | None = None) -> None:
        if self.dead is not None:
            if clear is not None and clear != str(self.state):
                raise RunnerError(f"the loop is in state {self.state}, not {clear}; nothing "
                                  "was cleared")
            self.guard.restart()
            return
        self.call(p.Resume(clear))

    def estop(self, reason: str = "e-stop") -> EStopOutcome:
        """Vent, and say what was done. The loop vents at once (its reader thread to the vent
        thread, never behind a call) and confirms; without its confirmation within
        ``estop_confirm_s`` this process stops it and vents the board itself."""
        if self.dead is not None:
            return self.guard.take_over(reason, ESTOP)
        req = next(self._req)
        done, box = self.inbox.expect(req)
        try:
            self.send(p.EStop(req, reason))
            confirmed = done.wait(self.estop_confirm_s)
        except RunnerError:
            confirmed = False
        finally:
            self.inbox.forget(req)
        if confirmed and box and box[0][0]:
            return EStopOutcome(True, "loop", "vented by the control loop")
        if confirmed and box:
            # The loop is alive and sent the vent; the board did not confirm it.
            error = box[0][1]
            return EStopOutcome(False, "loop", f"the control loop sent the vent but {error}; "
                                "it vents again on its next period, and the board's "
                                "watchdog vents a board that hears no command")
        why = (f"the control loop did not confirm the vent within "
               f"{self.estop_confirm_s * 1e3:.0f} ms")
        return self.guard.take_over(f"{reason}: {why}", ESTOP)

    def report_fault(self, reason: str) -> None:
        try:
            self.send(p.ReportFault(reason))
        except RunnerError:
            log.warning("fault %r: the control loop is gone", reason)
