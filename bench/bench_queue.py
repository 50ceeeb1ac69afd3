"""The experiment queue's aim (issue 25), measured: the paper's Fig. 6 (10/20/30 kPa x 5) and
the gain sweep (k_bar 1e4, 3e4, 1e5, 3e5, 1e6 x 5 at 20 kPa), 40 trials queued at once on the
sim rig (`softarm serve`, the twin process), run with no operator action but one: the server is
stopped (SIGTERM) after ``--restart-after`` items and started again, and one call resumes the
queue (``requeue_interrupted``). Reports trials started and converged, each trial's start
error (the rested arm against the hanging arm's static shape, rad, the paper's norm) against the
posture stopping error, and the overhead between trials: the gap from one trial's end to the
next one's start, less the rest the queue waited for.

    .venv/bin/python bench/bench_queue.py [--restart-after 20] [--trials 5]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "bench-queue-token-0123456789"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _call(base: str, method: str, path: str, body=None):
    req = urllib.request.Request(base + path, method=method,
                                 data=None if body is None else json.dumps(body).encode(),
                                 headers={"Authorization": f"Bearer {TOKEN}",
                                          "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        text = r.read()
        return json.loads(text) if text else None


def _serve(db: Path, port: int) -> subprocess.Popen:
    env = {**os.environ, "SOFTARM_TOKEN": TOKEN}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--rig",
                             str(ROOT / "rigs" / "sim.toml"), "--port", str(port),
                             "--no-viser", "--db", str(db)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            _call(base, "GET", "/api/health")
            return proc
        except OSError:
            time.sleep(0.2)
    raise RuntimeError("the server did not start")


def _items(trials: int) -> list[dict]:
    items = []
    for p in (10, 20, 30):
        for i in range(trials):
            items.append({"kind": "trial", "trial": {
                "name": f"Fig6 {p} kPa #{i + 1}", "target": {"from_pressure_kpa": [p, 0]},
                "timeout_s": 30, "tags": ["fig6"]}})
    for kb in (1e4, 3e4, 1e5, 3e5, 1e6):
        for i in range(trials):
            items.append({"kind": "trial", "trial": {
                "name": f"gain {kb:g} #{i + 1}", "target": {"from_pressure_kpa": [20, 0]},
                "timeout_s": 30, "controller": {"gain_lower_bound": kb}, "tags": ["gain"]}})
    return items


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--restart-after", type=int, default=20)
    ap.add_argument("--trials", type=int, default=5, help="trials per target or gain")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-queue-"))
    db, port = tmp / "lab.db", _port()
    base = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    proc = _serve(db, port)
    items = _items(args.trials)
    _call(base, "POST", "/api/queue/items", {"items": items, "campaign": "bench"})
    _call(base, "POST", "/api/queue/start")
    while True:
        q = _call(base, "GET", "/api/queue")
        if q["done"] >= args.restart_after or q["state"] in ("idle", "paused"):
            break
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    proc = _serve(db, port)
    q = _call(base, "GET", "/api/queue")
    state_after_restart = q["state"]
    _call(base, "POST", "/api/queue/resume", {"requeue_interrupted": True})
    while (q := _call(base, "GET", "/api/queue"))["state"] not in ("idle", "paused"):
        time.sleep(1.0)
    wall = time.monotonic() - t0
    health = _call(base, "GET", "/api/health")
    stop_error = _call(base, "GET", "/api/controller")["stop_error"]
    listed = _call(base, "GET", "/api/trials?limit=1000&tag=campaign:bench")
    trials = {t["id"]: t for t in listed}
    done = [i for i in q["items"] if i["status"] == "done"]
    converged = [i for i in done if i["outcome"] == "converged"]
    errors = [i["start_error_rad"] for i in q["items"] if i["start_error_rad"] is not None]
    ordered = sorted((trials[i["trial_id"]] for i in done), key=lambda t: t["started_at"])
    by_trial = {i["trial_id"]: i for i in done}
    overheads = []
    for a, b in zip(ordered, ordered[1:], strict=False):
        gap = (datetime.fromisoformat(b["started_at"]) -
               datetime.fromisoformat(a["ended_at"])).total_seconds()
        overheads.append(gap - (by_trial[b["id"]]["rest_s"] or 0.0))
    rests = [i["rest_s"] for i in done if i["rest_s"] is not None]
    print(json.dumps({
        "items": len(items), "queue_state_after_restart": state_after_restart,
        "final_state": q["state"], "reason": q["reason"],
        "trials_recorded": len(trials), "done": len(done), "converged": len(converged),
        "interrupted_by_restart": sum(t["status"] in ("aborted", "interrupted")
                                      and t["reason"] in ("server stopped",
                                                          "server stopped while the trial ran")
                                      for t in trials.values()),
        "start_error_rad": {"max": max(errors), "median": statistics.median(errors)},
        "stop_error": stop_error,
        "rest_s": {"median": statistics.median(rests), "max": max(rests)},
        "overhead_beyond_rest_s": {"median": statistics.median(overheads),
                                   "max": max(overheads)},
        "wall_s": round(wall, 1), "rig": health.get("rig"),
        "load_avg": os.getloadavg()}, indent=1))
    proc.send_signal(signal.SIGTERM)
    proc.wait(30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
