"""The loop process (``loop_process``): the control loop and the rig's drivers, away from the web
(the in-process sim runs the same ``child_main`` as a thread, app/server/supervision/links.py).

The web process (FastAPI, uvicorn, viser, the recorder, the queue) and the control loop shared
one GIL and one garbage collector: a request thread or a collection that held the GIL for
20-100 ms stopped the loop for that long, real-time priority or not (bench/README.md, issue
22 round 4). Here the same ``LoopRunner`` runs in a process of its own, started and supervised
by the web process (app/server/supervision/loop_client.py), with its own GIL and a small heap.

The web process keeps everything that is not the loop: it sends commands (a target, the gains,
a trial's spec, an e-stop) down one pipe, and this process sends up another what the loop
publishes: each period's snapshot with the loop's state, events, the trial's samples and its
end. The single-owner rule holds: only this process touches the camera and the board.

- The loop thread never waits on the pipe: everything it publishes goes to a queue that one
  sender thread writes out (a web process that is slow to read costs memory, not periods).
- The newest camera frame is published through a shared-memory block (a seqlock, as the
  twin's camera), never through the pipe: the web process reads it when its camera stream or
  its frame store asks, and pairs it with its estimate by the frame's index.
- The twin's health (dead, stopped, its waits for a CPU) is judged here from its pid
  (app/server/supervision/twin_supervisor.py ``TwinWatch``): the loop that must vent on it runs
  here.
- A web process that dies closes the command pipe: this process then vents the board (the
  loop's exit vents) and exits. This process dying, or stalling (its heartbeat,
  app/loop/heartbeat.py, stamped each period), is the web process's fault to act on.
- Every message, both ways, is a dataclass of app/loop/protocol.py; the commands are handled
  in one ``match`` (``Commands.run``), each only before its deadline.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from app.loop import protocol as p
from app.loop.heartbeat import Heartbeat
from app.loop.runner import LoopRunner, RunnerError, TrialSpec

__all__ = ["Boot", "child_main", "run_connections", "status_of", "Commands"]

log = logging.getLogger("softarm.loop")


@dataclass(frozen=True)
class Boot:
    """What the loop process is started with: the first message on its command pipe (the
    process is ``python -m app.loop.child`` started by Popen, its pipes passed as fds)."""

    rig_params: Any  # core.params.RigParams
    controller_config: Any  # core.params.ControllerParams
    seed: int
    endpoints: Any = None  # core.twin.TwinEndpoints: the twin's devices; None: build_rig
    twin_pid: int | None = None
    state_source: str = "vision"
    truth_noise_rad: float = 0.0
    sim_speed: float = 1.0
    camera_silence_s: float = 0.5
    estimate_grace_periods: int = 2
    rt_priority: int = 0
    loop_nice: int = 0
    gc_freeze: bool = True
    opencv_threads: int = 1
    gil_switch_interval_s: float = 0.001
    view_name: str | None = None  # the shared-memory block of the newest frame
    log_level: int = logging.INFO


def status_of(runner: LoopRunner) -> p.LoopStatus:
    """The loop's status as the web process holds it (read by its routes and its queue)."""
    trial = runner.trial
    return p.LoopStatus(runner.state, runner.fault, None if trial is None else trial.spec.id,
                        runner.target, runner.last_end_reason,
                        tuple(float(v) for v in runner.open_loop_pa))


class _View:
    """A frame for the shared-memory view (the sender's own job, never on the pipe)."""

    __slots__ = ("frame",)

    def __init__(self, frame: Any) -> None:
        self.frame = frame


