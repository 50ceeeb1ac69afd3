"""The web process's side of the loop process (``Settings.loop_process``): ``LoopProcess``.

It stands where ``LoopRunner`` stands (``Lab.runner``), with the same surface the service, the
routes, the queue, the recorder, the frame store and the calibration use: the loop's state
(``state``, ``fault``, ``target``, ``running_trial_id``, ``latest_estimate``, ``latest_view``)
mirrored from what the loop process sends each period, the commands (``set_target``,
``start_trial``, ``estop``, ...) sent down a pipe and answered (app/loop/child.py runs
them), and the listeners (``period_listeners``, ``trial_end_listeners``) called here, on the
reader thread, as the loop thread calls them in-process.

A trial's spec travels pickled: its procedure with a fresh controller (core.controller's
``__reduce__``), without the web process's callables (``end_record``, a sweep's ``progress``),
which stay here and are called here: the recorder calls ``end_record`` once the trial's end
came back with the procedure's final state (a tracking trial's history, a sweep's data),
adopted into the spec's own procedure object first.

Every message both ways is a dataclass of app/loop/protocol.py. The loop's status comes whole
with every period, reply and trial end (``LoopStatus``) and replaces the one held here; every
command carries a deadline, and the loop carries out none after it, so a caller that got a
503 is never acted for later.

The arm's safety does not rest on the loop process alone. This process judges it by its
periods (its heartbeat in shared memory, app/loop/heartbeat.py, stamped by the loop thread):
none for ``stall_s`` (stopped, starved, deadlocked) and this process acts itself. So it does
when the loop process dies (killed, a crash in a driver's C code), and when an e-stop is not
confirmed by the loop within ``estop_confirm_s``: it stops the loop process (SIGKILL: nothing
it had queued is carried out), vents the board through its own handle (the twin's pty or the
Arduino's port; on the in-process sim the board died with it), ends a running trial
``aborted`` with the reason, and shows ``fault`` (``estop`` for an e-stop) with a reason that
says what was done and what failed. The operator's resume starts a new loop process.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.loop import protocol as p
from app.loop import snapshot as wire
from app.loop.child import Boot
from app.loop.heartbeat import Heartbeat
from app.loop.protocol import ESTOP, FAULT, IDLE, RUNNING, LoopState, RunnerError
from app.loop.runner import TrialEnd, TrialSpec
from app.server.supervision.views import LoopViews
from app.server.supervision.watchdog import kill_now, stalled, vent_from_web
from core.devices.base import Frame

__all__ = ["LoopProcess", "LoopProcessError", "EStopOutcome"]

log = logging.getLogger("softarm.loop")

_views = itertools.count(1)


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


class LoopProcess:
    def __init__(self, boot: Boot, hub: Any, *, controller: Any, recorder: Any = None,
                 estimator: Any = None, start_timeout_s: float = 60.0,
                 call_timeout_s: float = 3.0, stall_s: float = 0.2,
                 estop_confirm_s: float = 0.1) -> None:
        self.boot = dataclasses.replace(
            boot, view_name=boot.view_name or f"softarm-view-{os.getpid()}-{next(_views)}")
        self.hub = hub
        self.recorder = recorder
        self.controller = controller
        # The web process's copy (the calibration's rod points); the loop process has its own.
        self.estimator = estimator
        self.start_timeout_s = start_timeout_s
        self.call_timeout_s = call_timeout_s
        self.stall_s = stall_s
        self.estop_confirm_s = estop_confirm_s
        self.rate_hz = float(controller.config.rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.n_muscles = int(boot.rig_params.n_muscles)
        self.max_pressures_pa = tuple(float(v) for v in boot.rig_params.max_pressures_pa)
        self.period_listeners: list[Callable[[dict], None]] = []
        self.trial_end_listeners: list[Callable[[int, str], None]] = []
        self.health_checks: list[Callable[[], str | None]] = []  # judged in the loop process
        self.fault_context: Callable[[], str | None] | None = None
        # The loop's status, replaced whole by each message that carries it.
        self.status = p.LoopStatus(open_loop_pa=(0.0,) * self.n_muscles)
        self.latest_estimate = None
        self.scheduling: str | None = None  # what the loop's threads were granted
        self._last_command = np.zeros(self.n_muscles)
        self.views = LoopViews(self.boot.view_name)  # the newest frame, from shared memory
        self._specs: dict[int, TrialSpec] = {}
        self._abandoned: set[int] = set()  # trials whose start this process gave up on
        self._pending: dict[int, tuple[threading.Event, list]] = {}
        self._pending_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._req = itertools.count(1)
        self._proc: Any = None
        self._conn_out: Any = None  # commands, to the loop process
        self._conn_in: Any = None  # what it publishes
        self._heartbeat: Heartbeat | None = None
        self._ready_at = 0.0
        self._loop_tid = 0  # the loop thread's Linux thread id, from Ready
        self._reader: threading.Thread | None = None
        self._stopping = False
        self._dead: str | None = None
        self._dead_lock = threading.Lock()  # one take-over at a time (stall, e-stop, death)
        self._restart_lock = threading.Lock()
        self._watching = False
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

    def _take_status(self, status: p.LoopStatus | None) -> None:
        """The loop's word on its status, unless this process has acted for a dead or stalled
        loop process (its own status stands until the resume starts a new one)."""
        if status is None or self._dead is not None:
            return
        self.status = status
        if status.trial_id is not None and status.trial_id in self._abandoned:
            # A start this process answered 503 for, run anyway: never under a record that
            # says it did not start (the deadline rule makes this a bug, so stop it loudly).
            self._abandoned.discard(status.trial_id)
            log.error("the loop process runs trial %d, whose start was given up; aborting it",
                      status.trial_id)
            self.report_fault(f"trial {status.trial_id} ran after its start was given up")

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the loop process and wait for its rig (LoopProcessError: why not). It runs
        in a session of its own, as the twin does: a terminal's Ctrl-C reaches only the
        server, which then stops it in order (the loop vents on its way out)."""
        from multiprocessing.connection import Connection

        cmd_r, cmd_w = os.pipe()
        pub_r, pub_w = os.pipe()
        proc = subprocess.Popen([sys.executable, "-m", "app.loop.child", str(cmd_r),
                                 str(pub_w)], pass_fds=(cmd_r, pub_w), start_new_session=True,
                                cwd=Path(__file__).resolve().parents[3])
        # Only the loop process holds its ends: its end of the command pipe reads EOF when this
        # process dies, and this end of the publish pipe when it does.
        os.close(cmd_r)
        os.close(pub_w)
        conn_out = Connection(cmd_w, readable=False)
        conn_in = Connection(pub_r, writable=False)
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
                if proc.poll() is not None:
                    break
        except (EOFError, OSError):
            first = None
        if not isinstance(first, p.Ready):
            why = (first.why if isinstance(first, p.BootFailed)
                   else f"exited with code {proc.poll()}" if proc.poll() is not None
                   else f"was not ready within {self.start_timeout_s:g} s")
            self._kill(proc)
            for conn in (conn_out, conn_in):
                conn.close()
            raise LoopProcessError(f"the control loop process did not start: {why}")
        self._proc, self._conn_out, self._conn_in = proc, conn_out, conn_in
        self.pid = proc.pid
        self.scheduling = first.scheduling or None
        self._heartbeat = Heartbeat(first.heartbeat_name) if first.heartbeat_name else None
        self._ready_at = time.monotonic()
        self._loop_tid = first.loop_tid
        self._dead = None
        self._stopping = False
        self.status = p.LoopStatus(open_loop_pa=(0.0,) * self.n_muscles)
        self._reader = threading.Thread(target=self._read, args=(proc, conn_in),
                                        name="softarm-loop-reader", daemon=True)
        self._reader.start()
        if not self._watching:
            self._watching = True
            threading.Thread(target=self._watch, name="softarm-loop-watch",
                             daemon=True).start()
            if self.health_checks:
                threading.Thread(target=self._check_health, name="softarm-loop-health",
                                 daemon=True).start()
        log.info("control loop process pid %d; its threads run at %s", proc.pid,
                 self.scheduling or "an unknown scheduling")

    def _check_health(self) -> None:
        """Checks of this process (a twin it did not start): a reason is reported to the loop
        process once while the loop is armed (it vents and records the fault)."""
        reported: str | None = None
        while not self._stopping:
            if self.state in (IDLE, RUNNING) and self._dead is None:
                reason = next((r for r in (check() for check in self.health_checks)
                               if r is not None), None)
                if reason is not None and reason != reported:
                    self.report_fault(reason)
                reported = reason
            elif self.state not in (IDLE, RUNNING):
                reported = None
            time.sleep(self.dt)

    def _watch(self) -> None:
        """The loop process judged by its periods: no heartbeat for ``stall_s`` is a fault
        this process acts on (the heartbeat is read fresh, so a wait of this process for a
        CPU or the GIL delays the judgement but never makes a live loop look stalled)."""
        step = min(0.02, self.stall_s / 5)
        while True:
            time.sleep(step)
            try:
                self._look()
            except Exception:  # noqa: BLE001 - the watch must outlive any one look
                log.exception("loop watch: one look failed")

    def _look(self) -> None:
        """One look at the heartbeat (app/server/supervision/watchdog.py): a stalled loop
        process is acted for."""
        hb, proc = self._heartbeat, self._proc
        if self._stopping or self._dead is not None or hb is None or proc is None:
            return
        why = stalled(hb, proc, self._ready_at, self.stall_s, self._loop_tid)
        if why is not None:
            self._take_over(why, FAULT, proc=proc, unless_dead=True)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping = True
        proc = self._proc
        if proc is None:
            return
        try:
            self._send(p.Stop())
        except RunnerError:
            pass
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._kill(proc)
        if self._reader is not None:
            self._reader.join(timeout_s)
        self.views.close()
        self._fail_pending("the control loop stopped")

    @staticmethod
    def _kill(proc: Any) -> None:
        for signal_it in (proc.terminate, proc.kill):
            if proc.poll() is not None:
                return
            signal_it()
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                continue

    @property
    def alive(self) -> bool:
        """True while the loop process runs, and while it is dead and awaits the operator's
        resume (the routes answer, show the fault and take the resume that restarts it)."""
        return self._proc is not None and not self._stopping and (
            self._dead is not None or self._proc.poll() is None)

    @property
    def dead(self) -> str | None:
        """Why the loop process is not running (it died, or stalled and was stopped; the
        operator's resume starts it again)."""
        return self._dead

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
    def _send(self, msg: Any) -> None:
        conn = self._conn_out
        if conn is None:
            raise RunnerError("the control loop is not running")
        try:
            with self._send_lock:
                conn.send(msg)
        except (BrokenPipeError, EOFError, OSError) as exc:
            raise RunnerError(f"the control loop process is gone ({exc})") from exc

    def _call(self, command: p.Command, timeout_s: float | None = None) -> Any:
        """Send ``command`` with a deadline ``timeout_s`` from now and wait for its reply.
        TimeoutError when none came: the loop carries out nothing after the deadline; a start
        it made just before and answered too late is stopped when its status shows it
        (``_abandoned``), and a loop that went silent is acted for by the stall rule."""
        if self._dead is not None:
            raise RunnerError(f"the loop is in state {self.state} ({self._dead}); resume first")
        timeout = self.call_timeout_s if timeout_s is None else timeout_s
        req = next(self._req)
        done = threading.Event()
        box: list = []
        with self._pending_lock:
            self._pending[req] = (done, box)
        try:
            self._send(p.Call(req, command, p.deadline_in(timeout)))
            # Half a second past the deadline for a reply already on its way; a start the loop
            # made just before it and answered later still is caught by its status.
            if not done.wait(timeout + 0.5):
                raise TimeoutError(f"the control loop process did not answer "
                                   f"{type(command).__name__} before its deadline; it was "
                                   "not carried out")
        finally:
            with self._pending_lock:
                self._pending.pop(req, None)
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def submit(self, fn: Callable[[], Any], timeout_s: float = 3.0) -> Any:
        raise RunnerError("the loop runs in its own process (loop_process): it takes the "
                          "commands of app/loop/protocol.py, not functions")

    def set_target(self, target: Any) -> None:
        self._call(p.SetTarget(target))

    def set_open_loop(self, pressures_pa: tuple[float, ...]) -> None:
        pressures = tuple(float(v) for v in pressures_pa)
        if len(pressures) != self.n_muscles:
            raise ValueError(f"set_open_loop needs {self.n_muscles} pressures, "
                             f"got {len(pressures)}")
        self._call(p.SetOpenLoop(pressures))

    def set_controller(self, controller: Any) -> None:
        self._call(p.SetController(controller))
        self.controller = controller

    def apply_model(self, controller: Any, rig_params: Any) -> None:
        """A calibration's model for the loop process's controller and estimator."""
        self._call(p.ApplyModel(controller, rig_params))
        self.controller = controller
        self.boot = dataclasses.replace(self.boot, rig_params=rig_params,
                                        controller_config=controller.config)
        if self.estimator is not None:
            from core.vision.estimator import MarkerEstimator

            self.estimator = MarkerEstimator(rig_params)

    def swap_twin(self, endpoints: Any, pid: int | None) -> None:
        """A restarted twin's devices for the loop process (a dead loop process gets them when
        the resume starts it again)."""
        if self._dead is None:
            self._call(p.SwapTwin(endpoints, pid), timeout_s=15.0)
        self.boot = dataclasses.replace(self.boot, endpoints=endpoints, twin_pid=pid)

    def start_trial(self, spec: TrialSpec) -> None:
        self._specs[spec.id] = spec
        try:
            self._call(p.StartTrial(self._travelling(spec)))
        except TimeoutError:
            # Given up: the loop will not start it after its deadline; should it have started
            # it just before, its status says so and the trial is stopped (_take_status).
            self._specs.pop(spec.id, None)
            self._abandoned.add(spec.id)
            raise
        except BaseException:
            self._specs.pop(spec.id, None)
            raise

    @staticmethod
    def _travelling(spec: TrialSpec) -> TrialSpec:
        """The spec as it travels: no callables of this process (they stay in ``_specs``)."""
        procedure = spec.procedure
        if getattr(procedure, "progress", None) is not None:
            procedure = copy.copy(procedure)
            procedure.progress = None
        return dataclasses.replace(spec, procedure=procedure, end_record=None)

    def raise_in_step(self, exc: BaseException | None) -> None:
        """Test hook: the loop process's periods raise ``exc`` (None clears it), as
        ``LoopRunner.step_hook`` does in-process (an Exception is a fault in the step; a
        BaseException ends the loop thread, and with it the loop process)."""
        self._call(p.RaiseInStep(exc))

    def stop_trial(self, trial_id: int) -> bool:
        return bool(self._call(p.StopTrial(trial_id)))

    def resume(self, clear: str | None = None) -> None:
        if self._dead is not None:
            if clear is not None and clear != str(self.state):
                raise RunnerError(f"the loop is in state {self.state}, not {clear}; nothing "
                                  "was cleared")
            self._restart()
            return
        self._call(p.Resume(clear))

    def estop(self, reason: str = "e-stop", wait_s: float = 0.05) -> EStopOutcome:
        """Vent, and say what was done. The loop process vents at once (its reader thread to
        the vent thread, never behind a call) and confirms; without its confirmation within
        ``estop_confirm_s`` this process stops it and vents the board itself."""
        if self._dead is not None:
            return self._take_over(reason, ESTOP)  # type: ignore[return-value]
        req = next(self._req)
        done = threading.Event()
        box: list = []
        with self._pending_lock:
            self._pending[req] = (done, box)
        try:
            self._send(p.EStop(req, reason))
            confirmed = done.wait(self.estop_confirm_s)
        except RunnerError:
            confirmed = False
        finally:
            with self._pending_lock:
                self._pending.pop(req, None)
        if confirmed and box and box[0][0]:
            return EStopOutcome(True, "loop", "vented by the control loop")
        if confirmed and box:
            # The loop is alive and sent the vent; the board did not confirm it.
            error = box[0][1]
            return EStopOutcome(False, "loop", f"the control loop sent the vent but {error}; "
                                "it vents again on its next period, and the board's "
                                "watchdog vents a board that hears no command")
        why = (f"the control loop process did not confirm the vent within "
               f"{self.estop_confirm_s * 1e3:.0f} ms")
        return self._take_over(f"{reason}: {why}", ESTOP)  # type: ignore[return-value]

    def report_fault(self, reason: str) -> None:
        try:
            self._send(p.ReportFault(reason))
        except RunnerError:
            log.warning("fault %r: the loop process is gone", reason)

    # -- what the loop process publishes (reader thread) -------------------------------------
    def _read(self, proc: Any, conn: Any) -> None:
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # noqa: BLE001 - one message that cannot be read
                log.exception("loop process: unreadable message")
                continue
            try:
                self._dispatch(msg)
            except Exception:  # noqa: BLE001 - a listener's bug is not the loop's death
                log.exception("loop process: handling %s failed", type(msg).__name__)
        try:
            proc.wait(2.0)
        except subprocess.TimeoutExpired:
            pass
        if not self._stopping:
            self._died(proc)

    def _dispatch(self, msg: Any) -> None:
        match msg:
            case p.Period(snap=snap, status=status, estimate=estimate, view=view_meta):
                if self._dead is not None:
                    return  # a stopped loop's last words: this process's status stands
                self._take_status(status)
                if estimate is not None:
                    self.latest_estimate = estimate
                if view_meta is not None:
                    self.views.estimate_of(*view_meta)
                command = snap.get("command_kpa") if isinstance(snap, dict) else None
                if command is not None:
                    self._last_command = np.asarray(command, float) * 1e3
                self._last_snap = snap
                self.hub.publish_snapshot(snap)
                for fn in self.period_listeners:
                    try:
                        fn(snap)
                    except Exception:  # noqa: BLE001
                        log.exception("period listener failed")
            case p.Event(event=event, trial_id=tid, reason=reason, extra=extra):
                self.hub.publish_event(event, tid, reason, **extra)
            case p.SampleRow(period=period):
                if self.recorder is not None:
                    self.recorder.sample(period)
            case p.Progress(trial_id=tid, done=n_done, total=total):
                spec = self._specs.get(tid)
                progress = getattr(spec.procedure, "progress", None) if spec else None
                if progress is not None:
                    progress(n_done, total)
            case p.TrialEnded(end=end, procedure=procedure, events=events, status=status):
                self._take_status(status)
                self._trial_ended(end, procedure, events)
            case p.Reply(req=req, ok=ok, value=value, status=status):
                self._take_status(status)
                self._answer(req, (ok, value))
            case p.EStopDone(req=req, vented=vented, error=error, status=status):
                self._take_status(status)
                self._answer(req, (vented, error))
            case _:
                log.error("loop process: unknown message %s", type(msg).__name__)

    def _answer(self, req: int, answer: tuple) -> None:
        with self._pending_lock:
            pending = self._pending.get(req)
        if pending is not None:
            pending[1].append(answer)
            pending[0].set()

    def _trial_ended(self, end: TrialEnd, procedure: Any, events: tuple) -> None:
        spec = self._specs.pop(end.trial_id, None)
        if spec is not None and procedure is not None:
            _adopt(spec.procedure, procedure)
        if spec is not None and spec.end_record is not None:
            end = dataclasses.replace(end, more=spec.end_record)
        hub = self.hub

        def announce() -> None:
            for ev in events:
                hub.publish_event(ev.event, ev.trial_id, ev.reason, **ev.extra)

        if self.recorder is not None:
            self.recorder.trial_ended(end, after=announce)
        else:
            announce()
        for fn in self.trial_end_listeners:
            try:
                fn(end.trial_id, end.status)
            except Exception:  # noqa: BLE001
                log.exception("trial-end listener failed")

    # -- acting for the loop process ---------------------------------------------------------
    def _died(self, proc: Any) -> None:
        code = proc.poll()
        self._take_over(f"the control loop process died (pid {proc.pid}, exit code {code})",
                        FAULT, proc=proc, unless_dead=True)

    def _take_over(self, reason: str, state: LoopState, proc: Any = None,
                   unless_dead: bool = False) -> EStopOutcome | None:
        """Act for a loop process that died, stalled or did not confirm an e-stop: stop it
        (nothing it queued is carried out), vent the board from here, end a running trial
        ``aborted``, and show ``state`` with a reason that says what was done. Once dead, a
        later e-stop vents again and shows ``estop``."""
        with self._dead_lock:
            if unless_dead and self._dead is not None:
                return None  # stopped by this process (a stall, an e-stop): acted for
            if proc is not None and self._proc is not None and proc is not self._proc:
                return None  # a look at a loop process already replaced by a restart
            proc = proc if proc is not None else self._proc
            first = self._dead is None
            if proc is not None and proc.poll() is None:
                kill_now(proc)
            vented, how = vent_from_web(self.boot)
            done = ("The board was vented by the web process" if vented else
                    f"The web process could not vent the board ({how}); its watchdog vents "
                    "a board that hears no command")
            words = f"{reason}. {done}; press Resume to start the control loop again"
            tid = self.status.trial_id if first else None
            self._dead = words if first else self._dead
            self.status = dataclasses.replace(
                self.status, state=state, trial_id=None,
                fault={"reason": words, "at": wire.now_iso()})
            log.error("%s", words)
        if first:
            self._fail_pending(words)
            if tid is not None:
                # The procedure's state died with the process: no end_record (its summary).
                spec = self._specs.get(tid)
                if spec is not None:
                    self._specs[tid] = dataclasses.replace(spec, end_record=None)
                end = TrialEnd(tid, "aborted", words, None, None, self._last_command.copy())
                self._trial_ended(end, None, (p.Event("trial_aborted", tid, words),))
        self.hub.publish_event("estop" if state == ESTOP else "fault", None, words)
        last = getattr(self, "_last_snap", None)
        if isinstance(last, dict):
            # The last word on the loop until it runs again: the state, no trial, no command,
            # and no measured pressure (nothing reads the board now: a stale reading would
            # look like a pressure still held).
            snap = {k: v for k, v in last.items() if k != "seq"}
            snap.update(state=str(state), fault=self.status.fault, trial=None,
                        command_kpa=[0.0] * self.n_muscles, measured_kpa=None)
            self.hub.publish_snapshot(snap)
        return EStopOutcome(vented, "web", words)

    def _restart(self) -> None:
        with self._restart_lock:
            if self._dead is None:
                return
            log.warning("starting the control loop process again (%s)", self._dead)
            for conn in (self._conn_out, self._conn_in):
                if conn is not None:
                    conn.close()
            if self._heartbeat is not None:
                self._heartbeat.close()
                self._heartbeat = None
            self.views.close()
            self.boot = dataclasses.replace(self.boot,
                                            controller_config=self.controller.config)
            try:
                self.start()
            except LoopProcessError as exc:
                raise RunnerError(str(exc)) from exc

    def _fail_pending(self, reason: str) -> None:
        with self._pending_lock:
            pending = list(self._pending.values())
        for done, box in pending:
            box.append((False, RunnerError(reason)))
            done.set()


def _adopt(local: Any, ended: Any) -> None:
    """A procedure's final state, as it came back from the loop process, into this
    process's own procedure object (its ``end_record`` reads it), keeping what stays here
    (a sweep's ``progress`` callback)."""
    kept = {k: getattr(local, k) for k in ("progress",) if hasattr(local, k)}
    for name, value in vars(ended).items():
        if name not in kept:
            setattr(local, name, value)
