"""What holds a loop thread of the web process (issue 38's stop: CI's in-process loop judged
stalled). A server with its loop in this process (the twin rig, ``loop_process=False``) runs
beside one load in this process, and the loop's heartbeat gaps are measured:

- ``none``: nothing else;
- ``spin`` / ``spin2``: one or two CPU-bound Python threads;
- ``gil``: a C call that keeps the GIL about 0.7 s, once a second;
- ``heap``: full collections over 3 M tracked objects, once a second;
- ``hold``: one C call that keeps the GIL about 3 s; then the loop's state and fault say
  whether the watch called it the loop thread's stall (before WatchHolds: 3 of 3) or the
  devices' own fault followed.

    PYTHONPATH=. .venv/bin/python bench/bench_inprocess_hold.py MODE [SECONDS]
"""

from __future__ import annotations

import gc
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from tests.helpers.server_harness import LiveServer

MODES = ("none", "spin", "spin2", "gil", "heap", "hold")


def main() -> None:
    mode = sys.argv[1] if len(sys.argv) > 1 else "none"
    if mode not in MODES:
        raise SystemExit(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    dur = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
    stop = threading.Event()
    heap: list = []

    def spin() -> None:
        x = 0
        while not stop.is_set():
            x += 1

    def gilhold() -> None:
        while not stop.is_set():
            sum(range(30_000_000))
            stop.wait(1.0)

    def collect() -> None:
        heap.extend([[i] for i in range(3_000_000)])  # lists are tracked ({} are not)
        while not stop.is_set():
            t0 = time.monotonic()
            gc.collect()
            print(f"  gc.collect {time.monotonic() - t0:.2f} s", flush=True)
            stop.wait(1.0)

    t0 = time.monotonic()
    sum(range(10_000_000))
    per = time.monotonic() - t0
    with LiveServer(Path(tempfile.mkdtemp()), twin=True, loop_process=False,
                    state_source="vision", camera_silence_s=1.5) as srv:
        time.sleep(2.0)
        if mode == "hold":
            print("before:", srv.state()["state"], "stall rule", srv.lab.runner.stall_s, "s")
            t0 = time.monotonic()
            sum(range(int(10_000_000 * 3.0 / per)))
            held = time.monotonic() - t0
            time.sleep(1.0)
            st = srv.state()
            print(f"held {held:.2f} s -> state {st['state']}, fault {st.get('fault')}")
            return
        target = {"spin": spin, "spin2": spin, "gil": gilhold, "heap": collect}.get(mode)
        for _ in range(2 if mode == "spin2" else 1 if target else 0):
            threading.Thread(target=target, daemon=True).start()
        hb = srv.lab.runner.heartbeat
        last_t, last_k = hb.read()
        gaps = []
        end = time.monotonic() + dur
        while time.monotonic() < end:
            t, k = hb.read()
            if k != last_k:
                gaps.append(t - last_t)
                last_t, last_k = t, k
            time.sleep(0.002)
        stop.set()
        g = np.array(gaps)
        print(f"{mode}: {len(g)} periods in {dur:.0f} s, gap p50 {np.median(g) * 1e3:.1f} ms, "
              f"p99 {np.percentile(g, 99) * 1e3:.1f} ms, max {g.max() * 1e3:.0f} ms; state "
              f"{srv.state()['state']}")


if __name__ == "__main__":
    main()
