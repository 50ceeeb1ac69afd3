"""The web process's judgement of the loop process, and what it does when it acts for it
(issue 33: safety that holds across the boundary).

The loop thread stamps a heartbeat each period (app/loop/heartbeat.py). ``stalled`` reads
it fresh: no period for ``stall_s`` (stopped, starved, deadlocked) is a fault this process
acts on. ``kill_now`` stops the loop process for good (nothing it queued is carried out) and
``vent_from_web`` vents the board through this process's own handle, as the loop process
would have.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time
from typing import Any

from app.loop.heartbeat import Heartbeat
from app.loop.twin_watch import proc_state

__all__ = ["stalled", "kill_now", "vent_from_web"]

log = logging.getLogger("softarm.loop")

_HOW = {b"T": "it is stopped (SIGSTOP or a debugger)",
        b"t": "it is stopped by a debugger",
        b"D": "it waits in the kernel (uninterruptible)",
        b"R": "it is running or waiting for a CPU (starved or busy)",
        b"S": "it is asleep (deadlocked or waiting)"}


def _thread_state(pid: int, tid: int) -> bytes | None:
    """The state letter of thread ``tid`` of process ``pid`` (/proc/PID/task/TID/stat)."""
    try:
        with open(f"/proc/{pid}/task/{tid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def stalled(hb: Heartbeat, proc: Any, ready_at: float, stall_s: float,
            loop_tid: int = 0) -> str | None:
    """Why the loop process counts as stalled now, or None. A wait of this process for a CPU
    delays the judgement but never makes a live loop look stalled (the stamp is read fresh).
    ``loop_tid``: the loop thread, whose own state the words give (the process's main thread
    only waits on the pipe); a stall of a live thread also has every thread's stack printed
    by the loop process (SIGUSR1, app/loop/child.py) before it is killed."""
    try:
        t, k = hb.read()
    except (ValueError, OSError):
        return None  # closed by a restart meanwhile: the next look reads the new one
    # Before its first period the loop has a second's grace from its Ready. A loop thread
    # that ended (k = -1) ends its process, whose death says why; it gets 2 s for that.
    ref = t if k > 0 else ready_at + 1.0 if k == 0 else t + 2.0
    age = time.monotonic() - ref
    if age <= stall_s or proc.poll() is not None:
        return None
    state = proc_state(proc.pid)
    thread = _thread_state(proc.pid, loop_tid) if loop_tid and state not in (b"T", b"t") \
        else None
    how = _HOW.get(thread or state or b"", "its state is unknown")
    if thread is not None:
        how = f"its loop thread: {how}"
        _ask_for_stacks(proc.pid)
    return f"the control loop process (pid {proc.pid}) published no period for {age:.2f} s ({how})"


def _ask_for_stacks(pid: int) -> None:
    """The loop process prints its threads' stacks (faulthandler on SIGUSR1) to its stderr,
    the server's log; a short wait lets it, before the kill."""
    try:
        os.kill(pid, signal.SIGUSR1)
        time.sleep(0.05)
    except OSError:
        pass


def kill_now(proc: Any) -> None:
    """SIGKILL (a stopped process too) and reap it: its board's port is free after."""
    try:
        proc.kill()
        proc.wait(2.0)
    except (OSError, subprocess.TimeoutExpired):
        log.error("the control loop process (pid %d) did not exit on SIGKILL", proc.pid)


def vent_from_web(boot: Any) -> tuple[bool, str]:
    """The loop process's board (``boot``: app.loop.child.Boot), opened from here and
    vented: (vented, how or why not). A board that cannot be opened has its own watchdog,
    which vents it."""
    params = boot.rig_params
    board_params = params.board
    if boot.endpoints is not None:
        from core.rig import twin_board_params

        port = boot.endpoints.board_port
        board_params = twin_board_params(params)
    elif params.kind == "hardware":
        port = params.board.port or None
    else:
        return False, "the in-process sim's board ended with its process"
    try:
        from core.devices.serial_board import SerialBoard

        board = SerialBoard.open(port, board_params, params.max_pressures_pa)
        try:
            board.vent(timeout_s=0.1)
        finally:
            board.close()
    except Exception as exc:  # noqa: BLE001 - said in the fault's reason
        log.error("could not vent the board from the web process (%s)", exc)
        return False, f"{type(exc).__name__}: {exc}"
    log.warning("vented the board from the web process")
    return True, "vented"
