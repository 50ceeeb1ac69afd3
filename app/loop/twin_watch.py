"""The twin's health judged by its pid (Linux /proc): its process state and its threads'
waits for a CPU. It runs in the loop process (``TwinWatch``: the loop that must vent on the
twin's death runs there) and is shared with the web process's ``TwinSupervisor``, which starts
and restarts the twin (app/server/supervision/twin_supervisor.py)."""

from __future__ import annotations

import os
import threading
import time
from collections import deque

__all__ = ["proc_state", "TwinWatch", "WaitHistory", "run_delays", "proc_stopped", "stopped_reason"]


def proc_state(pid: int) -> bytes | None:
    """Process ``pid``'s state letter in Linux's /proc (R, S, T, Z, ...); None when gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def proc_stopped(pid: int) -> bool:
    """Whether process ``pid`` is stopped by a signal or traced (Linux /proc state T or t)."""
    return proc_state(pid) in (b"T", b"t")


def stopped_reason(pid: int) -> str:
    return (f"the digital twin stopped responding: its process (pid {pid}) is stopped "
            "(SIGSTOP or a debugger). Continue it "
            f"(kill -CONT {pid}) or restart the server, then press Resume")


def run_delays(pid: int) -> dict[int, float] | None:
    """Each thread of process ``pid`` -> its time spent runnable but waiting for a CPU (s),
    from Linux's /proc/<pid>/task/<tid>/schedstat (its second field, ns); None where that is
    not readable (another OS, a kernel without schedstats, the process gone)."""
    out: dict[int, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat", "rb") as f:
                out[int(tid)] = int(f.read().split()[1]) * 1e-9
        except (OSError, IndexError, ValueError):
            continue  # a thread that just ended
    return out or None


class WaitHistory:
    """Samples of a process's threads' run-queue waits over the host's clock, to tell how long
    it has waited for a CPU since a given moment (the twin's heartbeat judged in its terms)."""

    def __init__(self, keep: int = 100) -> None:
        self._samples: deque[tuple[float, dict[int, float]]] = deque(maxlen=keep)
        self._lock = threading.Lock()

    def add(self, t: float, waits: dict[int, float] | None) -> None:
        if waits:
            with self._lock:
                self._samples.append((t, waits))

    def waited_since(self, t: float, now_waits: dict[int, float] | None) -> float | None:
        """The most any thread waited between the newest sample at or before ``t`` (the oldest
        if none is that old: less is forgiven, never more) and ``now_waits``; None without
        samples or a reading."""
        if not now_waits:
            return None
        with self._lock:
            samples = list(self._samples)
        if not samples:
            return None
        ref = samples[0][1]
        for ts, waits in samples:
            if ts > t:
                break
            ref = waits
        return max([w - ref[tid] for tid, w in now_waits.items() if tid in ref] + [0.0])


def _gone(pid: int) -> bool:
    """Whether process ``pid`` has exited (no /proc entry, or a zombie not yet reaped)."""
    return proc_state(pid) in (None, b"Z", b"X")


class TwinWatch:
    """The twin's health judged by its pid alone, for a process that did not start it (the
    loop process, app/loop/child.py: its parent, the web process, supervises the twin;
    the loop that must vent on its death runs here). The same rules as ``TwinSupervisor``'s
    ``fault``/``explain``/``waited_since``: stopped is said at once, an exit once the process
    is gone or a zombie, and the heartbeat's rule gets the twin's waits for a CPU."""

    def __init__(self, pid: int, wait_sample_s: float = 0.2) -> None:
        self.pid = int(pid)
        self.wait_sample_s = wait_sample_s
        self._waits = WaitHistory()
        self._closed = threading.Event()
        threading.Thread(target=self._sample_waits, name="twin-waits", daemon=True).start()

    def fault(self) -> str | None:
        if _gone(self.pid):
            return (f"digital twin died (pid {self.pid}), and its board and plant with it; "
                    "press Resume to restart it")
        if proc_stopped(self.pid):
            return stopped_reason(self.pid)
        return None

    def explain(self, wait_s: float = 0.1) -> str | None:
        """The twin's exit as the cause of a device fault: an exiting twin closes its pty and
        stops its frames a moment before it is gone, so wait briefly for it (on the loop
        thread: well inside the web process's 0.2 s stall rule)."""
        deadline = time.monotonic() + wait_s
        while not _gone(self.pid):
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.01)
        return self.fault()

    def waited_since(self, t: float) -> float | None:
        return self._waits.waited_since(t, None if _gone(self.pid) else run_delays(self.pid))

    def _sample_waits(self) -> None:
        while not self._closed.is_set() and not _gone(self.pid):
            self._waits.add(time.monotonic(), run_delays(self.pid))
            self._closed.wait(self.wait_sample_s)

    def close(self) -> None:
        self._closed.set()