class _Sender:
    """One thread writes the pipe: the loop thread only puts on a queue."""

    def __init__(self, conn: Any, view_name: str | None) -> None:
        self.conn = conn
        self.view_name = view_name
        self._view = None  # core.devices.shm_camera.SeqlockBlock, made at the first frame
        self._view_image = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.broken = threading.Event()
        self._thread = threading.Thread(target=self._run, name="softarm-loop-sender",
                                        daemon=True)
        self._thread.start()

    def put(self, msg: Any) -> None:
        self._q.put(msg)

    def put_view(self, frame: Any) -> None:
        # Best effort: a backlog (a web process that reads slowly) skips frames, never periods.
        if self._q.qsize() < 8:
            self._q.put(_View(frame))

    def close(self, timeout_s: float = 2.0) -> None:
        self._q.put(None)
        self._thread.join(timeout_s)
        if self._view is not None:
            self._view_image = None
            try:
                self._view.close()
            except Exception:  # noqa: BLE001
                pass

    def _write_view(self, frame: Any) -> None:
        import numpy as np

        from core.devices.shm_camera import KIND_FRAME, SeqlockBlock

        image = frame.image
        if self._view is None:
            h, w, c = image.shape
            self._view = SeqlockBlock(self.view_name, create=True, kind=KIND_FRAME,
                                      dims=(h, w, c), payload_bytes=h * w * c)
            self._view_image = np.ndarray((h, w, c), np.uint8, buffer=self._view.payload)
        if image.shape != self._view_image.shape:
            return  # a camera that changed its size mid-run: no view (the loop goes on)
        rig_t = frame.rig_time_s if frame.rig_time_s is not None else float("nan")
        self._view.write(lambda: np.copyto(self._view_image, image), frame.timestamp_s,
                         frame.index, rig_t)

    def _run(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                return
            if self.broken.is_set():
                continue
            try:
                if isinstance(msg, _View):
                    if self.view_name is not None:
                        self._write_view(msg.frame)
                    continue
                self.conn.send(msg)
            except (BrokenPipeError, EOFError, OSError):
                self.broken.set()  # the web process is gone: main() stops the loop
            except Exception:  # noqa: BLE001 - one message that cannot be sent, not the rest
                log.exception("loop process: could not send %s", type(msg).__name__)


class _ChildHub:
    """The TelemetryHub the runner publishes to, forwarding to the web process. Events
    published inside ``capture`` are kept for a trial's end (announced once recorded)."""

    def __init__(self, sender: _Sender, heartbeat: Heartbeat | None = None) -> None:
        self.sender = sender
        self.heartbeat = heartbeat
        self.runner: LoopRunner | None = None
        self._capture: list | None = None
        self._last_frame = None

    def publish_snapshot(self, snap: dict[str, Any]) -> None:
        import time

        runner = self.runner
        if self.heartbeat is not None:
            self.heartbeat.beat(time.monotonic())  # on the loop thread: its period, now
        status = status_of(runner) if runner is not None else p.LoopStatus()
        view_meta = None
        estimate = None
        if runner is not None:
            estimate = runner.latest_estimate
            view = runner.observer.latest_view
            if view is not None and view[0] is not self._last_frame:
                self._last_frame = view[0]
                self.sender.put_view(view[0])
                view_meta = (view[0].index, view[1])
        self.sender.put(p.Period(snap, status, estimate, view_meta))

    def publish_event(self, event: str, trial_id: int | None = None,
                      reason: str | None = None, **extra: Any) -> None:
        if event == "loop_thread_ended":
            import time

            if self.heartbeat is not None:
                self.heartbeat.end(time.monotonic())  # the web process: a death, not a stall
            return
        msg = p.Event(event, trial_id, reason, dict(extra))
        if self._capture is not None:
            self._capture.append(msg)
            return
        self.sender.put(msg)

    def capture(self, fn) -> list:
        self._capture = []
        try:
            fn()
            return self._capture
        finally:
            self._capture = None


class _ChildRecorder:
    """The recorder the runner writes to: samples and ends go to the web process's recorder.
    A trial's end carries its procedure back when the web process reads its state after the
    end (a tracking trial's summary, a sweep's data)."""

    def __init__(self, sender: _Sender, hub: _ChildHub) -> None:
        self.sender = sender
        self.hub = hub
        self.specs: dict[int, TrialSpec] = {}

    def sample(self, period: Any) -> None:
        self.sender.put(p.SampleRow(period))

    def trial_ended(self, end: Any, after=None) -> None:
        events = self.hub.capture(after) if after is not None else []
        spec = self.specs.pop(end.trial_id, None)
        procedure = None
        if spec is not None and spec.kind != "trial":
            procedure = spec.procedure
            if hasattr(procedure, "progress"):
                procedure.progress = None
        runner = self.hub.runner
        self.sender.put(p.TrialEnded(end, procedure, tuple(events),
                                     status_of(runner) if runner is not None else p.LoopStatus()))


def _build(boot: Boot, sender: _Sender, heartbeat: Heartbeat | None
           ) -> tuple[LoopRunner, Any, Any]:
    import sys

    from core.controller import QPController
    from core.rig import build_rig, build_twin_rig

    if boot.gil_switch_interval_s > 0:
        sys.setswitchinterval(boot.gil_switch_interval_s)
    if boot.state_source == "vision":
        import cv2

        cv2.setNumThreads(boot.opencv_threads if boot.opencv_threads > 0 else -1)
    rig = (build_twin_rig(boot.rig_params, boot.endpoints) if boot.endpoints is not None
           else build_rig(boot.rig_params, boot.seed))
    estimator = None
    if boot.state_source == "vision":
        from core.vision.estimators import estimator_for

        estimator = estimator_for(boot.rig_params)
    hub = _ChildHub(sender, heartbeat)
    recorder = _ChildRecorder(sender, hub)
    runner = LoopRunner(
        rig, hub, estimator=estimator,
        controller=QPController(boot.rig_params, boot.controller_config),
        recorder=recorder, state_source=boot.state_source,
        truth_noise_rad=boot.truth_noise_rad, sim_speed=boot.sim_speed,
        camera_silence_s=boot.camera_silence_s,
        estimate_grace_periods=boot.estimate_grace_periods, seed=boot.seed)
    hub.runner = runner
    watch = None
    if boot.twin_pid:
        watch = _watch_twin(runner, boot.twin_pid)
    return runner, recorder, watch


def _watch_twin(runner: LoopRunner, pid: int) -> Any:
    from app.loop.twin_watch import TwinWatch

    watch = TwinWatch(pid)
    runner.health_checks[:] = [watch.fault]
    runner.fault_context = watch.explain
    runner.observer.twin_waited_since = watch.waited_since
    return watch


class Commands:
    """The web process's commands (app/loop/protocol.py). ``EStop``, ``ReportFault`` and
    ``Stop`` are handled at once on the pipe's reader; a ``Call`` runs on a short thread of its
    own that hands it to the runner (app/loop/handlers.py; it waits for the loop thread),
    so the pipe's reader is never held and an e-stop behind a call vents at once. A call is
    carried out only before its deadline, checked here and again by the loop thread just
    before it acts. Its reply goes back through the sender after whatever the call published:
    the web process sees a trial's start event before its reply."""

    def __init__(self, runner: LoopRunner, recorder: _ChildRecorder, sender: _Sender,
                 boot: Boot, watch: Any) -> None:
        self.runner = runner
        self.recorder = recorder
        self.sender = sender
        self.boot = boot
        self.watch = watch

    def handle(self, msg: Any) -> bool:
        """One message from the web process; False: stop."""
        import time

        match msg:
            case p.Stop():
                return False
            case p.EStop(req=req, reason=reason):
                vented, error = self.runner.estop(reason)
                self.sender.put(p.EStopDone(req, vented, error, status_of(self.runner)))
            case p.ReportFault(reason=reason):
                self.runner.report_fault(reason)
            case p.Call(req=req, command=command, deadline=deadline):
                if time.monotonic() > deadline:
                    self._reply(req, False, p.DeadlinePassed(
                        f"{type(command).__name__} reached the loop process after its "
                        "deadline; it was not carried out"))
                else:
                    threading.Thread(target=self._call, args=(req, command, deadline),
                                     daemon=True,
                                     name=f"softarm-loop-{type(command).__name__}").start()
            case _:
                log.error("loop process: unknown message %r", type(msg).__name__)
        return True

    def _call(self, req: int, command: p.Command, deadline: float) -> None:
        try:
            value = self.run(command, deadline)
        except Exception as exc:  # noqa: BLE001 - handed to the caller
            self._reply(req, False, exc)
        else:
            self._reply(req, True, value)

    def _reply(self, req: int, ok: bool, value: Any) -> None:
        if not ok:
            try:
                import pickle

                pickle.dumps(value)
            except Exception:  # noqa: BLE001 - an exception that cannot travel: its words
                value = RunnerError(f"{type(value).__name__}: {value}")
        self.sender.put(p.Reply(req, ok, value, status_of(self.runner)))

    def run(self, command: p.Command, deadline: float) -> Any:
        """Carry ``command`` out (before ``deadline``): the runner's one ``case`` per command
        (app/loop/handlers.py), after what only this process knows of a trial's start."""
        if isinstance(command, p.StartTrial):
            return self._start_trial(command, deadline)
        return self.runner.handlers.run(command, deadline)

    def _start_trial(self, command: p.StartTrial, deadline: float) -> None:
        spec = command.spec
        procedure = spec.procedure
        if spec.kind == "calibration" and getattr(procedure, "progress", False) is None:
            sender, tid = self.sender, spec.id

            def progress(done: int, total: int) -> None:  # loop thread: a put, never a wait
                sender.put(p.Progress(tid, done, total))
            procedure.progress = progress
        self.recorder.specs[spec.id] = spec
        try:
            self.runner.handlers.run(command, deadline)
        except BaseException:
            self.recorder.specs.pop(spec.id, None)
            raise

    def watch_twin(self, pid: int | None) -> None:
        """A restarted twin's devices were swapped in: watch its process instead."""
        if pid:
            if self.watch is not None:
                self.watch.close()
            self.watch = _watch_twin(self.runner, pid)


def child_main(conn_in: Any, conn_out: Any, boot: Boot, *,
               on_built: Callable[[LoopRunner], None] | None = None,
               in_process: bool = False) -> int:
    """The loop process: build the rig and the loop, run the web process's commands until it
    says stop or is gone, then stop the loop (which vents). Returns the exit code: 0, or 3
    when the loop thread itself ended (a bug outside its period's guard): the process then
    exits, so that the web process sees a dead loop (vent, abort, fault) rather than a silent
    one. ``in_process``: the same, as a thread of the web process over an in-memory channel
    (app/server/supervision/links.py ``ThreadLink``), which keeps that process's logging and
    signals; ``on_built`` is handed the runner (its tests reach into it)."""
    if not in_process:
        logging.basicConfig(level=boot.log_level, format="%(asctime)s %(levelname)s "
                            "%(name)s [loop process]: %(message)s")
        # SIGUSR1 prints every thread's stack to stderr: the web process asks for it before
        # it kills a stalled loop process, so the log says where the loop thread was held.
        import faulthandler
        import signal
        import sys

        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)
    sender = _Sender(conn_out, boot.view_name)
    heartbeat = None
    try:
        if boot.view_name is not None:
            heartbeat = Heartbeat(f"{boot.view_name}-hb", create=True)
        runner, recorder, watch = _build(boot, sender, heartbeat)
        if on_built is not None:
            on_built(runner)
    except Exception as exc:  # noqa: BLE001 - said to the web process, which refuses to start
        log.error("loop process: the rig did not start: %s", exc, exc_info=log.isEnabledFor(
            logging.DEBUG))
        sender.put(p.BootFailed(f"{type(exc).__name__}: {exc}"))
        sender.close()
        return 1
    if boot.gc_freeze:
        from core.host import freeze_startup_heap

        freeze_startup_heap()
    runner.start()
    scheduling = _prioritise(runner, boot)
    # The web process takes nothing before Ready (the periods before it are dropped there).
    sender.put(p.Ready(tuple(float(v) for v in runner.max_pressures_pa), runner.dt,
                       heartbeat.name if heartbeat is not None else "", scheduling,
                       getattr(runner._thread, "native_id", None) or 0))
    commands = Commands(runner, recorder, sender, boot, watch)
    # A restarted twin's devices are built for the boot's model, and its pid watched here.
    runner.handlers.rig_params = lambda: boot.rig_params
    runner.handlers.on_swap = commands.watch_twin
    code = 0
    try:
        while not sender.broken.is_set():
            # Polled often: a loop thread that ended is an exit (code 3) well inside the web
            # process's stall rule, so that the web process reads why.
            if not conn_in.poll(0.05):
                if not runner.alive:
                    log.error("loop process: the loop thread ended; venting and exiting")
                    code = 3
                    break
                continue
            try:
                msg = conn_in.recv()
            except (EOFError, OSError):
                log.warning("loop process: the web process is gone; venting and exiting")
                break
            if not commands.handle(msg):
                break
    finally:
        runner.stop()  # its thread's finally vents the board
        if runner.alive:
            try:
                runner.rig.board.vent()
            except Exception:  # noqa: BLE001
                pass
        runner.rig.close()
        if commands.watch is not None:
            commands.watch.close()
        sender.close()
        if heartbeat is not None:
            heartbeat.close(unlink=True)
    return code


