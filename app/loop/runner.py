"""The control-loop thread: it owns the rig and runs one period at the controller's rate.

Each period: let sim time pass (in-process sim rig), grab the newest frame, estimate theta,
then ask the running trial's session (app/loop/session.py: a procedure of core.procedure, a
trial or a calibration sweep) for the pressures, or hold the open-loop setpoints; command the
board, read it back (in every state, so a vented arm is seen falling), and publish a snapshot
(app/loop/snapshot.py has its format). The runner keeps the period, the dispatch of commands
and the fault rules; the state and its moves are app/loop/machine.py's, the command queue
app/loop/commands.py's, the e-stop's vent thread app/loop/venter.py's, the schedule
app/loop/pacing.py's and the board's exchange core/devices/board_link.py's. Other threads
never touch the rig: they ``submit`` small functions that the loop runs at the start of its
next period. The one exception is the e-stop, which vents the board from its own thread at
once (a vented board is disarmed, so a command the loop sends in the same instant is refused).

Safety (docs/architecture.md, "Safety rules"): camera silence, an invalid estimate (after a
short grace), a board fault, a solver failure or any exception in the period vents the board,
records the fault, ends a running trial as ``aborted`` with the reason and leaves the loop in
``fault`` until ``resume`` re-arms it. The thread's ``finally`` vents.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from app.loop import snapshot as wire
from app.loop.commands import CommandQueue
from app.loop.handlers import LoopCommands
from app.loop.machine import LoopMachine
from app.loop.observe import Observer
from app.loop.pacing import Pacer
from app.loop.protocol import IDLE, RUNNING, LoopState, RunnerError
from app.loop.session import EVENT_OF, PeriodSample, TrialEnd, TrialSession, TrialSpec
from app.loop.timing import PeriodTimer, StepStats
from app.loop.venter import EStopVenter
from core.controller import QPController
from core.devices.base import BoardReading, CameraFault
from core.devices.board_link import BoardLink
from core.estimation import StateEstimate
from core.loop import StepOutput, Target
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


class LoopRunner:
    """The loop thread. ``estimator`` maps a Frame to a StateEstimate (core.vision's
    MarkerEstimator); ``state_source="truth"`` uses the sim plant's true shape instead."""

    def __init__(self, rig: Rig, hub: Hub, *, estimator: Any = None,
                 controller: QPController | None = None, recorder: Any = None,
                 state_source: str = "vision", truth_noise_rad: float = 0.0,
                 sim_speed: float = 1.0, camera_silence_s: float = 0.5,
                 estimate_grace_periods: int = 2, seed: int = 0) -> None:
        self.rig, self.hub, self.recorder = rig, hub, recorder
        self.sim_speed = sim_speed
        self.estimate_grace_periods = estimate_grace_periods
        self.controller = controller or QPController(rig.params)
        self.rate_hz = float(self.controller.config.rate_hz)
        self.dt = 1.0 / self.rate_hz
        # A camera that runs on its own clock gets half a period to deliver a new frame; after
        # that the period holds and the loop keeps its pace (the in-process sim renders now).
        self.observer = Observer(rig, state_source, estimator, grab_timeout_s=0.5 * self.dt,
                                 camera_silence_s=camera_silence_s,
                                 truth_noise_rad=truth_noise_rad, seed=seed, period_s=self.dt)
        if rig.plant is None and rig.truth is not None and hasattr(rig.board, "link_clock"):
            rig.board.link_clock = self.observer.rig_time  # the twin's board on the twin's clock
        self.max_pressures_pa = tuple(float(v) for v in rig.board.max_pressures_pa)
        self.link = BoardLink(rig, self.dt)  # the exchange, the bounded vent, the words
        self.n_muscles = int(rig.params.n_muscles)  # one pressure per muscle (= channel)
        self.machine = LoopMachine(lambda: self.link.vent_now(),
                                   lambda *event: self.hub.publish_event(*event),
                                   self._abort_running)
        self.target: Target | None = None
        self.open_loop_pa = self.safe_pa()
        self.trial: TrialSession | None = None
        self.t = 0.0
        self.stats = StepStats(speed=sim_speed if rig.simulated else 1.0)
        self.latest_estimate: StateEstimate | None = None
        self._last_reading: BoardReading | None = None
        self._commands = CommandQueue()
        self.handlers = LoopCommands(self)  # what each protocol command does
        self._stop = threading.Event()
        self._estop_flag = threading.Event()  # set by an e-stop at once: the loop commands nothing
        self._venter = EStopVenter(lambda: self.rig.board, self._stop)
        self._thread: threading.Thread | None = None
        self._t0_wall = time.monotonic()
        self._pacer: Pacer | None = None
        # Test hook: called inside the guarded period (raise to simulate a bug in the step).
        self.step_hook: Callable[[], None] | None = None
        self.last_end_reason: str | None = None
        # Device health outside the drivers (the twin process): each returns a fault reason or
        # None, checked every period. ``fault_context`` names a cause behind a device fault
        # (e.g. "digital twin died ...") for the fault's reason.
        self.health_checks: list[Callable[[], str | None]] = []
        self.fault_context: Callable[[], str | None] | None = None

    # -- the state (app/loop/machine.py) -----------------------------------------------------
    @property
    def state(self) -> LoopState:
        return self.machine.state

    @property
    def fault(self) -> dict[str, str] | None:
        return self.machine.fault

    @property
    def running_trial_id(self) -> int | None:
        trial = self.trial
        return None if trial is None else trial.id

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        self.rig.board.arm()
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
        """Run ``fn`` on the loop thread at the start of its next period and return its
        result (or raise its exception), only before ``deadline`` (host monotonic clock;
        default ``timeout_s`` from now): TimeoutError when it did not begin by then, and it
        is then never carried out (app/loop/commands.py)."""
        if not self.alive:
            raise RunnerError("the control loop is not running")
        return self._commands.call(fn, time.monotonic() + timeout_s if deadline is None
                                   else deadline)

    def estop(self, reason: str = "e-stop", wait_s: float = 0.05) -> tuple[bool, str | None]:
        """Vent now, without waiting on the loop (app/loop/venter.py): (True, None) once the
        board took the vent, (False, why) otherwise. The flag stops the loop's commands at
        once; the loop then records the e-stop and vents again."""
        self._estop_flag.set()
        done = self._venter.vent(wait_s)
        if self.alive:
            self._commands.post(lambda: self.machine.enter_estop(reason))
        else:
            self.machine.enter_estop(reason)
        return done

    def report_fault(self, reason: str) -> None:
        """A fault found outside the loop (the records' writer cannot write the database):
        entered at the loop's next period like any other. Never blocks the caller."""
        self._commands.post(lambda: self._enter_fault(reason, device=False))

    def rearm(self) -> None:
        """The board armed again on leaving fault/estop (loop thread)."""
        self._estop_flag.clear()
        self.rig.board.arm()

    # -- the thread --------------------------------------------------------------------------
    def _run(self) -> None:
        period_wall = self.dt / self.sim_speed if self.rig.simulated else self.dt
        self._pacer = pacer = Pacer(period_wall, self.stats, self._stop)
        ended = "server stopped"  # why a trial still running when the thread ends is aborted
        try:
            while not self._stop.is_set():
                self._commands.run_due()
                timer = PeriodTimer()
                snap = None
                try:
                    snap = self._period(timer)
                except Exception as exc:  # noqa: BLE001 - any bug in a period is a fault
                    log.exception("exception in the loop period")
                    self._enter_fault(f"exception in step: {type(exc).__name__}: {exc}",
                                      device=False)
                step_s = timer.step_s()
                timer.restart()
                self.hub.publish_snapshot(snap if snap is not None else self._snapshot(None))
                timer.mark("publish")
                self.stats.add(step_s, timer.parts)
                pacer.wait_next()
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
                self.end_trial("aborted", ended)
            self._commands.fail_pending()

    # -- one period --------------------------------------------------------------------------
    def _clock(self) -> float:
        if self.rig.simulated:
            self.rig.advance(self.dt)
            self.t += self.dt
        else:
            self.t = time.monotonic() - self._t0_wall
        return self.t

    def _period(self, timer: PeriodTimer) -> dict[str, Any]:
        t = self._clock()
        timer.restart()
        if self.step_hook is not None:
            self.step_hook()
        if self.machine.armed:
            for check in self.health_checks:
                reason = check()
                if reason is not None:
                    self._enter_fault(reason)
                    break
        try:
            estimate = self.observer.observe(self.t, timer, self.controller.model.grid)
        except CameraFault as exc:
            if self.machine.armed:
                self._enter_fault(str(exc))
            estimate = None
        if estimate is not None:
            self.latest_estimate = estimate
        trial = self.trial if self.state == RUNNING else None
        decision = None
        command: np.ndarray | None = self.open_loop_pa if self.state == IDLE else None
        if trial is not None:
            decision = self._procedure_step(trial, estimate, t)
            if decision is not None and self.trial is trial:
                command = decision.command_pa
                if decision.outcome is not None and not decision.outcome.holds_command:
                    command = None  # a sweep's end: the safe pressure below
        timer.mark("qp")
        reading = self._board(command, timer)
        if self.machine.latched:
            command = None  # vented (a fault this period, or before): the snapshot says zero
        live = trial is not None and self.trial is trial and self.state == RUNNING
        # A sample per period the procedure commanded; not for an end it answered without
        # a control step (a timeout holds the last command: nothing new to record).
        if live and command is not None \
                and (decision.outcome is None or decision.output is not None):
            sample = trial.sample(estimate, decision.output, command, reading, t,
                                  getattr(decision, "target", None))
            if self.recorder is not None:
                self.recorder.sample(sample)
        if live and decision is not None and decision.outcome is not None:
            self._finish(decision)
            if command is None:
                command = self.open_loop_pa
        timer.mark("record")
        return self._snapshot(estimate, decision.output if decision is not None else None,
                              command, reading)

    def _procedure_step(self, trial: TrialSession, estimate: StateEstimate | None,
                        t: float) -> Any:
        """The session's decision (app/loop/session.py), its faults acted on here."""
        verdict = trial.step(estimate, t, self._last_reading)
        if verdict.abort is not None:
            self.end_trial("aborted", verdict.abort)
            self.open_loop_pa = self.safe_pa()
            return None
        if verdict.fault is not None:
            self._enter_fault(verdict.fault)
            return None
        return verdict.decision

    def _board(self, command: np.ndarray | None, timer: PeriodTimer) -> BoardReading | None:
        """Write ``command`` (when the state allows it) and read the board back, in every
        state (core/devices/board_link.py); a board fault while armed is a fault."""
        armed = self.machine.armed and not self._estop_flag.is_set()
        done = self.link.exchange(
            tuple(float(v) for v in command) if command is not None and armed else None,
            self._pacer.period_end if self._pacer is not None else time.monotonic() + self.dt,
            check_status=armed)
        timer.written = done.written
        if done.fault is not None and self.machine.armed and not self._estop_flag.is_set():
            self._enter_fault(done.fault)
        self._last_reading = done.reading
        timer.mark("board")
        return done.reading

    def _finish(self, decision: Any) -> None:
        outcome = decision.outcome
        self.end_trial(outcome.status, outcome.reason,
                        outcome.time_to_converge_s if outcome.holds_command else None)
        if not outcome.holds_command:  # a sweep's end, completed or not: the safe pressure
            self.open_loop_pa = self.safe_pa()

    def safe_pa(self) -> np.ndarray:
        """The controller's safe pressures (vented, less any bias it keeps), as a new array."""
        return np.array(self.controller.safe_pressures(), dtype=float)

    # -- state changes (loop thread) ---------------------------------------------------------
    def end_trial(self, status: str, reason: str | None,
                   time_to_converge: float | None = None) -> None:
        trial = self.trial
        if trial is None:
            return
        self.trial = None
        if self.state == RUNNING:
            self.machine.move(IDLE)
        held = trial.hold_pa(status, np.array(self.max_pressures_pa))
        if held is not None:
            self.open_loop_pa = held
        tid, event = trial.id, EVENT_OF.get(status, "trial_aborted")

        def announce() -> None:
            self.hub.publish_event(event, tid, reason)

        # Before the end goes out: the status that travels with it carries the reason, which
        # its listeners (they get (id, status) only) read there.
        self.last_end_reason = reason
        if self.recorder is not None:
            # Announced once the record says so: the dashboard rereads the history on this
            # event, and read before the writer's commit it showed the trial still running.
            self.recorder.trial_ended(trial.end(status, reason, time_to_converge),
                                      after=announce)
        else:
            announce()

    def _abort_running(self, reason: str) -> None:
        if self.trial is not None:
            self.end_trial("aborted", reason)

    def _enter_fault(self, reason: str, device: bool = True) -> None:
        """A fault (app/loop/machine.py: vent, abort the running trial, latch). ``device``: of
        the camera or the board, whose cause may be the twin's exit (``fault_context``); a
        bug or a fault reported from outside is entered without that wait."""
        self.machine.enter_fault(reason, self.fault_context if device else None)

    def _snapshot(self, estimate: StateEstimate | None, output: StepOutput | None = None,
                  command: np.ndarray | None = None, reading: BoardReading | None = None
                  ) -> dict[str, Any]:
        return wire.of_runner(self, estimate, output, command, reading)
