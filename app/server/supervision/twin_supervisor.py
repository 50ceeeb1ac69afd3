"""``softarm serve`` on a sim rig: start the digital twin as a child process, watch it, stop it.

The twin (``softarm twin``, core/twin.py) is the sim rig's hardware. The supervisor starts it
with the lab's own rig parameters, waits for the endpoints line, and from then on a thread
waits on the process: a twin that exits is a device fault like a pulled cable, reported by
``fault()`` (the loop checks it each period, vents and aborts with a reason naming the twin).
``stop()`` ends it (SIGTERM, then SIGKILL) and removes what a killed twin leaves behind. The
child holds the read end of a pipe as its stdin, so it also ends if this process dies.

The twin runs in a session (and so a process group) of its own: a Ctrl-C in the terminal goes
to the terminal's foreground group, the server, and not to the twin. The server then shuts
down in order, the loop venting the board while the twin still answers, and ends the twin
last (``Lab.stop``); with the twin in the same group it died at the same instant and the vent
on the loop's exit failed with "link down".
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from app.loop.twin_watch import TwinWatch, WaitHistory, proc_stopped, run_delays, stopped_reason
from core.params import RigParams, rig_to_dict
from core.twin import TwinEndpoints

__all__ = ["TwinSupervisor", "ExternalTwin", "TwinWatch", "TwinError", "WaitHistory",
           "run_delays"]

log = logging.getLogger("softarm.twin")


class TwinError(RuntimeError):
    """The twin did not start (the message says why, with its last words)."""


class TwinSupervisor:
    def __init__(self, params: RigParams, seed: int = 0, *, start_timeout_s: float = 30.0,
                 rt_priority: int = 0) -> None:
        self.params = params
        # > 0: the twin asks for SCHED_FIFO at this priority before it starts its threads.
        self.rt_priority = rt_priority
        self.seed = seed
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen | None = None
        self.endpoints: TwinEndpoints | None = None
        self._died: str | None = None
        self._stopping = False
        self._stderr_tail: list[str] = []
        self._rig_file: Path | None = None
        # The twin's threads' run-queue waits, sampled every ``wait_sample_s`` (~20 s kept):
        # the heartbeat's rule asks how long the twin waited for a CPU since its last beat.
        self.wait_sample_s = 0.2
        self._waits = WaitHistory()

    def start(self) -> TwinEndpoints:
        """Start the twin (again, after it died: a supervisor can be started once more)."""
        self._died, self._stopping, self._stderr_tail = None, False, []
        self.endpoints = None
        fd, name = tempfile.mkstemp(prefix="softarm-twin-rig-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(rig_to_dict(self.params), f, default=str)
        self._rig_file = Path(name)
        cmd = [sys.executable, "-m", "app.cli", "twin", "--rig-json", name,
               "--seed", str(self.seed), "--watch-stdin"]
        if self.rt_priority > 0:
            cmd += ["--rt-priority", str(self.rt_priority)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True,
                                     cwd=Path(__file__).resolve().parents[3], bufsize=1,
                                     start_new_session=True)
        threading.Thread(target=self._drain_stderr, name="twin-stderr", daemon=True).start()
        line: list[str] = []
        reader = threading.Thread(target=lambda: line.append(self.proc.stdout.readline()),
                                  daemon=True)
        reader.start()
        reader.join(self.start_timeout_s)
        if not line or not line[0].strip():
            code = self.proc.poll()
            self.stop()
            why = (f"exited with code {code}" if code is not None
                   else f"gave no endpoints within {self.start_timeout_s:g} s")
            raise TwinError(f"the digital twin {why}: " + " | ".join(self._stderr_tail[-3:]))
        try:
            self.endpoints = TwinEndpoints.from_json(line[0])
        except ValueError as exc:
            self.stop()
            raise TwinError(f"the digital twin printed {line[0].strip()[:200]!r}: {exc}") \
                from exc
        threading.Thread(target=self._wait, name="twin-watch", daemon=True).start()
        self._waits = WaitHistory()
        threading.Thread(target=self._sample_waits, args=(self.proc, self._waits),
                         name="twin-waits", daemon=True).start()
        log.info("digital twin pid %d: %s", self.proc.pid, self.endpoints)
        return self.endpoints

    def _drain_stderr(self) -> None:
        proc = self.proc
        assert proc is not None and proc.stderr is not None
        for text in proc.stderr:
            text = text.rstrip()
            if text:
                self._stderr_tail = [*self._stderr_tail[-19:], text]

    def _wait(self) -> None:
        proc = self.proc
        assert proc is not None
        code = proc.wait()
        if not self._stopping:
            self._died = self._reason(proc.pid, code)
            log.error("%s", self._died)

    def fault(self) -> str | None:
        """None while the twin runs; else the reason (a camera/board fault naming the twin)."""
        if self._died is None and self.proc is not None and not self._stopping \
                and proc_stopped(self.proc.pid):
            # Stopped (SIGSTOP, a debugger) is a fact, not a timing judgement: said at once,
            # where a starved twin is not a fault (issue 22).
            return stopped_reason(self.proc.pid)
        return self._died

    def _sample_waits(self, proc: subprocess.Popen, history: WaitHistory) -> None:
        while proc.poll() is None and not self._stopping and self.proc is proc:
            history.add(time.monotonic(), run_delays(proc.pid))
            time.sleep(self.wait_sample_s)

    def run_delays(self) -> dict[int, float] | None:
        """The twin's threads' run-queue waits now (``run_delays``); None without a twin."""
        proc = self.proc
        if proc is None or self._died is not None or self._stopping:
            return None
        return run_delays(proc.pid)

    def waited_since(self, t: float) -> float | None:
        """How long the twin waited for a CPU since host time ``t`` (the most any of its
        threads did), for the heartbeat's rule in the twin's terms (app/loop/observe.py);
        None where that cannot be seen."""
        return self._waits.waited_since(t, self.run_delays())

    def mark_dead(self, reason: str) -> None:
        """A twin that runs no more for a reason of the server's (stopped after a failed
        restart): reported like one that died."""
        self._died = reason

    def explain(self, wait_s: float = 0.3) -> str | None:
        """The twin's death as the cause of a device fault: a twin that is exiting closes its
        pty and stops its frames a moment before it can be reaped, so wait briefly for it."""
        proc = self.proc
        if self._died is None and proc is not None and not self._stopping:
            try:
                code = proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                return None
            return self._died or self._reason(proc.pid, code)
        return self._died

    @staticmethod
    def _reason(pid: int, code: int) -> str:
        return f"digital twin died (pid {pid}, exit code {code})"

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping = True
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout_s)
        if proc is not None:
            for stream in (proc.stdin, proc.stdout):
                try:
                    if stream is not None:
                        stream.close()
                except OSError:
                    pass
        self._cleanup()

    def _cleanup(self) -> None:
        # A killed twin cannot unlink its shared memory; its names are known here.
        if self.endpoints is not None:
            for name in (self.endpoints.camera, self.endpoints.truth):
                try:
                    os.unlink(f"/dev/shm/{name}")
                except OSError:
                    pass
        if self._rig_file is not None:
            self._rig_file.unlink(missing_ok=True)


class ExternalTwin:
    """A twin this server did not start (another container): nothing to supervise, so its
    health is its side channel's age. A twin whose true shape has not moved on for
    ``stale_s`` is reported as gone, like a supervised one that died."""

    def __init__(self, endpoints_json: str, stale_s: float = 2.0) -> None:
        try:
            self.endpoints = TwinEndpoints.from_json(endpoints_json)
        except ValueError as exc:
            raise TwinError(f"twin_endpoints: {exc}") from exc
        self.stale_s = stale_s
        self.pid = self.endpoints.pid or None
        self._truth = None

    def start(self) -> TwinEndpoints:
        from core.devices.shm_camera import ShmTruthReader

        self._truth = ShmTruthReader(self.endpoints.truth)
        return self.endpoints

    def fault(self) -> str | None:
        import time

        sample = self._truth.read() if self._truth is not None else None
        if sample is None:
            return None
        age = time.monotonic() - sample[4]
        if age > self.stale_s:
            return f"digital twin not running (its side channel is {age:.1f} s old)"
        return None

    def explain(self) -> str | None:
        return self.fault()

    def stop(self) -> None:
        if self._truth is not None:
            self._truth.close()
            self._truth = None
