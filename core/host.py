"""The host's scheduler, for the threads that stand in for hardware or drive it (Linux).

A lab PC also runs a browser, a dashboard and other people's jobs. Under the default
scheduler (CFS) the control loop waits for a CPU behind them: on the 2-core dev box, with
Chromium rendering the 3D view in software, that wait was 34 ms p99 of a 33 ms period
(bench/README.md, issue 22). A thread in the real-time class SCHED_FIFO runs as soon as it is
runnable, ahead of every ordinary task; the kernel still keeps 5 % of each second for those
(``/proc/sys/kernel/sched_rt_runtime_us``), so a runaway real-time thread cannot lock the box.

Threads a thread starts inherit its policy, so a process that asks before it starts its
threads has them all at that priority.

A real-time thread still shares its process's GIL and garbage collector: a full collection of
the web process's heap ran 160-335 ms holding the GIL, 5-10 missed periods each
(bench/README.md, issue 22 round 4). ``freeze_startup_heap`` takes the objects made while
starting (imports, the app, the rig) out of every later collection.

A bounded real-time share (issue 36): the kernel's 95 % is per box, not per process, so a few
real-time processes (a loop, a twin, another server's) could take nearly all of both CPUs of a
2-core box and leave the web process, its e-stop route and the browser 5 %: the dashboard's
E-STOP click timed out after 120 s. Each process that asks for SCHED_FIFO here gets a guard
thread (itself SCHED_FIFO 99, asleep but for a /proc read every 0.1 s) that sums the CPU its
real-time threads used over the last second; past ``rt_share`` of one CPU
(``SOFTARM_RT_SHARE``, default 0.5) they go back to the ordinary scheduler for a second, with
a log line, and then real-time again. A control loop uses a few ms of each 33 ms period and
never meets the bound; a thread that spins (a stuck driver, a twin rendering flat out on a
loaded box) does.
"""

from __future__ import annotations

import gc
import logging
import os
import threading
import time

__all__ = ["set_realtime", "set_process_realtime", "scheduling_of", "freeze_startup_heap",
           "rt_guard", "RT_SHARE_DEFAULT"]

log = logging.getLogger("softarm.host")

RT_SHARE_DEFAULT = 0.5  # of one CPU, per process, over RT_WINDOW_S
RT_WINDOW_S = 1.0
RT_TICK_S = 0.1


def set_realtime(priority: int, tid: int = 0) -> str | None:
    """Put thread ``tid`` (0: the calling thread) in SCHED_FIFO at ``priority`` (1..99).
    Returns None on success, else why not (no such call on this OS, or refused: it needs
    CAP_SYS_NICE or an rtprio limit), for the caller to log; never raises for those."""
    if not 1 <= priority <= 99:
        raise ValueError(f"a real-time priority is 1..99, got {priority}")
    if not hasattr(os, "sched_setscheduler"):
        return "this OS has no SCHED_FIFO (os.sched_setscheduler)"
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return f"SCHED_FIFO {priority} refused ({exc}); grant CAP_SYS_NICE or an rtprio limit"
    _guard().watch(tid or threading.get_native_id(), priority)
    return None


def set_process_realtime(priority: int) -> str | None:
    """Every thread of this process in SCHED_FIFO at ``priority``: the caller's (the threads it
    starts inherit it) and those already running (numpy's and OpenCV's pools, started at
    import). Returns None on success, else why not (see ``set_realtime``)."""
    why = set_realtime(priority)
    if why is not None:
        return why
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return None  # no /proc: the caller's own threads are set, as promised above
    guard = _guard()
    for tid in tids:
        if tid == guard.native_id:
            continue
        why = set_realtime(priority, tid)
        if why is not None and os.path.exists(f"/proc/self/task/{tid}"):
            return why
    guard.whole_process = priority  # threads started later inherit FIFO: watched too
    return None


def scheduling_of(tid: int = 0) -> tuple[str, int]:
    """(policy name, priority) of thread ``tid`` (0: the calling thread)."""
    if not hasattr(os, "sched_getscheduler"):
        return ("unknown", 0)
    policy = os.sched_getscheduler(tid)
    names = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}
    for extra in ("SCHED_BATCH", "SCHED_IDLE"):
        if hasattr(os, extra):
            names[getattr(os, extra)] = extra[6:].lower()
    return (names.get(policy, str(policy)), os.sched_getparam(tid).sched_priority)


