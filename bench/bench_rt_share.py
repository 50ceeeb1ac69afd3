"""How much CPU ordinary work gets beside real-time processes that spin (issue 36), with and
without core/host.py's bound on each process's real-time share.

Starts SPINNERS processes that each put themselves in SCHED_FIFO 10 (core.host's
set_process_realtime, as the twin and the loop process do) and spin for SECONDS, then measures,
in this (ordinary) process, how far a thread that asks for 10 ms sleeps gets: the wake-ups it
managed and the worst lateness of one. Run as root (SCHED_FIFO needs CAP_SYS_NICE):

    .venv/bin/python bench/bench_rt_share.py [--spinners 2] [--seconds 6] [--share 0.5|64]

--share 64 is no bound (64 CPUs). Results: bench/README.md, issue 36.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPIN = ("import sys, time; from core import host; why = host.set_process_realtime(10);"
        " print(why or 'fifo', flush=True); end = time.monotonic() + float(sys.argv[1])\n"
        "while time.monotonic() < end: pass\n"
        "g = host.rt_guard(); print('demotions', g.demotions if g else None, flush=True)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spinners", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--share", default="0.5")
    a = ap.parse_args()
    env = {**os.environ, "SOFTARM_RT_SHARE": a.share}
    procs = [subprocess.Popen([sys.executable, "-c", SPIN, str(a.seconds)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, text=True) for _ in range(a.spinners)]
    for p in procs:
        assert p.stdout.readline().strip() == "fifo", "SCHED_FIFO refused: run as root"
    wakeups, worst = 0, 0.0
    end = time.monotonic() + a.seconds - 0.5
    while time.monotonic() < end:
        t = time.monotonic()
        time.sleep(0.01)
        late = time.monotonic() - t - 0.01
        worst = max(worst, late)
        wakeups += 1
    demotions = [p.communicate()[0].split()[-1] for p in procs]
    ideal = (a.seconds - 0.5) / 0.01
    print(f"spinners {a.spinners} share {a.share}: {wakeups} of ~{ideal:.0f} 10-ms sleeps "
          f"({100 * wakeups / ideal:.0f} %), worst lateness {1e3 * worst:.0f} ms, "
          f"demotions per spinner {demotions}; load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
