"""The control-loop thread: it owns the rig and runs one period at the controller's rate.

Each period: let sim time pass (in-process sim rig), grab the newest frame, estimate theta,
then ask the running procedure (core.procedure: a trial or a calibration sweep) for the
pressures, or hold the open-loop setpoints; command the board, read it back (in every state,
so a vented arm is seen falling), and publish a snapshot (app/loop/snapshot.py has its format).
The runner keeps only pacing, the command queue, the fault rules, the vent and publishing. Web
routes never touch the rig: they ``submit`` small functions that the loop runs at the start of
its next period and wait for the answer. The one exception is the e-stop, which vents the board
from the caller's thread at once (a vented board is disarmed, so a command the loop sends in the
same instant is refused).

Safety (docs/architecture.md, "Safety rules"): camera silence, an invalid estimate (after a
short grace), a board fault, a solver failure or any exception in the period vents the board,
records the fault, ends a running trial as ``aborted`` with the reason and leaves the loop in
``fault`` until ``resume`` re-arms it. The thread's ``finally`` vents.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from app.loop import snapshot as wire
from app.loop.observe import Observer
from app.loop.protocol import ESTOP, FAULT, IDLE, RUNNING, DeadlinePassed, LoopState, RunnerError
from app.loop.timing import PeriodTimer, StepStats
from core.controller import QPController
from core.devices.base import BoardReading, CameraFault, Frame
from core.devices.board_link import BoardLink
from core.estimation import StateEstimate
from core.loop import StepOutput, Target
from core.procedure import Decision, Procedure, TrialProcedure, holds_command
from core.rig import Rig

__all__ = ["LoopRunner", "LoopState", "PeriodSample", "TrialEnd", "TrialSpec", "RunnerError",
           "StepStats"]

log = logging.getLogger("softarm.loop")



class Hub(Protocol):
    """Where the loop publishes (the web process's TelemetryHub in-process; the loop
    process's forwarder to the web process, app/loop/child.py)."""

    def publish_snapshot(self, snap: dict[str, Any]) -> None: ...

    def publish_event(self, event: str, trial_id: int | None = None,
                      reason: str | None = None, **extra: Any) -> None: ...




def _vent_not_confirmed(exc: BaseException) -> str:
    """A failed vent in a fault's or an e-stop's reason (the log has the traceback): the
    board was not seen to vent."""
    return (f"The vent was sent but the board did not confirm it ({exc}): its pressures "
            "stand until it reads the vent or its own watchdog vents it.")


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
    # summary, app.server.records.db.Trial column names), made by the records' writer thread: a long
    # trial's summary takes seconds (its lag search), which the loop must not wait for.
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


@dataclass
class _TrialRun:
    spec: TrialSpec
    procedure: Procedure
    started_t: float
    last_command: np.ndarray  # (N,) Pa: the last pressures commanded; zeros before the first
    k: int = 0
    last_error: float | None = None
    moving_target: Any = None  # the last period's target of a tracking trial (TargetSample)


class LoopRunner:
    """The loop thread. ``estimator`` maps a Frame to a StateEstimate (core.vision's
    MarkerEstimator); ``state_source="truth"`` uses the sim plant's true shape instead."""

    def __init__(self, rig: Rig, hub: Hub, *, estimator: Any = None,
                 controller: QPController | None = None, recorder: Any = None,
                 state_source: str = "vision", truth_noise_rad: float = 0.0,
                 sim_speed: float = 1.0, camera_silence_s: float = 0.5,
                 estimate_grace_periods: int = 2, seed: int = 0) -> None:
        self.rig = rig
        self.hub = hub
        self.recorder = recorder
        self.sim_speed = sim_speed
        self.estimate_grace_periods = estimate_grace_periods
        self.controller = controller or QPController(rig.params)
        self.rate_hz = float(self.controller.config.rate_hz)
        self.dt = 1.0 / self.rate_hz
        # A camera that runs on its own clock gets half a period to deliver a new frame; after
        # that the period holds and the loop keeps its pace (the in-process sim renders now).
        self.observer = Observer(rig, state_source, estimator, grab_timeout_s=0.5 * self.dt,
                                 camera_silence_s=camera_silence_s,
                                 truth_noise_rad=truth_noise_rad, seed=seed,
                                 period_s=self.dt)
        if rig.plant is None and rig.truth is not None \
                and hasattr(rig.board, "link_clock"):
            # The twin's board is judged on the twin's clock (SerialBoard's link rule).
            rig.board.link_clock = self.observer.rig_time
        self.max_pressures_pa = tuple(float(v) for v in self.rig.board.max_pressures_pa)
        self.link = BoardLink(self.rig, self.dt)  # the exchange, the bounded vent, the words
        # N: every pressure vector the loop handles has one entry per muscle (= channel).
        self.n_muscles = int(rig.params.n_muscles)

        self.state = IDLE
        self.fault: dict[str, str] | None = None
        self.target: Target | None = None
        self.open_loop_pa = self._safe_pa()
        self.trial: _TrialRun | None = None
        self.t = 0.0
        self.stats = StepStats(speed=sim_speed if rig.simulated else 1.0)
        self.latest_estimate: StateEstimate | None = None
        self._invalid_run = 0
        self._last_output: StepOutput | None = None
        self._last_reading: BoardReading | None = None
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._estop_flag = threading.Event()
        # The e-stop's own thread to the board, so that stopping never waits on the loop.
        self._vent_wanted = threading.Event()
        self._vented = threading.Event()
        self._vent_error: str | None = None
        self._latched_vented = False  # the vent on entering fault/estop was confirmed
        self._venter: threading.Thread | None = None
        self._thread: threading.Thread | None = None
        self._t0_wall = time.monotonic()
        self._period_end = self._t0_wall
        # Test hook: called inside the guarded period (raise to simulate a bug in the step).
        self.step_hook: Callable[[], None] | None = None
        self.period_listeners: list[Callable[[dict], None]] = []
        self.trial_end_listeners: list[Callable[[int, str], None]] = []
        self.last_end_reason: str | None = None
        # Device health outside the drivers (the twin process): each returns a fault reason or
        # None, checked every period. ``fault_context`` names a cause behind a device fault
        # (e.g. "digital twin died ...") for the fault's reason.
        self.health_checks: list[Callable[[], str | None]] = []
        self.fault_context: Callable[[], str | None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self.rig.board.arm()
        self._venter = threading.Thread(target=self._vent_worker, name="softarm-vent",
                                        daemon=True)
        self._venter.start()
        self._thread = threading.Thread(target=self._run, name="softarm-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- commands (any thread) ---------------------------------------------------------------
    def submit(self, fn: Callable[[], Any], timeout_s: float = 3.0,
               deadline: float | None = None) -> Any:
        """Run ``fn`` on the loop thread at the start of its next period; return its result
        (or raise its exception). Raises TimeoutError when the loop does not answer. With a
        ``deadline`` (host monotonic clock, app/loop/protocol.py) the loop thread carries
        ``fn`` out only before it (``DeadlinePassed`` after), and the wait is until then: a
        caller that gave up is never acted for later."""
        if not self.alive:
            raise RunnerError("the control loop is not running")
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if deadline is None:
            deadline = time.monotonic() + timeout_s
        self._commands.put((fn, fut, deadline))
        try:
            return fut.result(timeout=max(0.0, deadline - time.monotonic()) + 0.5)
        except concurrent.futures.TimeoutError:
            # Not begun by now it never will be (the deadline passed): no late action.
            fut.cancel()
            raise TimeoutError("the control loop did not run the command before its "
                               "deadline; it was not carried out") from None

    def estop(self, reason: str = "e-stop", wait_s: float = 0.05) -> tuple[bool, str | None]:
        """Vent now, without waiting on the loop: the flag stops the loop's commands at once
        and the vent thread sends the vent (a serial board may be mid-exchange with the loop;
        the caller, perhaps the event loop, waits at most ``wait_s`` for the vent to go out).
        The loop then records the e-stop and vents again. Returns what was done: (True, None)
        once the board took the vent, (False, why) otherwise (not within ``wait_s``, or the
        vent failed: the loop's own vent follows, and a silent board's watchdog vents it)."""
        self._estop_flag.set()
        venter = self._venter
        done: tuple[bool, str | None]
        if venter is not None and venter.is_alive():
            self._vented.clear()
            self._vent_error = None
            self._vent_wanted.set()
            if self._vented.wait(wait_s):
                error = self._vent_error
                done = (error is None, error)
            else:
                done = (False, f"the vent was not confirmed by the board within "
                               f"{wait_s * 1e3:.0f} ms")
        else:
            try:
                self.rig.board.vent()
                done = (True, None)
            except Exception as exc:  # noqa: BLE001 - said to the caller; the loop vents again
                log.exception("vent on e-stop failed")
                done = (False, f"the vent failed: {exc}")
        if self.alive:
            self._commands.put((lambda: self._enter_estop(reason), None, None))
        else:
            self._enter_estop(reason)
        return done

    def report_fault(self, reason: str) -> None:
        """A fault found outside the loop (the records' writer cannot write the database):
        entered on the loop thread at its next period like any other (vent, abort the running
        trial with ``reason``, ``fault``). Never blocks the caller."""
        self._commands.put((lambda: self._enter_fault(reason, device=False), None, None))

    def set_target(self, target: Target, deadline: float | None = None) -> None:
        def do() -> None:
            if self.state == RUNNING:
                raise RunnerError("a trial is running; its target is fixed")
            self.target = target
        self.submit(do, deadline=deadline)

    def set_open_loop(self, pressures_pa: tuple[float, ...], deadline: float | None = None) -> None:
        """Setpoints (N,), Pa, held while idle (the service checked length and range)."""
        pressures = np.array(pressures_pa, dtype=float)
        if pressures.shape != (self.n_muscles,):
            raise ValueError(f"set_open_loop needs {self.n_muscles} pressures, "
                             f"got {pressures.size}")

        def do() -> None:
            if self.state != IDLE:
                raise RunnerError(f"open-loop pressures need the idle state (now {self.state})")
            self.open_loop_pa = pressures
        self.submit(do, deadline=deadline)

    def set_controller(self, controller: QPController, deadline: float | None = None) -> None:
        def do() -> None:
            if self.state == RUNNING:
                raise RunnerError("a trial is running; change the controller between trials")
            self.controller = controller
        self.submit(do, deadline=deadline)

    def start_trial(self, spec: TrialSpec, deadline: float | None = None) -> None:
        def do() -> None:
            if self.trial is not None:
                raise RunnerError(f"trial {self.trial.spec.id} is running")
            if self.state != IDLE:
                raise RunnerError(f"cannot start a trial in state {self.state}; resume first")
            self.trial = _TrialRun(spec, spec.procedure, self.t,
                                   last_command=np.zeros(self.n_muscles))
            if spec.target is not None:
                self.target = spec.target
            self._invalid_run = 0
            self.state = RUNNING
            self.hub.publish_event("trial_started", spec.id, None)
        self.submit(do, deadline=deadline)

    def stop_trial(self, trial_id: int, deadline: float | None = None) -> bool:
        def do() -> bool:
            if self.trial is None or self.trial.spec.id != trial_id:
                return False
            self._end_trial("stopped", "stopped by request")
            self.open_loop_pa = self._safe_pa()
            return True
        return self.submit(do, deadline=deadline)

    def resume(self, clear: str | None = None, deadline: float | None = None) -> None:
        """Leave fault/estop. ``clear``: the state the caller means to clear ("estop" or
        "fault"); checked here, on the loop thread, so a script that clears a fault it saw
        never clears an e-stop pressed since (RunnerError: 409)."""
        def do() -> None:
            if clear is not None and self.state != clear:
                raise RunnerError(f"the loop is in state {self.state}, not {clear}; "
                                  "nothing was cleared")
            if self.state not in (FAULT, ESTOP):
                return
            self._estop_flag.clear()
            self.rig.board.arm()
            self.fault = None
            self.state = IDLE
            self.open_loop_pa = self._safe_pa()
            # The camera's silence counts from now.
            self.observer.reset()
            self.hub.publish_event("resumed", None, None)
        self.submit(do, deadline=deadline)

    def apply_model(self, controller: QPController, rig_params: Any,
                    deadline: float | None = None) -> None:
        """A calibration's model between trials: the controller, and on the vision path an
        estimator of ``rig_params`` (a fitted camera roll changes gravity). RunnerError (409)
        while a trial runs; nothing is swapped then."""
        estimator = None
        if self.state_source == "vision":
            from core.vision.estimator import MarkerEstimator

            estimator = MarkerEstimator(rig_params)

        def do() -> None:
            if self.state == RUNNING:
                raise RunnerError("a trial is running; apply a calibration between trials")
            self.controller = controller
            if estimator is not None:
                self.estimator = estimator
        self.submit(do, deadline=deadline)

    def swap_devices(self, fresh: Rig, deadline: float | None = None) -> None:
        """A restarted twin's devices (camera, board, true shape) in place of the dead one's,
        between two periods; the old ones are then closed (best effort). ``fresh`` is closed
        when the loop does not take them."""
        rig = self.rig

        def swap() -> tuple:
            old = (rig.camera, rig.board, rig.truth)
            rig.camera, rig.board, rig.truth = fresh.camera, fresh.board, fresh.truth
            # The observer reads the twin's clock from its true-shape channel: the new one.
            self.observer.rebind(rig)
            return old

        try:
            old = self.submit(swap, deadline=deadline)
        except Exception:
            fresh.close()
            raise
        for device in old:
            try:
                if device is not None:
                    device.close()
            except Exception:  # noqa: BLE001 - the dead twin's devices: best effort
                log.debug("closing a dead twin's device failed", exc_info=True)

    @property
    def running_trial_id(self) -> int | None:
        tr = self.trial
        return None if tr is None else tr.spec.id

    # -- the thread --------------------------------------------------------------------------
    def _run(self) -> None:
        period_wall = self.dt / self.sim_speed if self.rig.simulated else self.dt
        next_t = time.monotonic()
        ended = "server stopped"  # why a trial still running when the thread ends is aborted
        try:
            while not self._stop.is_set():
                # The board's reply is awaited until this period's end, after the write.
                self._period_end = next_t + period_wall
                self._run_commands()
                timer = PeriodTimer()
                snap = None
                try:
                    snap = self._period(timer)
                except Exception as exc:  # noqa: BLE001 - any bug in a period is a fault
                    log.exception("exception in the loop period")
                    self._enter_fault(f"exception in step: {type(exc).__name__}: {exc}",
                                      device=False)
                if timer.frame_in_hand is not None and timer.written is not None:
                    step_s = timer.written - timer.frame_in_hand
                else:  # no new frame or nothing written: the period's compute as a whole
                    step_s = time.perf_counter() - timer.started
                if snap is None:
                    snap = self._snapshot(None)
                timer.restart()
                self._publish(snap)
                timer.mark("publish")
                self.stats.add(step_s, timer.parts)
                self.stats.period_done(time.monotonic())
                next_t += period_wall
                now = time.monotonic()
                late = now - next_t
                if late >= period_wall:
                    # Whole periods went by without a step: those are missed. Start afresh
                    # rather than bursting to catch up.
                    self.stats.add_missed(int(late // period_wall))
                    next_t = now
                elif late > 0:
                    # Late by less than a period: the next one starts at once, on schedule,
                    # so a period that ran a little long costs no slot (it is counted late).
                    self.stats.late += 1
                else:
                    self._stop.wait(-late)
        except BaseException as exc:
            # Beyond a period's guard (SystemExit, a bug in the pacing): the thread ends.
            ended = f"the control loop thread ended ({type(exc).__name__}: {exc})"
            log.exception("the control loop thread ended")
            try:
                self.hub.publish_event("loop_thread_ended", None, ended)
            except Exception:  # noqa: BLE001 - the thread's end goes on
                log.exception("could not say that the loop thread ended")
            raise
        finally:
            try:
                self.rig.board.vent()
            except Exception:  # noqa: BLE001
                log.exception("vent on loop exit failed")
            if self.trial is not None:
                self._end_trial("aborted", ended)
            self._fail_pending()

    def _vent_worker(self) -> None:
        while not self._stop.is_set():
            if not self._vent_wanted.wait(0.5):
                continue
            self._vent_wanted.clear()
            try:
                self.rig.board.vent()
            except Exception as exc:  # noqa: BLE001 - said to the e-stop's caller
                log.exception("vent on e-stop failed")
                self._vent_error = f"the vent failed: {exc}"
            self._vented.set()

    def _run_commands(self) -> None:
        while True:
            try:
                fn, fut, deadline = self._commands.get_nowait()
            except queue.Empty:
                return
            if deadline is not None and time.monotonic() > deadline:
                if fut is not None and fut.set_running_or_notify_cancel():
                    fut.set_exception(DeadlinePassed(
                        "the command reached the loop after its deadline; not carried out"))
                continue
            if fut is None:
                try:
                    fn()
                except Exception:  # noqa: BLE001
                    log.exception("loop command failed")
                continue
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                fut.set_exception(exc)

    def _fail_pending(self) -> None:
        while True:
            try:
                _fn, fut, _deadline = self._commands.get_nowait()
            except queue.Empty:
                return
            if fut is not None and fut.set_running_or_notify_cancel():
                fut.set_exception(RunnerError("the control loop stopped"))

    # -- one period --------------------------------------------------------------------------
    def _clock(self) -> float:
        if self.rig.simulated:
            self.rig.advance(self.dt)
            self.t += self.dt
        else:
            self.t = time.monotonic() - self._t0_wall
        return self.t

    def _observe(self, timer: PeriodTimer) -> StateEstimate | None:
        return self.observer.observe(self.t, timer, self.controller.model.grid)

    @property
    def latest_view(self) -> tuple[Frame, StateEstimate] | None:
        return self.observer.latest_view

    @latest_view.setter
    def latest_view(self, view: tuple[Frame, StateEstimate] | None) -> None:
        self.observer.latest_view = view

    @property
    def estimator(self) -> Any:
        return self.observer.estimator

    @estimator.setter
    def estimator(self, estimator: Any) -> None:
        self.observer.estimator = estimator

    @property
    def state_source(self) -> str:
        return self.observer.state_source

    def _period(self, timer: PeriodTimer) -> dict[str, Any]:
        t = self._clock()
        timer.restart()
        if self.step_hook is not None:
            self.step_hook()
        if self.state in (IDLE, RUNNING):
            for check in self.health_checks:
                reason = check()
                if reason is not None:
                    self._enter_fault(reason)
                    break
        try:
            estimate = self._observe(timer)
        except CameraFault as exc:
            if self.state in (IDLE, RUNNING):
                self._enter_fault(str(exc))
            estimate = None
        if estimate is not None:
            self.latest_estimate = estimate
        trial = self.trial if self.state == RUNNING else None
        decision: Decision | None = None
        command: np.ndarray | None = None
        if trial is not None:
            decision = self._procedure_step(trial, estimate, t)
            if decision is not None and self.trial is trial:
                command = decision.command_pa
                if decision.outcome is not None and not decision.outcome.holds_command:
                    command = None  # a sweep's end: the safe pressure below
        elif self.state == IDLE:
            command = self.open_loop_pa
        timer.mark("qp")
        reading = self._board(command, timer)
        if self.state in (FAULT, ESTOP):
            command = None  # vented (a fault this period, or before): the snapshot says zero
        # A sample per period the procedure commanded; not for an end it answered without
        # a control step (a timeout holds the last command: nothing new to record).
        if (trial is not None and self.trial is trial and command is not None
                and self.state == RUNNING
                and (decision.outcome is None or decision.output is not None)):
            self._record(trial, estimate, decision.output if decision else None, command,
                         reading, t, getattr(decision, "target", None))
        if (decision is not None and decision.outcome is not None and self.trial is trial
                and self.state == RUNNING):
            self._finish(trial, decision)
            if command is None:
                command = self.open_loop_pa
        timer.mark("record")
        output = decision.output if decision is not None else None
        return self._snapshot(estimate, output, command, reading)

    def _procedure_step(self, trial: _TrialRun, estimate: StateEstimate | None,
                        t: float) -> Decision | None:
        """The fault rules around the procedure: an invalid estimate is held through for
        ``estimate_grace_periods`` (the procedure sees no frame), then it is a fault; a
        control-step fault (solver failure) is a fault."""
        if estimate is not None and not estimate.valid:
            self._invalid_run += 1
            if self._invalid_run > self.estimate_grace_periods:
                self._enter_fault(estimate.reason or "invalid estimate")
                return None
            estimate = None
        elif estimate is not None:
            self._invalid_run = 0
        try:
            decision = trial.procedure.step(estimate, t - trial.started_t, self._last_reading)
        except Exception as exc:  # noqa: BLE001 - a bug in a sweep ends it, not the loop
            log.exception("procedure step failed")
            self._end_trial("aborted", f"{type(exc).__name__}: {exc}")
            self.open_loop_pa = self._safe_pa()
            return None
        if decision.output is not None:
            self._last_output = decision.output
        if decision.fault is not None:
            self._enter_fault(decision.fault)
            return None
        if decision.command_pa is not None:
            trial.last_command = np.asarray(decision.command_pa, dtype=float)
        if decision.output is not None:
            trial.last_error = decision.output.error_norm
        moving = getattr(decision, "target", None)
        if moving is not None:
            trial.moving_target = moving
        return decision

    def _board(self, command: np.ndarray | None, timer: PeriodTimer) -> BoardReading | None:
        """Write ``command`` (when the state allows it) and read the board back, in every
        state (core/devices/board_link.py); a board fault while armed is a fault."""
        armed = self.state in (IDLE, RUNNING) and not self._estop_flag.is_set()
        done = self.link.exchange(
            tuple(float(v) for v in command) if command is not None and armed else None,
            self._period_end, check_status=armed)
        timer.written = done.written
        if done.fault is not None and self.state in (IDLE, RUNNING) \
                and not self._estop_flag.is_set():
            self._enter_fault(done.fault)
        self._last_reading = done.reading
        timer.mark("board")
        return done.reading

    def _finish(self, trial: _TrialRun, decision: Decision) -> None:
        outcome = decision.outcome
        assert outcome is not None
        if outcome.holds_command:
            # Hold the controller's last command: the arm stays where the trial left it.
            self._end_trial(outcome.status, outcome.reason, outcome.time_to_converge_s)
        else:
            # A sweep's end, completed or not (not a fault: nothing is wrong with the rig).
            self._end_trial(outcome.status, outcome.reason)
            self.open_loop_pa = self._safe_pa()

    def _record(self, trial: _TrialRun, estimate: StateEstimate | None,
                output: StepOutput | None, command: np.ndarray, reading: BoardReading | None,
                t: float, target: Any = None) -> None:
        trial.k += 1
        if self.recorder is None:
            return
        self.recorder.sample(PeriodSample(trial.spec.id, trial.k, t - trial.started_t,
                                          estimate, output, command, reading, target))

    def _safe_pa(self) -> np.ndarray:
        """The controller's safe pressures (vented, less any bias it keeps), as a new array."""
        return np.array(self.controller.safe_pressures(), dtype=float)

    # -- state changes (loop thread) ---------------------------------------------------------
    def _end_trial(self, status: str, reason: str | None,
                   time_to_converge: float | None = None) -> None:
        trial = self.trial
        if trial is None:
            return
        self.trial = None
        tid = trial.spec.id
        if self.state == RUNNING:
            self.state = IDLE
        if holds_command(status):
            # Hold the procedure's last command: the arm stays where the trial left it.
            self.open_loop_pa = np.clip(trial.last_command, 0.0, np.array(self.max_pressures_pa))
        event = {"converged": "trial_converged", "timeout": "trial_timeout",
                 "stopped": "trial_stopped", "completed": "trial_completed"
                 }.get(status, "trial_aborted")

        def announce() -> None:
            self.hub.publish_event(event, tid, reason)

        if self.recorder is not None:
            # Announced once the record says so: the dashboard rereads the history on this
            # event, and read before the writer's commit it showed the trial still running.
            self.recorder.trial_ended(TrialEnd(tid, status, reason, time_to_converge,
                                               trial.last_error, trial.last_command,
                                               trial.spec.end_record),
                                      after=announce)
        else:
            announce()
        self.last_end_reason = reason  # for listeners, which get (id, status) only
        for fn in self.trial_end_listeners:
            try:
                fn(tid, status)
            except Exception:  # noqa: BLE001
                log.exception("trial-end listener failed")

    def _vent_now(self) -> None:
        self.link.vent_now()

    def _enter_fault(self, reason: str, device: bool = True) -> None:
        """Vent, abort the running trial with ``reason``, latch ``fault``. ``device``: a
        fault of the camera or the board, whose cause may be the twin's exit (asked of
        ``fault_context``, which waits briefly for it); a bug or a fault reported from
        outside is not, and is entered without that wait."""
        if self.state in (FAULT, ESTOP) and self._latched_vented:
            return  # vented when it latched, and commanded nothing since
        try:
            self._vent_now()
            self._latched_vented = True
            vent = "The board was vented."
        except Exception as exc:  # noqa: BLE001
            log.exception("vent on fault failed")
            self._latched_vented = False
            vent = _vent_not_confirmed(exc)
        if self.state in (FAULT, ESTOP):
            return
        # A reason that names the twin already says what happened; asking the supervisor
        # would wait for an exit that a stopped (not dead) twin never makes.
        if device and self.fault_context is not None and "digital twin" not in reason:
            try:
                cause = self.fault_context()
            except Exception:  # noqa: BLE001 - the fault stands without its context
                log.exception("fault context failed")
                cause = None
            if cause and cause not in reason:
                reason = f"{cause}: {reason}"
        # The reason says what was done, as the log does (issue 35: "the board was vented"
        # stood beside "vent on fault failed"): the causes' own words claim no vent.
        reason = f"{reason.replace(' The board was vented.', '').rstrip()} {vent}"
        log.warning("fault: %s", reason)
        self.state = FAULT
        self.fault = {"reason": reason, "at": wire.now_iso()}
        if self.trial is not None:
            self._end_trial("aborted", reason)
        self.state = FAULT
        self.hub.publish_event("fault", None, reason)

    def _enter_estop(self, reason: str) -> None:
        try:
            # Bounded, as on a fault: a frozen board must not hold the loop's period (the web
            # process judges the loop by its periods).
            self._vent_now()
            self._latched_vented = True
        except Exception as exc:  # noqa: BLE001
            log.exception("vent on e-stop failed")
            self._latched_vented = False
            reason = f"{reason}. {_vent_not_confirmed(exc)}"
        if self.trial is not None:
            self._end_trial("aborted", reason)
        self.state = ESTOP
        self.fault = {"reason": reason, "at": wire.now_iso()}
        self.hub.publish_event("estop", None, reason)

    # -- publishing --------------------------------------------------------------------------
    def _snapshot(self, estimate: StateEstimate | None, output: StepOutput | None = None,
                  command: np.ndarray | None = None, reading: BoardReading | None = None
                  ) -> dict[str, Any]:
        trial = self.trial
        ctl = trial.spec.controller if trial is not None else self.controller
        if command is None:
            command = np.zeros(self.n_muscles) if self.state in (FAULT, ESTOP) \
                else self.open_loop_pa
        target = self.target
        if trial is not None and trial.moving_target is not None:
            target = trial.moving_target.as_target()  # a tracking trial's target now
        return wire.snapshot(
            t_s=self.t, state=self.state, rig_kind=self.rig.kind, grid=self.rig.grid,
            estimate=estimate if estimate is not None else self.latest_estimate,
            target=target, output=output, command_pa=command,
            measured_pa=reading.measured_pa if reading is not None else None,
            stop_error=ctl.config.stop_error, loop=self.stats.summary(self.rate_hz),
            trial=None if trial is None else {
                "id": trial.spec.id, "name": trial.spec.name, "status": "running",
                "elapsed_s": round(self.t - trial.started_t, 3), "kind": trial.spec.kind},
            fault=self.fault)

    def _publish(self, snap: dict[str, Any]) -> None:
        self.hub.publish_snapshot(snap)
        for fn in self.period_listeners:
            try:
                fn(snap)
            except Exception:  # noqa: BLE001
                log.exception("period listener failed")
