"""The web process's judgement of the loop process, and what it does when it acts for it
(issue 33: safety that holds across the boundary).

The loop thread stamps a heartbeat each period (app/loop/heartbeat.py). ``stalled`` reads
it fresh: no period for ``stall_s`` (stopped, starved, deadlocked) is a fault this process
acts on. ``vent_from_web`` vents the board through this process's own handle, as the loop process
would have; the link (app/server/supervision/links.py) stops the loop for good first
(nothing it queued is carried out), and app/server/supervision/guard.py decides when.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from app.loop.heartbeat import Heartbeat
from app.loop.twin_watch import proc_state

__all__ = ["stalled", "vent_from_web"]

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


def stalled(hb: Heartbeat, link: Any, ready_at: float, stall_s: float,
            loop_tid: int = 0) -> str | None:
    """Why the loop counts as stalled now, or None (``link``: app/server/supervision/links.py).
    A wait of this process for a CPU delays the judgement but never makes a live loop look
    stalled (the stamp is read fresh). ``loop_tid``: the loop thread, whose own state the words
    give (the loop process's main thread only waits on the pipe); a stall of a live thread also
    has every thread's stack printed (``link.dump_stacks``) before it is acted for."""
    try:
        t, k = hb.read()
    except (ValueError, OSError):
        return None  # closed by a restart meanwhile: the next look reads the new one
    # Before its first period the loop has a second's grace from its Ready. A loop thread
    # that ended (k = -1) ends its process, whose death says why; it gets 2 s for that.
    ref = t if k > 0 else ready_at + 1.0 if k == 0 else t + 2.0
    age = time.monotonic() - ref
    if age <= stall_s or link.poll() is not None:
        return None
    state = proc_state(link.pid)
    thread = _thread_state(link.pid, loop_tid) if loop_tid and state not in (b"T", b"t") \
        else None
    how = _HOW.get(thread or state or b"", "its state is unknown")
    if thread is not None:
        how = f"its loop thread: {how}"
        link.dump_stacks()
    return f"{link.who} published no period for {age:.2f} s ({how})"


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
