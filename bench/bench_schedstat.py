"""How well the step's CPU part is measured: a thread that only computes for 2 ms, 300 times,
read by Linux's schedstat (on-CPU time) and by the thread's CPU clock (time.thread_time), as an
ordinary thread and in SCHED_FIFO (needs CAP_SYS_NICE). Issue 22, round 3 (bench/README.md):
schedstat lags for a running real-time thread, so its missing time read as "blocked".

    .venv/bin/python bench/bench_schedstat.py
"""

from __future__ import annotations

import threading
import time

import numpy as np

from app.loop.timing import _sched_s
from core.host import set_realtime


def _schedstat() -> tuple[float, float]:
    with open("/proc/thread-self/schedstat", "rb") as f:
        on_cpu, wait = f.read().split()[:2]
    return int(on_cpu) * 1e-9, int(wait) * 1e-9


def work(rt: bool, out: list) -> None:
    if rt:
        why = set_realtime(50)
        if why is not None:
            raise SystemExit(why)
    a = np.random.default_rng(0).random((200, 200))
    for _ in range(300):
        s0, c0, w0 = _schedstat(), time.thread_time(), time.perf_counter()
        timer0 = _sched_s()
        while time.perf_counter() < w0 + 0.002:
            a @ a
        s1, c1, w1 = _schedstat(), time.thread_time(), time.perf_counter()
        timer1 = _sched_s()
        out.append((w1 - w0, s1[0] - s0[0], c1 - c0, s1[1] - s0[1], timer1[0] - timer0[0]))
        time.sleep(0.03)


def main() -> None:
    for rt in (False, True):
        out: list = []
        t = threading.Thread(target=work, args=(rt, out))
        t.start()
        t.join()
        x = np.array(out) * 1e3
        print(f"{'SCHED_FIFO' if rt else 'ordinary'}: wall p50 {np.median(x[:, 0]):.2f} ms | "
              f"schedstat on-CPU p50 {np.median(x[:, 1]):.2f} p1 {np.percentile(x[:, 1], 1):.2f}"
              f" | thread_time p50 {np.median(x[:, 2]):.2f} p1 {np.percentile(x[:, 2], 1):.2f}"
              f" | the loop timer's p50 {np.median(x[:, 4]):.2f} | run-queue wait p99 "
              f"{np.percentile(x[:, 3], 99):.2f}")


if __name__ == "__main__":
    main()
