"""How the web process reaches its control loop: two links, one protocol (issue 33: one loop).

The loop is always ``app/loop/child.py``'s ``serve``: the same LoopRunner, the same commands
and messages (app/loop/protocol.py), pickled down one connection and up another. What differs
is only where it runs:

- ``ProcessLink``: a process of its own (``python -m app.loop.child``, two ``os.pipe``), the
  production path (``Settings.loop_process``, on by default): its own GIL and heap, and a
  loop the web process can kill outright when it must act for it.
- ``ThreadLink``: a thread of this process, over an in-memory channel
  (``multiprocessing.Pipe``, so every message is pickled as it is over the process's pipes).
  The in-process sim uses it (its lock-step plant lives in the loop, and tests reach into it
  through ``local``), and so does ``loop_process = false``. A thread cannot be killed: acting
  for a stalled one closes its channel (nothing it queued is carried out, it stops at its next
  period) and vents its board through the same board object, which the stalled thread is not
  using. That is why hardware should keep the process.

Both links give the web process the same handles: ``pid``, ``poll`` (an exit code once the
loop is gone), ``wait``, ``kill``, ``dump_stacks`` (where a stalled loop thread was held),
``vent`` (the board through the web side's own handle) and ``who`` (for the operator's words).
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection, Pipe
from pathlib import Path
from typing import Any

from app.server.supervision.watchdog import vent_from_web

__all__ = ["ProcessLink", "ThreadLink"]

log = logging.getLogger("softarm.loop")


class ProcessLink:
    """The loop in a process of its own; its pipes' far ends are held only by it, so either
    side reads EOF when the other dies."""

    local = None  # nothing of the loop lives in this process
    same_process = False  # this process's holds do not hold it
    name = "the control loop process"

    def __init__(self) -> None:
        self.proc: subprocess.Popen | None = None

    def open(self) -> tuple[Connection, Connection]:
        """Start the loop process: (commands to it, what it publishes)."""
        cmd_r, cmd_w = os.pipe()
        pub_r, pub_w = os.pipe()
        # A session of its own, as the twin's: a terminal's Ctrl-C reaches only the server,
        # which then stops it in order (the loop vents on its way out).
        self.proc = subprocess.Popen([sys.executable, "-m", "app.loop.child", str(cmd_r),
                                      str(pub_w)], pass_fds=(cmd_r, pub_w),
                                     start_new_session=True,
                                     cwd=Path(__file__).resolve().parents[3])
        os.close(cmd_r)
        os.close(pub_w)
        return Connection(cmd_w, readable=False), Connection(pub_r, writable=False)

    @property
    def pid(self) -> int:
        return self.proc.pid if self.proc is not None else 0

    @property
    def who(self) -> str:
        return f"{self.name} (pid {self.pid})"

    def poll(self) -> int | None:
        return self.proc.poll() if self.proc is not None else -1

    def wait(self, timeout_s: float) -> bool:
        """True once it exited within ``timeout_s``."""
        try:
            self.proc.wait(timeout_s)
            return True
        except subprocess.TimeoutExpired:
            return False

    def kill(self) -> None:
        """SIGKILL (a stopped process too) and reap it: its board's port is free after."""
        try:
            self.proc.kill()
            if not self.wait(2.0):
                log.error("%s did not exit on SIGKILL", self.who)
        except OSError:
            pass

    def stop(self, timeout_s: float) -> None:
        """After its Stop: the exit it makes (venting), else terminate, else kill."""
        if self.wait(timeout_s):
            return
        for signal_it in (self.proc.terminate, self.proc.kill):
            if self.proc.poll() is not None:
                return
            signal_it()
            self.wait(2.0)

    def dump_stacks(self) -> None:
        """Its threads' stacks to its stderr, the server's log (faulthandler on SIGUSR1,
        app/loop/child.py); a short wait lets it, before the kill."""
        try:
            os.kill(self.pid, signal.SIGUSR1)
            time.sleep(0.05)
        except OSError:
            pass

    def vent(self, boot: Any) -> tuple[bool, str]:
        return vent_from_web(boot)


class ThreadLink:
    """The loop as a thread of this process, through the same protocol in memory."""

    name = "the control loop thread"
    same_process = True  # held by whatever holds this process (its GIL, a collection)

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._code: int | None = None
        self._conns: tuple[Connection, Connection] | None = None
        self.local: Any = None  # the loop's LoopRunner, once built (tests reach into it)

    def open(self) -> tuple[Connection, Connection]:
        from app.loop.child import run_connections

        cmd_r, cmd_w = Pipe(duplex=False)
        pub_r, pub_w = Pipe(duplex=False)

        def run() -> None:
            try:
                self._code = run_connections(cmd_r, pub_w, on_built=self._built,
                                             in_process=True)
            except BaseException:  # noqa: BLE001 - a loop that ended by a bug: an exit code
                log.exception("the in-process control loop ended")
                self._code = 3
            finally:
                for conn in (cmd_r, pub_w):
                    conn.close()
        self._thread = threading.Thread(target=run, name="softarm-loop-main", daemon=True)
        self._thread.start()
        self._conns = (cmd_w, pub_r)
        return cmd_w, pub_r

    def _built(self, runner: Any) -> None:
        self.local = runner

    @property
    def pid(self) -> int:
        return os.getpid()

    @property
    def who(self) -> str:
        return f"{self.name} (in this process)"

    def poll(self) -> int | None:
        if self._thread is None:
            return -1
        return None if self._thread.is_alive() else (self._code if self._code is not None
                                                     else 0)

    def wait(self, timeout_s: float) -> bool:
        if self._thread is not None:
            self._thread.join(timeout_s)
        return self.poll() is not None

    def kill(self) -> None:
        """Close its command channel: the loop reads EOF and stops (its exit vents, then it
        closes its publish end, which ends this side's reader); a loop thread held inside a
        period stops at the end of it, its commands refused by a vented board (``vent``).
        Never waits for a held thread."""
        runner = self.local
        if runner is not None:
            runner._stop.set()  # noqa: SLF001 - the loop thread's own stop flag
        if self._conns is not None:
            try:
                self._conns[0].close()
            except OSError:
                pass

    def stop(self, timeout_s: float) -> None:
        if not self.wait(timeout_s):
            log.error("%s did not end within %.1f s", self.who, timeout_s)

    def dump_stacks(self) -> None:
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)

    def vent(self, boot: Any) -> tuple[bool, str]:
        """The loop's own board object, vented from this thread (a stalled loop thread is
        not using it; a vented board refuses the command a thread that wakes would send)."""
        runner = self.local
        if runner is None:
            return False, "the in-process control loop had no board yet"
        try:
            runner.rig.board.vent()
        except Exception as exc:  # noqa: BLE001 - said in the fault's reason
            log.error("could not vent the board from the web side (%s)", exc)
            return False, f"{type(exc).__name__}: {exc}"
        log.warning("vented the board from the web side")
        return True, "vented"
