"""What queue add/move and GET /api/queue cost at N items (issue 35, item 6): an in-process
LiveServer (the in-process sim), N wait items queued, then one GET, one trial item added at
position 0 and moved to the end, each timed; and stack samples of the threads in the queue's
code while they run (sys._current_frames, every 5 ms), which name what they wait on.

    .venv/bin/python bench/bench_queue_edits.py 100 1000 3000
"""

from __future__ import annotations

import collections
import os
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.helpers.server_harness import LiveServer  # noqa: E402

APP_FILES = ("queue.py", "service.py", "db.py", "lab.py")


def sampler(stop: threading.Event, hits: collections.Counter) -> None:
    me = threading.get_ident()
    while not stop.is_set():
        for tid, frame in sys._current_frames().items():
            if tid == me:
                continue
            stack = traceback.extract_stack(frame)
            if not any(f.filename.endswith("services/queue.py") for f in stack):
                continue
            names = [f"{Path(f.filename).name}:{f.name}" for f in stack]
            app = [n for n in names if n.split(":")[0] in APP_FILES]
            hits[(app[-1] if app else "?", names[-1])] += 1
        time.sleep(0.005)


def timed(fn):
    t0 = time.perf_counter()
    r = fn()
    return r, 1e3 * (time.perf_counter() - t0)


def main() -> int:
    sizes = [int(a) for a in sys.argv[1:]] or [100, 1000, 3000]
    with LiveServer(Path(tempfile.mkdtemp()), twin=False) as srv:
        c = srv.http
        wait = {"kind": "wait", "seconds": 1.0}
        trial = {"kind": "trial", "trial": {"name": "q",
                                            "target": {"from_pressure_kpa": [5, 0]}}}
        total = 0
        print(f"load (1 min) {os.getloadavg()[0]:.1f}")
        for n in sizes:
            while total < n:
                k = min(1000, n - total)
                r = c.post("/api/queue/items", json={"items": [wait] * k}, timeout=600)
                assert r.status_code == 201, r.text[:300]
                total += k
            stop, hits = threading.Event(), collections.Counter()
            th = threading.Thread(target=sampler, args=(stop, hits), daemon=True)
            th.start()
            r, get_ms = timed(lambda: c.get("/api/queue", timeout=600))
            r2, add_ms = timed(lambda: c.post("/api/queue/items", timeout=600,
                                              json={"items": [trial], "position": 0}))
            total += 1
            iid = r2.json()["items"][0]["id"]
            move = f"/api/queue/items/{iid}/move"
            end = {"position": total - 1}
            _r3, move_ms = timed(lambda m=move, e=end: c.post(m, json=e, timeout=600))
            stop.set()
            th.join()
            print(f"N={total}: GET {get_ms:.0f} ms ({len(r.content) / 1e6:.1f} MB), "
                  f"add at 0 {add_ms:.0f} ms, move {move_ms:.0f} ms", flush=True)
            for (where, leaf), k in hits.most_common(6):
                print(f"   {k * 5:6d} ms sampled  {where}  <- {leaf}")
        print(f"load (1 min) {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
