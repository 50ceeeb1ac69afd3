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
"""

from __future__ import annotations

import gc
import os

__all__ = ["set_realtime", "set_process_realtime", "scheduling_of", "freeze_startup_heap"]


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
    for tid in tids:
        why = set_realtime(priority, tid)
        if why is not None and os.path.exists(f"/proc/self/task/{tid}"):
            return why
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
