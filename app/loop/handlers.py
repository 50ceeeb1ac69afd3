"""The loop's answer to each command of app/loop/protocol.py: one ``match``, one ``case`` per
command (tests/server/test_loop_protocol.py fails for a command without one).

``LoopCommands.run`` is called on the caller's thread (a short thread of the loop process per
``Call``, app/loop/child.py; the web process's own thread for the in-process loop). What is
slow or may fail without touching the loop's state is done there first (building an
estimator, a named controller, a restarted twin's devices), then the change itself runs on
the loop thread between two periods (``LoopRunner.submit``), only before the command's
deadline. Adding a command is its dataclass in protocol.py and its ``case`` here.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from app.loop import protocol as p
from app.loop.protocol import IDLE, RUNNING, RunnerError
from app.loop.session import TrialSession

if TYPE_CHECKING:
    from app.loop.runner import LoopRunner
    from core.rig import Rig

__all__ = ["LoopCommands"]

log = logging.getLogger("softarm.loop")


class LoopCommands:
    """``rig_params``: the model a restarted twin's devices are built for (the loop
    process's boot parameters; the runner's own by default). ``on_swap(pid)``: called after
    a twin's devices were swapped in (the loop process watches the new twin's pid)."""

    def __init__(self, runner: LoopRunner, *, rig_params: Callable[[], Any] | None = None,
                 on_swap: Callable[[int | None], None] | None = None) -> None:
        self.runner = runner
        self.rig_params = rig_params or (lambda: runner.rig.params)
        self.on_swap = on_swap

    def run(self, command: p.Command, deadline: float) -> Any:
        """Carry ``command`` out before ``deadline`` (host monotonic clock); its answer."""
        r = self.runner
        match command:
            case p.SetTarget(target=target):
                return r.submit(lambda: self._set_target(target), deadline=deadline)
            case p.SetOpenLoop(pressures_pa=pressures):
                held = np.array(pressures, dtype=float)
                if held.shape != (r.n_muscles,):
                    raise ValueError(f"set_open_loop needs {r.n_muscles} pressures, "
                                     f"got {held.size}")
                return r.submit(lambda: self._set_open_loop(held), deadline=deadline)
            case p.SetController(controller=controller):
                return r.submit(lambda: self._set_controller(controller, None),
                                deadline=deadline)
            case p.ApplyModel(controller=controller, rig_params=rig_params):
                # A calibration's model: the controller, and on the vision path an estimator
                # of the fitted parameters (a camera roll changes gravity), built here.
                estimator = None
                if r.observer.state_source == "vision":
                    from core.vision.estimator import MarkerEstimator

                    estimator = MarkerEstimator(rig_params)
                return r.submit(lambda: self._set_controller(controller, estimator),
                                deadline=deadline)
            case p.StartTrial(spec=spec):
                prepare = getattr(spec.procedure, "prepare", None)
                if prepare is not None:
                    prepare()  # a named controller's build: never in the loop's period
                return r.submit(lambda: self._start_trial(spec), deadline=deadline)
            case p.StopTrial(trial_id=trial_id):
                return r.submit(lambda: self._stop_trial(trial_id), deadline=deadline)
            case p.Resume(clear=clear):
                return r.submit(lambda: self._resume(clear), deadline=deadline)
            case p.SwapTwin(endpoints=endpoints, pid=pid):
                from core.rig import build_twin_rig

                self.swap(build_twin_rig(self.rig_params(), endpoints), deadline)
                if self.on_swap is not None:
                    self.on_swap(pid)
                return None
            case p.RaiseInStep(exc=exc):
                r.step_hook = None if exc is None else _raiser(exc)
                return None
            case _:
                raise RunnerError(f"the loop has no handler for {type(command).__name__}")

    # -- on the loop thread ------------------------------------------------------------------
    def _set_target(self, target: Any) -> None:
        if self.runner.state == RUNNING:
            raise RunnerError("a trial is running; its target is fixed")
        self.runner.target = target

    def _set_open_loop(self, pressures: np.ndarray) -> None:
        r = self.runner
        if r.state != IDLE:
            raise RunnerError(f"open-loop pressures need the idle state (now {r.state})")
        r.open_loop_pa = pressures

    def _set_controller(self, controller: Any, estimator: Any) -> None:
        r = self.runner
        if r.state == RUNNING:
            raise RunnerError("a trial is running; change the controller or apply a "
                              "calibration between trials")
        r.controller = controller
        if estimator is not None:
            r.observer.estimator = estimator

    def _start_trial(self, spec: Any) -> None:
        r = self.runner
        if r.trial is not None:
            raise RunnerError(f"trial {r.trial.id} is running")
        if r.state != IDLE:
            raise RunnerError(f"cannot start a trial in state {r.state}; resume first")
        r.trial = TrialSession(spec, r.t, r.n_muscles, r.estimate_grace_periods)
        if spec.target is not None:
            r.target = spec.target
        r.machine.move(RUNNING)
        r.hub.publish_event("trial_started", spec.id, None)

    def _stop_trial(self, trial_id: int) -> bool:
        r = self.runner
        if r.trial is None or r.trial.id != trial_id:
            return False
        r.end_trial("stopped", "stopped by request")
        r.open_loop_pa = r.safe_pa()
        return True

    def _resume(self, clear: str | None) -> None:
        """Leave fault/estop. ``clear``: the state the caller means to clear, checked here so
        a script that clears a fault it saw never clears an e-stop pressed since (409)."""
        r = self.runner
        if clear is not None and r.state != clear:
            raise RunnerError(f"the loop is in state {r.state}, not {clear}; nothing was "
                              "cleared")
        if not r.machine.latched:
            return
        r.rearm()
        r.machine.move(IDLE)
        r.open_loop_pa = r.safe_pa()
        r.observer.reset()  # the camera's silence counts from now
        r.hub.publish_event("resumed", None, None)

    # -- devices -----------------------------------------------------------------------------
    def swap(self, fresh: Rig, deadline: float) -> None:
        """A restarted twin's devices (camera, board, true shape) in place of the dead one's,
        between two periods; the old ones are then closed (best effort). ``fresh`` is closed
        when the loop does not take them."""
        r = self.runner
        rig = r.rig

        def swap() -> tuple:
            old = (rig.camera, rig.board, rig.truth)
            rig.camera, rig.board, rig.truth = fresh.camera, fresh.board, fresh.truth
            r.observer.rebind(rig)  # it reads the twin's clock from the new truth channel
            return old

        try:
            old = r.submit(swap, deadline=deadline)
        except Exception:
            fresh.close()
            raise
        for device in old:
            try:
                if device is not None:
                    device.close()
            except Exception:  # noqa: BLE001 - the dead twin's devices: best effort
                log.debug("closing a dead twin's device failed", exc_info=True)


def _raiser(exc: BaseException) -> Callable[[], None]:
    """Test hook (``LoopRunner.step_hook``): every period raises ``exc`` until cleared."""
    def hook() -> None:
        raise exc
    return hook
