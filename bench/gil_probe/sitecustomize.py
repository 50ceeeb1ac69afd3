"""A probe for the server's long GIL holds (issue 22, round 4), loaded into every Python process
started with this folder on PYTHONPATH (Python imports ``sitecustomize`` at start):

    PYTHONPATH=bench/gil_probe .venv/bin/python bench/bench_server.py --seconds 150
    .venv/bin/python bench/gil_probe/report.py          # what it saw, per process

In every process it times each garbage collection (gc.callbacks: generation, duration, the
thread that ran it). In ``softarm serve`` it also runs a sampler thread in SCHED_FIFO 60 (when
allowed) that sleeps 1 ms at a time: an oversleep beyond 15 ms is time it waited for the GIL,
since no ordinary task can keep a real-time thread off the CPU; it then notes the stalls and the
stack of every thread (which only hints at the holder: by then it has let go), and the time of
each missed loop period. Written to $SOFTARM_GIL_PROBE_DIR (default /tmp/softarm-gil-probe)
every 10 s. A diagnostic: nothing of the product imports it.
"""

import gc
import json
import os
import sys
import threading
import time
import traceback

_DIR = os.environ.get("SOFTARM_GIL_PROBE_DIR", "/tmp/softarm-gil-probe")
_started: dict[int, float] = {}
_collections: list = []
_stalls: list = []
_missed: list = []


def _on_gc(phase, info):
    if phase == "start":
        _started[threading.get_ident()] = time.perf_counter()
        return
    t0 = _started.pop(threading.get_ident(), None)
    if t0 is not None:
        _collections.append((time.time(), info["generation"], time.perf_counter() - t0,
                             threading.current_thread().name))


def _sampler():
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    except (OSError, AttributeError):
        pass  # ordinary: its oversleeps then include waits for a CPU
    last = time.perf_counter()
    while True:
        time.sleep(0.001)
        now = time.perf_counter()
        gap, last = now - last, now
        if gap > 0.015:
            names = {t.ident: t.name for t in threading.enumerate()}
            stacks = {}
            for tid, frame in sys._current_frames().items():
                if tid != threading.get_ident():
                    stacks[names.get(tid, str(tid))] = [
                        f"{os.path.basename(s.filename)}:{s.lineno} {s.name}"
                        for s in traceback.extract_stack(frame)[-4:]]
            _stalls.append((time.time(), gap, stacks))


def _patch_missed():
    while "app.loop.timing" not in sys.modules:
        time.sleep(0.05)
    stats = sys.modules["app.loop.timing"].StepStats
    original = stats.add_missed

    def add_missed(self, n):
        _missed.append((time.time(), n))
        return original(self, n)

    stats.add_missed = add_missed
    threading.Thread(target=_sampler, daemon=True, name="gil-probe-sampler").start()


def _dump():
    os.makedirs(_DIR, exist_ok=True)
    path = os.path.join(_DIR, f"probe.{os.getpid()}.json")
    while True:
        time.sleep(10)
        try:
            with open(path + ".tmp", "w") as f:
                json.dump({"argv": sys.argv, "collections": _collections, "stalls": _stalls,
                           "missed": _missed}, f)
            os.replace(path + ".tmp", path)
        except OSError:
            pass


gc.callbacks.append(_on_gc)
threading.Thread(target=_dump, daemon=True, name="gil-probe-dump").start()
if sys.argv[1:2] == ["serve"]:
    threading.Thread(target=_patch_missed, daemon=True, name="gil-probe-patch").start()
