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

A loop process that dies (killed, a crash in a driver's C code) is a fault like a silent
camera: the board is vented (opened again from here: the twin's pty or the Arduino's port; on
the in-process sim the board died with it), a running trial ends ``aborted`` with the reason,
and the loop shows ``fault``. The operator's resume starts a new loop process.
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
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.loop import snapshot as wire
from app.loop.child import Boot
from app.loop.runner import RunnerError, TrialEnd, TrialSpec
from core.devices.base import Frame

__all__ = ["LoopProcess", "LoopProcessError"]

log = logging.getLogger("softarm.loop")

_views = itertools.count(1)


class LoopProcessError(RuntimeError):
    """The loop process did not start (the message says why)."""


class LoopProcess:
    def __init__(self, boot: Boot, hub: Any, *, controller: Any, recorder: Any = None,
                 estimator: Any = None, start_timeout_s: float = 60.0,
                 call_timeout_s: float = 3.0) -> None:
        self.boot = dataclasses.replace(
            boot, view_name=boot.view_name or f"softarm-view-{os.getpid()}-{next(_views)}")
        self.hub = hub
        self.recorder = recorder
        self.controller = controller
        # The web process's copy (the calibration's rod points); the loop process has its own.
        self.estimator = estimator
        self.start_timeout_s = start_timeout_s
        self.call_timeout_s = call_timeout_s
        self.rate_hz = float(controller.config.rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.n_muscles = int(boot.rig_params.n_muscles)
        self.max_pressures_pa = tuple(float(v) for v in boot.rig_params.max_pressures_pa)
        self.period_listeners: list[Callable[[dict], None]] = []
        self.trial_end_listeners: list[Callable[[int, str], None]] = []
        self.health_checks: list[Callable[[], str | None]] = []  # judged in the loop process
        self.fault_context: Callable[[], str | None] | None = None
        # The mirror of the loop's state.
        self.state = "idle"
        self.fault: dict[str, str] | None = None
        self.target = None
        self._trial_id: int | None = None
        self.last_end_reason: str | None = None
        self.latest_estimate = None
        self.open_loop_pa = np.zeros(self.n_muscles)  # the idle setpoints (N,), Pa
        self._last_command = np.zeros(self.n_muscles)
        # Views: the newest frame's estimate by frame index; the frame itself in shm.
        self._view_estimates: OrderedDict[int, Any] = OrderedDict()
        self._view_block = None
        self._view_cache: tuple[int, tuple[Frame, Any]] | None = None
        self._view_lock = threading.Lock()
        self._specs: dict[int, TrialSpec] = {}
        self._pending: dict[int, tuple[threading.Event, list]] = {}
        self._pending_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._req = itertools.count(1)
        self._proc: Any = None
        self._conn_out: Any = None  # commands, to the loop process
        self._conn_in: Any = None  # what it publishes
        self._reader: threading.Thread | None = None
        self._stopping = False
        self._dead: str | None = None
        self._restart_lock = threading.Lock()
        self.pid: int | None = None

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
        first = None
        try:
            conn_out.send(self.boot)
            deadline = time.monotonic() + self.start_timeout_s
            while time.monotonic() < deadline:
                if conn_in.poll(0.2):
                    first = conn_in.recv()
                    break
                if proc.poll() is not None:
                    break
        except (EOFError, OSError):
            first = None
        if first is None or first[0] != "ready":
            why = (first[1] if first is not None and first[0] == "error"
                   else f"exited with code {proc.poll()}" if proc.poll() is not None
                   else f"was not ready within {self.start_timeout_s:g} s")
            self._kill(proc)
            for conn in (conn_out, conn_in):
                conn.close()
            raise LoopProcessError(f"the control loop process did not start: {why}")
        self._proc, self._conn_out, self._conn_in = proc, conn_out, conn_in
        self.pid = proc.pid
        self._dead = None
        self._stopping = False
        self.state, self.fault, self._trial_id = "idle", None, None
        self._reader = threading.Thread(target=self._read, args=(proc, conn_in),
                                        name="softarm-loop-reader", daemon=True)
        self._reader.start()
        if self.health_checks and not getattr(self, "_health_started", False):
            self._health_started = True
            threading.Thread(target=self._check_health, name="softarm-loop-health",
                             daemon=True).start()
        log.info("control loop process pid %d", proc.pid)

    def _check_health(self) -> None:
        """Checks of this process (a twin it did not start): a reason is reported to the loop
        process once while the loop is armed (it vents and records the fault)."""
        reported: str | None = None
        while not self._stopping:
            if self.state in ("idle", "running") and self._dead is None:
                reason = next((r for r in (check() for check in self.health_checks)
                               if r is not None), None)
                if reason is not None and reason != reported:
                    self.report_fault(reason)
                reported = reason
            elif self.state not in ("idle", "running"):
                reported = None
            time.sleep(self.dt)

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping = True
        proc = self._proc
        if proc is None:
            return
        try:
            self._send(("stop",))
        except RunnerError:
            pass
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._kill(proc)
        if self._reader is not None:
            self._reader.join(timeout_s)
        self._unlink_view()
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
        """Why the loop process is not running (it died; the operator's resume restarts it)."""
        return self._dead

    # -- the mirror --------------------------------------------------------------------------
    @property
    def running_trial_id(self) -> int | None:
        return self._trial_id

    @property
    def state_source(self) -> str:
        return self.boot.state_source

    @property
    def latest_view(self) -> tuple[Frame, Any] | None:
        """The newest frame with its own estimate, read from the loop process's shared-memory
        block when it changed (the same object until then: the camera stream compares)."""
        if self.boot.state_source != "vision":
            return None
        with self._view_lock:
            block = self._view_block
            if block is None:
                if not self._view_estimates:
                    return None
                from core.devices.shm_camera import KIND_FRAME, SeqlockBlock

                try:
                    block = self._view_block = SeqlockBlock(self.boot.view_name,
                                                            kind=KIND_FRAME)
                except Exception:  # noqa: BLE001 - not written yet
                    return None
            seq = block.seq
            cached = self._view_cache
            if cached is not None and cached[0] == seq:
                return cached[1]
            h, w, c = block.dims
            out = np.empty((h, w, c), np.uint8)
            src = np.ndarray((h, w, c), np.uint8, buffer=block.payload)
            try:
                got = block.read(lambda: np.copyto(out, src), max_wait_s=0.05)
            except Exception:  # noqa: BLE001 - torn: the previous view stands
                return cached[1] if cached is not None else None
            if got is None:
                return None
            seq, stamp, index, extra = got
            estimate = self._view_estimates.get(index)
            if estimate is None:
                return cached[1] if cached is not None else None
            view = (Frame(out, stamp, index, None if np.isnan(extra) else extra), estimate)
            self._view_cache = (seq, view)
            return view

    @latest_view.setter
    def latest_view(self, view: Any) -> None:
        with self._view_lock:
            self._view_cache = None
            self._view_estimates.clear()

    def _mirror(self, mirror: tuple | None) -> None:
        if mirror is None or self._dead is not None:
            return
        (self.state, self.fault, self._trial_id, self.target, self.last_end_reason,
         open_loop) = mirror
        self.open_loop_pa = np.array(open_loop, dtype=float)

    # -- commands ----------------------------------------------------------------------------
    def _send(self, msg: tuple) -> None:
        conn = self._conn_out
        if conn is None:
            raise RunnerError("the control loop is not running")
        try:
            with self._send_lock:
                conn.send(msg)
        except (BrokenPipeError, EOFError, OSError) as exc:
            raise RunnerError(f"the control loop process is gone ({exc})") from exc

    def _call(self, name: str, *args: Any, timeout_s: float | None = None) -> Any:
        if self._dead is not None:
            raise RunnerError(f"the loop is in state fault ({self._dead}); resume first")
        req = next(self._req)
        done = threading.Event()
        box: list = []
        with self._pending_lock:
            self._pending[req] = (done, box)
        try:
            self._send(("call", req, name, args))
            if not done.wait(self.call_timeout_s if timeout_s is None else timeout_s):
                raise TimeoutError(f"the control loop process did not answer {name}")
        finally:
            with self._pending_lock:
                self._pending.pop(req, None)
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def submit(self, fn: Callable[[], Any], timeout_s: float = 3.0) -> Any:
        raise RunnerError("the loop runs in its own process (loop_process): it takes named "
                          "commands, not functions")

    def set_target(self, target: Any) -> None:
        self._call("set_target", target)

    def set_open_loop(self, pressures_pa: tuple[float, ...]) -> None:
        pressures = tuple(float(v) for v in pressures_pa)
        if len(pressures) != self.n_muscles:
            raise ValueError(f"set_open_loop needs {self.n_muscles} pressures, "
                             f"got {len(pressures)}")
        self._call("set_open_loop", pressures)

    def set_controller(self, controller: Any) -> None:
        self._call("set_controller", controller)
        self.controller = controller

    def apply_model(self, controller: Any, rig_params: Any) -> None:
        """A calibration's model for the loop process's controller and estimator."""
        self._call("apply_model", controller, rig_params)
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
            self._call("swap_twin", endpoints, pid, timeout_s=15.0)
        self.boot = dataclasses.replace(self.boot, endpoints=endpoints, twin_pid=pid)

    def start_trial(self, spec: TrialSpec) -> None:
        self._specs[spec.id] = spec
        try:
            self._call("start_trial", self._travelling(spec))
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
        self._call("raise_in_step", exc)

    def stop_trial(self, trial_id: int) -> bool:
        return bool(self._call("stop_trial", trial_id))

    def resume(self, clear: str | None = None) -> None:
        if self._dead is not None:
            if clear is not None and clear != "fault":
                raise RunnerError(f"the loop is in state fault, not {clear}; nothing was "
                                  "cleared")
            self._restart()
            return
        self._call("resume", clear)

    def estop(self, reason: str = "e-stop", wait_s: float = 0.05) -> None:
        """The loop process vents at once, on its own thread to the board."""
        try:
            self._send(("estop", reason))
        except RunnerError:
            log.warning("e-stop: the loop process is gone (its board was vented when it died)")

    def report_fault(self, reason: str) -> None:
        try:
            self._send(("report_fault", reason))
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
                log.exception("loop process: handling %s failed", msg[0])
        try:
            proc.wait(2.0)
        except subprocess.TimeoutExpired:
            pass
        if not self._stopping:
            self._died(proc)

    def _dispatch(self, msg: tuple) -> None:
        kind = msg[0]
        if kind == "period":
            _k, snap, mirror, estimate, view_meta = msg
            self._mirror(mirror)
            if estimate is not None:
                self.latest_estimate = estimate
            if view_meta is not None:
                with self._view_lock:
                    self._view_estimates[view_meta[0]] = view_meta[1]
                    while len(self._view_estimates) > 8:
                        self._view_estimates.popitem(last=False)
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
        elif kind == "event":
            _k, event, tid, reason, extra = msg
            self.hub.publish_event(event, tid, reason, **extra)
        elif kind == "sample":
            if self.recorder is not None:
                self.recorder.sample(msg[1])
        elif kind == "progress":
            _k, tid, done, total = msg
            spec = self._specs.get(tid)
            progress = getattr(spec.procedure, "progress", None) if spec is not None else None
            if progress is not None:
                progress(done, total)
        elif kind == "trial_end":
            _k, end, procedure, events, mirror = msg
            self._mirror(mirror)
            self._trial_ended(end, procedure, events)
        elif kind == "reply":
            _k, req, ok, value, mirror = msg
            self._mirror(mirror)
            with self._pending_lock:
                pending = self._pending.get(req)
            if pending is not None:
                pending[1].append((ok, value))
                pending[0].set()

    def _trial_ended(self, end: TrialEnd, procedure: Any, events: list) -> None:
        spec = self._specs.pop(end.trial_id, None)
        if spec is not None and procedure is not None:
            # The final state into this process's own procedure (its end_record reads it).
            local = spec.procedure
            kept = {k: getattr(local, k) for k in ("progress",) if hasattr(local, k)}
            local.__dict__.update(procedure.__dict__)
            local.__dict__.update(kept)
        if spec is not None and spec.end_record is not None:
            end = dataclasses.replace(end, more=spec.end_record)
        hub = self.hub

        def announce() -> None:
            for event, tid, reason, extra in events:
                hub.publish_event(event, tid, reason, **extra)

        if self.recorder is not None:
            self.recorder.trial_ended(end, after=announce)
        else:
            announce()
        self.last_end_reason = end.reason
        for fn in self.trial_end_listeners:
            try:
                fn(end.trial_id, end.status)
            except Exception:  # noqa: BLE001
                log.exception("trial-end listener failed")

    # -- the loop process's death ------------------------------------------------------------
    def _died(self, proc: Any) -> None:
        code = proc.poll()
        reason = (f"the control loop process died (pid {proc.pid}, exit code {code}). The "
                  "board was vented; press Resume to start it again")
        log.error("%s", reason)
        self._vent_from_here()
        self._dead = reason
        tid = self._trial_id
        self.state = "fault"
        self.fault = {"reason": reason, "at": wire.now_iso()}
        self._trial_id = None
        self._fail_pending(reason)
        if tid is not None:
            # The procedure's state died with the process: no end_record (its summary).
            spec = self._specs.get(tid)
            if spec is not None:
                self._specs[tid] = dataclasses.replace(spec, end_record=None)
            end = TrialEnd(tid, "aborted", reason, None, None, self._last_command.copy())
            self._trial_ended(end, None, [("trial_aborted", tid, reason, {})])
        self.hub.publish_event("fault", None, reason)
        last = getattr(self, "_last_snap", None)
        if isinstance(last, dict):
            # The last word on the loop until it runs again: vented, in fault, no trial.
            snap = {k: v for k, v in last.items() if k != "seq"}
            snap.update(state="fault", fault=self.fault, trial=None,
                        command_kpa=[0.0] * self.n_muscles)
            self.hub.publish_snapshot(snap)

    def _vent_from_here(self) -> None:
        """The dead loop process's board, opened from here and vented (best effort: a board
        that cannot be opened has its own watchdog, which vents it)."""
        params = self.boot.rig_params
        port = None
        board_params = params.board
        if self.boot.endpoints is not None:
            from core.rig import twin_board_params

            port = self.boot.endpoints.board_port
            board_params = twin_board_params(params)
        elif params.kind == "hardware":
            port = params.board.port or None
        else:
            return  # the in-process sim: its board died with the process
        try:
            from core.devices.serial_board import SerialBoard

            board = SerialBoard.open(port, board_params, params.max_pressures_pa)
            try:
                board.vent()
            finally:
                board.close()
            log.warning("vented the board from the web process after the loop process died")
        except Exception as exc:  # noqa: BLE001
            log.error("could not vent the board after the loop process died (%s); its "
                      "watchdog vents it", exc)

    def _restart(self) -> None:
        with self._restart_lock:
            if self._dead is None:
                return
            log.warning("starting the control loop process again (%s)", self._dead)
            for conn in (self._conn_out, self._conn_in):
                if conn is not None:
                    conn.close()
            self._unlink_view()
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

    def _unlink_view(self) -> None:
        with self._view_lock:
            block, self._view_block, self._view_cache = self._view_block, None, None
            self._view_estimates.clear()
        if block is not None:
            block.close()
        try:
            os.unlink(f"/dev/shm/{self.boot.view_name}")
        except OSError:
            pass