def _prioritise(runner: LoopRunner, boot: Boot) -> str:
    """Apply ``loop_nice`` and ``rt_priority`` to the loop's threads; returns the scheduling
    granted, in words (the web process logs it at start)."""
    import os

    from core.host import set_realtime

    threads = (getattr(runner, "_thread", None), getattr(runner, "_venter", None),
               threading.current_thread())
    granted = "the default scheduling (SCHED_OTHER)"
    if boot.loop_nice != 0 and hasattr(os, "setpriority"):
        tid = getattr(runner._thread, "native_id", None)
        try:
            if tid is not None:
                os.setpriority(os.PRIO_PROCESS, tid, boot.loop_nice)
                granted = f"SCHED_OTHER at nice {boot.loop_nice}"
        except OSError as exc:
            log.warning("loop_nice %d refused (%s)", boot.loop_nice, exc)
            granted += f" (loop_nice {boot.loop_nice} refused: {exc})"
    if boot.rt_priority > 0:
        for thread in threads:
            tid = getattr(thread, "native_id", None)
            if tid is None:
                continue
            why = set_realtime(boot.rt_priority, tid)
            if why is not None:
                log.warning("rt_priority: %s; the loop runs at the default priority", why)
                return f"{granted} (rt_priority {boot.rt_priority} refused: {why})"
            log.info("%s thread %d real-time (SCHED_FIFO %d)", thread.name, tid,
                     boot.rt_priority)
        granted = f"SCHED_FIFO {boot.rt_priority} (the loop, its vent and its command threads)"
    return granted


def run_connections(conn_in: Any, conn_out: Any, **how: Any) -> int:
    """The loop on two connections whose first message is the Boot (``child_main``'s
    keywords in ``how``)."""
    try:
        boot = conn_in.recv()
    except (EOFError, OSError):
        return 1
    return child_main(conn_in, conn_out, boot, **how)


def main(argv: list[str]) -> int:
    """``python -m app.loop.child CMD_FD PUB_FD`` (started by ``ProcessLink``,
    app/server/supervision/links.py): the first message on the command pipe is the Boot."""
    from multiprocessing.connection import Connection

    return run_connections(Connection(int(argv[0]), writable=False),
                           Connection(int(argv[1]), readable=False))


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv[1:]))
