"""The e-stop's latency while clients post huge bodies (issue 23, item 1): four clients post
a 25 MB JSON body to /api/pressure in a loop (without a token, or with one: ``--flood``), and
the e-stop is pressed ``--presses`` times meanwhile (no token, as an operator's panic button
would). Reports the e-stop's round trip (p50, p95, max) and the loop's missed periods.

``--flood ws`` (issue 35, item 1): the clients are telemetry websockets sending 16 MiB text
frames in a loop instead (``websockets.connect(url, max_size=None)``, then
``send("x" * (16 * 2**20 - 64))``, connecting again when closed), without the token (reads
need none on loopback); the server's RSS before and after is reported too.

    python bench/bench_estop_flood.py                       # this tree's server
    python bench/bench_estop_flood.py --tree /tmp/base      # another tree's (e.g. git archive)
    python bench/bench_estop_flood.py --flood ws --clients 1

The server is ``softarm serve`` in a subprocess (sim rig with its twin, truth state). Record
figures in the issue's note / bench/README.md with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

TOKEN = "flood-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def flood(port: int, body: bytes, token: str | None, stop, results) -> None:
    """One flooding client (its own process: threads here would share the GIL with the
    e-stop's own client and time the bench, not the server)."""
    counts: dict = {}
    try:
        _flood(port, body, token, stop, counts)
    finally:
        results.put(counts)


def ws_flood(port: int, mib: float, stop, results) -> None:
    """One websocket client sending ``mib`` MiB text frames until ``stop`` (its own process),
    connecting again whenever the server closes it; puts {outcome: count} on ``results``."""
    import asyncio

    import websockets

    counts: dict = {}
    frame = "x" * (int(mib * 2**20) - 64)
    url = f"ws://127.0.0.1:{port}/ws/telemetry"

    async def go() -> None:
        while not stop.is_set():
            try:
                async with websockets.connect(url, max_size=None, open_timeout=30) as ws:
                    while not stop.is_set():
                        await ws.send(frame)
                        counts["sent"] = counts.get("sent", 0) + 1
            except websockets.ConnectionClosed as exc:
                code = f"closed {exc.rcvd.code}" if exc.rcvd is not None else "closed"
                counts[code] = counts.get(code, 0) + 1
            except (OSError, websockets.WebSocketException, TimeoutError) as exc:
                counts[type(exc).__name__] = counts.get(type(exc).__name__, 0) + 1
                await asyncio.sleep(0.05)

    try:
        asyncio.run(go())
    finally:
        results.put(counts)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _flood(port: int, body: bytes, token: str | None, stop, counts: dict) -> None:
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    head = (f"POST /api/pressure HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n{auth}"
            f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
            "Connection: close\r\n\r\n").encode()
    while not stop.is_set():
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=30) as s:
                s.sendall(head)
                try:
                    s.sendall(body)
                except OSError:
                    pass  # refused on its head and closed while the body was still going
                reply = s.recv(64)
            code = reply.split(b" ", 2)[1].decode() if reply.count(b" ") >= 2 else "closed"
        except OSError as exc:
            code = type(exc).__name__
        counts[code] = counts.get(code, 0) + 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1],
                    help="the source tree whose server runs (python -m app.cli from there)")
    ap.add_argument("--mb", type=float, default=25.0, help="body size, MB")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--presses", type=int, default=30)
    ap.add_argument("--flood", choices=("anon", "token", "ws"), default="anon",
                    help="post without a token (401 expected) or with it (413 expected), "
                    "or ws: 16 MiB websocket text frames")
    ap.add_argument("--ws-mib", type=float, default=16.0, help="--flood ws: frame size, MiB")
    ap.add_argument("--start-timeout", type=float, default=180.0,
                    help="s to wait for the server's health answer")
    args = ap.parse_args()

    n = int(args.mb * 1e6 / 5)  # "1.0, " is 5 bytes
    body = json.dumps({"pressure_kpa": [1.0] * n}).encode()
    tmp = Path(tempfile.mkdtemp(prefix="softarm-flood-"))
    port = free_port()
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--db", str(tmp / "flood.db"), "--port",
         str(port), "--no-viser", "--state", "truth"],
        cwd=args.tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = multiprocessing.Event()
    results: multiprocessing.Queue = multiprocessing.Queue()
    counts: dict = {}
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60) as c:
            deadline = time.monotonic() + args.start_timeout
            while True:
                if proc.poll() is not None:
                    raise SystemExit(f"the server exited ({proc.returncode}) before it answered")
                try:
                    if c.get("/api/health").json()["status"] == "ok":
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise SystemExit(f"no health answer within {args.start_timeout:g} s "
                                     "(--start-timeout)")
                time.sleep(0.1)
            time.sleep(2.0)
            s0 = c.get("/api/state").json()
            rss0 = rss_mb(proc.pid)
            if args.flood == "ws":
                threads = [multiprocessing.Process(target=ws_flood, daemon=True,
                                                   args=(port, args.ws_mib, stop, results))
                           for _ in range(args.clients)]
            else:
                threads = [multiprocessing.Process(
                    target=flood, daemon=True,
                    args=(port, body, TOKEN if args.flood == "token" else None, stop, results))
                    for _ in range(args.clients)]
            for t in threads:
                t.start()
            time.sleep(2.0)  # the flood under way
            latencies = []
            for _ in range(args.presses):
                t0 = time.perf_counter()
                r = c.post("/api/estop")
                latencies.append(time.perf_counter() - t0)
                assert r.status_code == 200, r.text
                c.post("/api/resume", headers=AUTH)
                time.sleep(0.2)
            rss_peak = rss_mb(proc.pid)
            stop.set()
            for _ in threads:
                for code, n in results.get(timeout=120).items():
                    counts[code] = counts.get(code, 0) + n
            for t in threads:
                t.join(60)
            s1 = c.get("/api/state").json()
            rss1 = rss_mb(proc.pid)
    finally:
        stop.set()
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(15)
    ms = sorted(1e3 * v for v in latencies)
    missed = s1["loop"]["missed"] - s0["loop"]["missed"]
    periods = round((s1["t"] - s0["t"]) * s1["loop"]["rate_hz"])
    size = (f"{args.ws_mib:g} MiB websocket frames" if args.flood == "ws"
            else f"{len(body) / 1e6:.1f} MB ({args.flood})")
    print(f"tree {args.tree}: {args.clients} clients x {size}, {args.presses} e-stops; "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"e-stop ms: p50 {statistics.median(ms):.1f}  p95 {ms[int(0.95 * (len(ms) - 1))]:.1f}"
          f"  max {ms[-1]:.1f}")
    print(f"loop: {missed} missed of {periods + missed} periods "
          f"({100 * missed / max(periods + missed, 1):.1f} %); flood answers {counts}")
    print(f"server RSS MB: before {rss0:.0f}, after the presses {rss_peak:.0f}, "
          f"after the flood {rss1:.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
