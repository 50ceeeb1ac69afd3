"""Safety across the web/loop boundary (issue 33), timed on a live `softarm serve` (sim rig,
its twin, the loop process, truth state):

- ``estop``: the e-stop's round trip while the loop confirms it (POST /api/estop, resume,
  again), and who vented (``vented_by``);
- ``stall``: SIGSTOP of the loop process mid-trial -> how long until /api/state says
  ``fault`` (the web process's stall rule, 0.2 s by default) and the trial is ``aborted``;
  then the e-stop with the loop process stopped; resume starts a new one;
- ``unconfirmed``: the stall rule set to 10 s, SIGSTOP, then the e-stop: the web process waits
  ``estop_confirm_s`` (0.1 s) for the loop's confirmation, then vents itself.

    python bench/bench_loop_safety.py --rounds 10

Prints p50 / p95 / max per figure. Record them in bench/README.md with the machine's load
(``uptime``) and what else ran; nothing here is asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

TOKEN = "bench-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.005)
    raise SystemExit(f"timed out waiting for {what}")


def serve(tmp: Path, **env_extra: str) -> tuple[subprocess.Popen, httpx.Client]:
    port = free_port()
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, **env_extra)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--db", str(tmp / "lab.db"), "--port",
         str(port), "--no-viser", "--state", "truth"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    http = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH, timeout=30.0)

    def up():
        try:
            return http.get("/api/health").status_code == 200
        except httpx.HTTPError:
            return False
    wait(up, 180.0, "the server's health answer")
    wait(lambda: http.get("/api/state").status_code == 200, 60.0, "the first snapshot")
    return proc, http


def loop_pid(http: httpx.Client, server_pid: int) -> int:
    """The loop process: the server's child running app.loop.child."""
    out = subprocess.run(["pgrep", "-f", "app.loop.child"], capture_output=True, text=True)
    for pid in map(int, out.stdout.split()):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == server_pid:
            return pid
    raise SystemExit("no loop process found")


@contextlib.contextmanager
def stopped(pid: int):
    """The loop process stopped (SIGSTOP) inside the block, continued after unless the web
    process has killed it meanwhile."""
    os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


def start_trial(http: httpx.Client) -> int:
    r = http.post("/api/trials", json={"name": "bench", "timeout_s": 60.0,
                                       "target": {"from_pressure_kpa": [15.0, 0.0]},
                                       "controller": {"gain_lower_bound": 3e4,
                                                      "stop_error": 1e-3}})
    if r.status_code != 201:
        raise SystemExit(f"start refused: {r.status_code} {r.text}")
    return r.json()["id"]


def resume(http: httpx.Client) -> None:
    state = http.get("/api/state").json()["state"]
    if state in ("fault", "estop"):
        r = http.post("/api/resume", json={"clear": state})
        if r.status_code != 200:
            raise SystemExit(f"resume refused: {r.status_code} {r.text}")
    wait(lambda: http.get("/api/state").json()["state"] == "idle", 60.0, "idle")


def ms(values: list[float]) -> str:
    if not values:
        return "-"
    q = statistics.quantiles(values, n=20) if len(values) > 1 else values * 19
    return (f"p50 {1e3 * statistics.median(values):.0f} ms, p95 {1e3 * q[18]:.0f} ms, "
            f"max {1e3 * max(values):.0f} ms (n={len(values)})")


def bench_estop(http, rounds: int) -> None:
    rtt, by = [], {}
    for _ in range(rounds):
        start_trial(http)
        time.sleep(0.5)
        t0 = time.perf_counter()
        r = http.post("/api/estop")
        rtt.append(time.perf_counter() - t0)
        who = r.json().get("vented_by") if r.status_code == 200 else f"HTTP {r.status_code}"
        by[who] = by.get(who, 0) + 1
        resume(http)
    print(f"estop (loop alive): {ms(rtt)}; vented_by {by}")


def bench_stall(http, server_pid: int, rounds: int) -> None:
    seen, aborted, estop = [], [], []
    for _ in range(rounds):
        tid = start_trial(http)
        time.sleep(0.5)
        pid = loop_pid(http, server_pid)
        t0 = time.perf_counter()
        with stopped(pid):
            wait(lambda: http.get("/api/state").json()["state"] == "fault", 30.0, "fault")
            seen.append(time.perf_counter() - t0)
            wait(lambda t=tid: http.get(f"/api/trials/{t}").json()["status"] == "aborted", 30.0,
                 "aborted")
            aborted.append(time.perf_counter() - t0)
            t1 = time.perf_counter()
            r = http.post("/api/estop")
            estop.append(time.perf_counter() - t1)
            assert r.status_code == 200 and r.json()["vented_by"] == "web", r.text
        resume(http)
    print(f"stall -> state fault: {ms(seen)}")
    print(f"stall -> trial aborted (record): {ms(aborted)}")
    print(f"estop with the loop process stopped (after the stall rule): {ms(estop)}")


def bench_unconfirmed(http, server_pid: int, rounds: int) -> None:
    rtt = []
    for _ in range(rounds):
        start_trial(http)
        time.sleep(0.5)
        pid = loop_pid(http, server_pid)
        with stopped(pid):
            t0 = time.perf_counter()
            r = http.post("/api/estop")
            rtt.append(time.perf_counter() - t0)
            assert r.status_code == 200 and r.json()["vented_by"] == "web", r.text
        resume(http)
    print(f"estop, loop process stopped, stall rule 10 s (confirm 0.1 s, then the web "
          f"process vents): {ms(rtt)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    print(f"load: {os.getloadavg()}")
    tmp = Path(tempfile.mkdtemp(prefix="softarm-safety-"))
    proc, http = serve(tmp)
    try:
        bench_estop(http, args.rounds)
        bench_stall(http, proc.pid, args.rounds)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    proc, http = serve(tmp, SOFTARM_LOOP_STALL_S="10")
    try:
        bench_unconfirmed(http, proc.pid, args.rounds)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    print(f"load: {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
