"""The live Foxglove server under a running loop (issue 39), measured: a client speaking the
Foxglove WebSocket protocol (tests/helpers/foxglove_client.py) subscribed to every channel
(/signals, /arm/scene, /camera/image, /camera/detections) for ``--seconds``, while trials run
back to back on the default path (LiveServer: the twin process, the loop process, the vision
estimate); counted: /signals received against the loop's periods in that time, gaps in k (a
message lost between the loop's snapshot and the client), the server's own drops; the loop's
step p99 and missed periods read from /api/state every 2 s (its 600-period window).

    .venv/bin/python bench/bench_foxglove_live.py [--seconds 120] [--no-foxglove]

``--no-foxglove`` runs the same trials without the server (the baseline for step p99).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.helpers.foxglove_client import FoxgloveClient  # noqa: E402
from tests.helpers.server_harness import LiveServer  # noqa: E402

TOPICS = {"/signals", "/arm/scene", "/camera/image", "/camera/detections"}


def trials_until(srv, stop: threading.Event, log: list) -> None:
    p = 8.0
    while not stop.is_set():
        try:
            trial(srv, stop, log, p)
        except Exception as exc:  # noqa: BLE001 - a bench: say it and go on
            log.append(f"error: {exc}")
            time.sleep(1.0)
        p = 16.0 if p == 8.0 else 8.0


def trial(srv, stop: threading.Event, log: list, p: float) -> None:
    r = srv.http.post("/api/trials", json={
        "name": "fox bench", "target": {"from_pressure_kpa": [p, 0]}, "timeout_s": 8.0,
        "controller": {"stop_error": 1e-6}})
    if r.status_code != 201:
        log.append(r.text)
        time.sleep(1.0)
        return
    tid = r.json()["id"]
    while not stop.is_set() and srv.trial(tid)["status"] == "running":
        time.sleep(0.2)
    log.append(srv.trial(tid)["status"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--no-foxglove", action="store_true")
    args = ap.parse_args()
    extra = {} if args.no_foxglove else {"foxglove_port": 0}
    with LiveServer(Path(tempfile.mkdtemp()), state_source="vision", **extra) as srv:
        time.sleep(2.0)  # past the start's transients
        stop = threading.Event()
        log: list = []
        fox = None
        if not args.no_foxglove:
            fox = FoxgloveClient(srv.lab.extras["foxglove"].url)
            fox.wait_channels(TOPICS)
            fox.subscribe(*sorted(TOPICS))
        worker = threading.Thread(target=trials_until, args=(srv, stop, log), daemon=True)
        counts = dict.fromkeys(TOPICS, 0)
        ks: list[int] = []
        p99s, rates = [], []
        faults: list = []
        loop0 = srv.state()["loop"]
        t0 = time.monotonic()
        worker.start()
        next_state = t0 + 2.0
        while time.monotonic() - t0 < args.seconds:
            if fox is not None:
                try:
                    m = fox.receive(1.0)
                except TimeoutError:
                    m = None
                if m is not None:
                    counts[m[0]] += 1
                    if m[0] == "/signals":
                        ks.append(json.loads(m[2])["k"])
            else:
                time.sleep(0.05)
            if time.monotonic() >= next_state:
                next_state += 2.0
                try:
                    st = srv.state()
                except Exception as exc:  # noqa: BLE001 - a loaded box: count it, go on
                    faults.append((round(time.monotonic() - t0, 1), f"state: {exc!r}"))
                    continue
                if st["state"] in ("fault", "estop"):
                    # Said, then cleared: the bench goes on (the gap it leaves is counted).
                    faults.append((round(time.monotonic() - t0, 1), (st["fault"] or {}).get(
                        "reason")))
                    srv.http.post("/api/resume")
                loop = st["loop"]
                p99s.append(loop["step_p99_ms"])
                rates.append(loop["rate_hz"])
        loop1 = srv.state()["loop"]
        wall = time.monotonic() - t0
        stop.set()
        worker.join(15.0)
        if fox is not None:
            fox.close()
        live = srv.lab.extras.get("foxglove")
    periods = loop1["periods"] - loop0["periods"]
    gaps = sum(1 for a, b in zip(ks, ks[1:], strict=False) if b != a + 1)
    lost = sum(b - a - 1 for a, b in zip(ks, ks[1:], strict=False) if b > a + 1)
    print(f"wall {wall:.0f} s, trials {len(log)} ({', '.join(sorted({str(x)[:80] for x in log}))})")
    print(f"faults (cleared by the bench) and unanswered reads: {len(faults)} {faults}")
    print(f"load average at the end: {os.getloadavg()}")
    print(f"loop: {periods} periods ({periods / wall:.2f} /s), missed "
          f"{loop1['missed'] - loop0['missed']}, step p99 (600-period windows, every 2 s): "
          f"median {sorted(p99s)[len(p99s) // 2]:.2f} ms, max {max(p99s):.2f} ms; "
          f"rate_hz min {min(rates):.2f}")
    if fox is not None:
        print(f"foxglove: /signals {counts['/signals']} received ({counts['/signals'] / wall:.2f}"
              f" /s), k gaps {gaps} ({lost} lost), server-side drops {live.dropped}, "
              f"published {live.published}; /arm/scene {counts['/arm/scene']}, /camera/image "
              f"{counts['/camera/image']}, /camera/detections {counts['/camera/detections']}")


if __name__ == "__main__":
    main()
