"""The bounded real-time share (core/host.py, issue 36): a process's SCHED_FIFO threads that
spin are put back on the ordinary scheduler, so they cannot starve the web process and the
browser; a periodic loop that works a little each period is left real-time. Each case runs in
a subprocess of its own (its real-time threads end with it). Skips where SCHED_FIFO is
refused (no root or CAP_SYS_NICE)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import json, sys, threading, time
from core import host
why = host.set_process_realtime(5)
if why is not None:
    print(json.dumps({"refused": why})); sys.exit(0)
guard = host.rt_guard()
mode = sys.argv[1]
end = time.monotonic() + float(sys.argv[2])
policies = []
def spin():
    policies.append(host.scheduling_of()[0])
    while time.monotonic() < end and not guard.demotions:
        pass
    policies.append(host.scheduling_of()[0])
def periodic():
    policies.append(host.scheduling_of()[0])
    while time.monotonic() < end:
        t = time.thread_time()
        while time.thread_time() - t < 0.001:
            pass
        time.sleep(0.033)
    policies.append(host.scheduling_of()[0])
t = threading.Thread(target=spin if mode == "spin" else periodic)
t.start(); t.join()
print(json.dumps({"demotions": guard.demotions, "guard_realtime": guard.realtime,
                  "policies": policies}))
"""


def _run(mode: str, seconds: float) -> dict:
    env = {**os.environ, "SOFTARM_RT_SHARE": "0.25"}
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(seconds)], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    if "refused" in result:
        pytest.skip(f"SCHED_FIFO refused here: {result['refused']}")
    return result


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO and /proc are Linux's")
def test_a_spinning_real_time_thread_is_put_back_on_the_ordinary_scheduler():
    r = _run("spin", 30.0)
    assert r["guard_realtime"], r
    # Started after the grant, it inherited FIFO; the guard demoted it (and the spin ends then).
    assert r["policies"] == ["fifo", "other"], r
    assert r["demotions"] >= 1, r


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO and /proc are Linux's")
def test_a_periodic_loop_within_its_share_stays_real_time():
    r = _run("periodic", 2.0)
    assert r["demotions"] == 0 and r["policies"] == ["fifo", "fifo"], r