def freeze_startup_heap() -> int:
    """Collect once, then move every object alive now to the collector's permanent
    generation (gc.freeze), so later collections scan only what was made since. For a process
    that has finished starting: its modules, app and rig live as long as it does, and scanning
    them again in each full collection is the pause. Returns the number of objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def _cpu_ns(tid: int) -> int:
    """Thread ``tid``'s time on a CPU so far (schedstat's first field), 0 once it ended."""
    try:
        with open(f"/proc/self/task/{tid}/schedstat", "rb") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


class RtGuard:
    """The bound on this process's real-time share (the module's docstring). One per process,
    started by the first grant; ``share`` of one CPU over ``window_s``."""

    def __init__(self, share: float, window_s: float = RT_WINDOW_S) -> None:
        self.share = share
        self.window_s = window_s
        self.watched: dict[int, int] = {}  # tid -> its real-time priority
        self.whole_process: int = 0  # set_process_realtime's priority: new threads too
        self.demotions = 0
        self.demoted = False
        self.native_id: int | None = None
        self.realtime = False  # whether the guard itself got SCHED_FIFO 99
        self._lock = threading.Lock()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name="softarm-rt-guard", daemon=True)
        self._thread.start()
        self._started.wait(2.0)

    def watch(self, tid: int, priority: int) -> None:
        with self._lock:
            self.watched[tid] = priority

    def _run(self) -> None:
        self.native_id = threading.get_native_id()
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
            self.realtime = True
        except (OSError, AttributeError):
            self.realtime = False  # it cannot preempt them; it still demotes when it runs
        self._started.set()
        history: list[tuple[float, int]] = []
        until = 0.0
        while True:
            time.sleep(RT_TICK_S)
            now = time.monotonic()
            with self._lock:
                if self.whole_process:
                    for tid in _task_ids():
                        if tid != self.native_id and tid not in self.watched:
                            self.watched[tid] = self.whole_process
                tids = dict(self.watched)
            used = sum(_cpu_ns(t) for t in tids)
            history.append((now, used))
            while len(history) > 1 and now - history[1][0] >= self.window_s:
                history.pop(0)
            if self.demoted:
                if now >= until:
                    self._promote(tids)
                continue
            t0, u0 = history[0]
            if now - t0 >= 0.5 * self.window_s and (used - u0) / 1e9 > self.share * (now - t0):
                self._demote(tids, (used - u0) / 1e9 / (now - t0))
                until = now + self.window_s
                history = [(now, used)]

    def _demote(self, tids: dict[int, int], share: float) -> None:
        self.demoted = True
        self.demotions += 1
        for tid in tids:
            with _quiet():
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        log.warning("real-time threads used %.2f of a CPU over the last second (bound %.2f, "
                    "SOFTARM_RT_SHARE): ordinary scheduling for %.1f s so the web process and "
                    "the browser get the CPU (demotion %d)", share, self.share, self.window_s,
                    self.demotions)

    def _promote(self, tids: dict[int, int]) -> None:
        self.demoted = False
        for tid, priority in tids.items():
            with _quiet():
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))


class _quiet:
    """Ignore a thread that ended (ESRCH) or a refusal: the guard must not die of one."""

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        return kind is not None and issubclass(kind, OSError)


def _task_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


_GUARD: RtGuard | None = None
_GUARD_LOCK = threading.Lock()


def _rt_share() -> float:
    raw = os.environ.get("SOFTARM_RT_SHARE", "")
    try:
        share = float(raw) if raw else RT_SHARE_DEFAULT
    except ValueError:
        share = RT_SHARE_DEFAULT
    return min(max(share, 0.05), 64.0)


def _guard() -> RtGuard:
    global _GUARD
    with _GUARD_LOCK:
        if _GUARD is None:
            _GUARD = RtGuard(_rt_share())
        return _GUARD


def rt_guard() -> RtGuard | None:
    """This process's real-time guard, None when nothing here asked for SCHED_FIFO."""
    return _GUARD


def process_scheduling(pid: int) -> str:
    """What process ``pid``'s threads were granted, in words, from /proc (for the start log):
    "SCHED_FIFO 50 (3 of 14 threads), the rest SCHED_OTHER" or "SCHED_OTHER (all 14 threads)"."""
    counts: dict[tuple[int, int], int] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return "unknown (no /proc)"
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            key = (int(fields[38]), int(fields[37]))  # policy, rt_priority (stat 41 and 40)
        except (OSError, ValueError, IndexError):
            continue
        counts[key] = counts.get(key, 0) + 1
    total = sum(counts.values())
    fifo = getattr(os, "SCHED_FIFO", 1)
    real = {prio: n for (policy, prio), n in counts.items() if policy == fifo and prio < 99}
    if not real:
        return f"SCHED_OTHER (all {total} threads)"
    parts = [f"SCHED_FIFO {prio} ({n} of {total} threads)" for prio, n in sorted(real.items())]
    return ", ".join(parts) + ", the rest SCHED_OTHER"
