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
import threading
import time
from collections import deque
from typing import Any

from app.loop.heartbeat import Heartbeat
from app.loop.twin_watch import proc_state

__all__ = ["stalled", "vent_from_web", "WatchHolds"]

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


class WatchHolds:
    """The times the watch thread itself was held past its sleep (this process's GIL or a
    collection holding it, or the process off the CPU), for a loop that is a thread of this
    same process: whatever held the watch held the loop thread too, so that time is not the
    loop's stall. (A loop process is not held by this process's holds, and its stamp is read
    fresh after one: nothing to forgive there.)

    CI caught it (issue 38's stop): the in-process loop of tests/server/test_twin.py judged
    stalled at its server's start, with the loop thread found mid-period when the watch woke.
    """

    def __init__(self, keep: int = 512) -> None:
        self._holds: deque[tuple[float, float]] = deque(maxlen=keep)
        self._lock = threading.Lock()

    def slept(self, asleep_at: float, planned_s: float, woke_at: float,
              noise_s: float = 0.002) -> None:
        """One sleep of the watch: held from its planned wake to its real one."""
        due = asleep_at + planned_s
        if woke_at - due > noise_s:
            with self._lock:
                self._holds.append((due, woke_at))

    def held_since(self, t: float) -> float:
        """How long the watch was held after ``t`` (s)."""
        with self._lock:
            holds = list(self._holds)
        return sum(max(0.0, end - max(start, t)) for start, end in holds)


def stalled(hb: Heartbeat, link: Any, ready_at: float, stall_s: float,
            loop_tid: int = 0, holds: WatchHolds | None = None) -> str | None:
    """Why the loop counts as stalled now, or None (``link``: app/server/supervision/links.py).
    A wait of this process for a CPU delays the judgement but never makes a live loop look
    stalled (the stamp is read fresh). ``loop_tid``: the loop thread, whose own state the words
    give (the loop process's main thread only waits on the pipe); a stall of a live thread also
    has every thread's stack printed (``link.dump_stacks``) before it is acted for.
    ``holds``: for a loop thread of this process, the watch's own holds since the stamp are
    not the loop's (``WatchHolds``)."""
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
    held = holds.held_since(ref) if holds is not None else 0.0
    if age - held <= stall_s:
        log.info("the loop's %.2f s without a period is not a stall: this process held its "
                 "watch %.2f s of it, and so its loop thread", age, held)
        return None
    state = proc_state(link.pid)
    thread = _thread_state(link.pid, loop_tid) if loop_tid and state not in (b"T", b"t") \
        else None
    how = _HOW.get(thread or state or b"", "its state is unknown")
    if thread is not None:
        how = f"its loop thread: {how}"
        link.dump_stacks()
    held_words = f"; this process held its watch {held:.2f} s of it" if held > 0.0 else ""
    return f"{link.who} published no period for {age:.2f} s ({how}{held_words})"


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
