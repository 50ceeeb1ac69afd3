"""Server loop under load: step time p50/p99 and missed periods, idle vs 20 websocket clients
(two of them never reading) + 50 REST requests/s (bench/README.md, "Server loop").

The server runs as its own process (``softarm serve``, the sim rig, the real vision path, a
temporary database, viser on a free port); the load comes from this process. Each phase runs a
trial that cannot converge (stop_error 1e-3), so every period is a full closed-loop step, and
lasts ``--seconds`` (the server's step statistics cover its last 600 periods = 20 s at 30 Hz,
so a phase of >= 20 s reports that phase alone).

    .venv/bin/python bench/bench_server.py            # --seconds 25 --clients 20 --rest 50
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import itertools
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import websockets

TOKEN = "bench-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(tmp: str, port: int, state: str) -> subprocess.Popen:
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN)
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--db", f"{tmp}/b.db",
                             "--port", str(port), "--viser-port", "0", "--state", state],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).json()["status"] == "ok":
                return proc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("server did not start")


def silent_ws(port: int) -> socket.socket:
    """A websocket client that completes the handshake and then never reads a byte."""
    s = socket.create_connection(("127.0.0.1", port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /ws/telemetry?token={TOKEN} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
               "Upgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert b" 101 " in head.split(b"\r\n")[0], head
    return s


class Load:
    def __init__(self, port: int, clients: int, silent: int, rest_per_s: float) -> None:
        self.port, self.clients, self.silent, self.rest_per_s = port, clients, silent, rest_per_s
        self.stop = threading.Event()
        self.received = 0
        self.requests = 0
        self.errors = 0
        self._socks: list[socket.socket] = []
        self._threads: list[threading.Thread] = []

    async def _reader(self) -> None:
        async with websockets.connect(f"ws://127.0.0.1:{self.port}/ws/telemetry?token={TOKEN}",
                                      max_size=2**22) as ws:
            while not self.stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 1.0)
                    self.received += 1
                except TimeoutError:
                    pass

    def _ws_thread(self) -> None:
        async def main():
            await asyncio.gather(*(self._reader() for _ in range(self.clients - self.silent)))
        asyncio.run(main())

    def _rest_thread(self) -> None:
        base = f"http://127.0.0.1:{self.port}"
        paths = itertools.cycle(["/api/state"] * 5 + ["/api/trials?limit=20", "/api/controller",
                                 "/api/shape?p1_kpa=12&p2_kpa=0", "/api/health",
                                 "/api/camera.jpg"])
        period = 1.0 / self.rest_per_s
        with httpx.Client(base_url=base, headers=AUTH, timeout=5) as http, \
                ThreadPoolExecutor(8) as pool:
            def one(path):
                try:
                    http.get(path).raise_for_status()
                    self.requests += 1
                except httpx.HTTPError:
                    self.errors += 1
            next_t = time.monotonic()
            while not self.stop.is_set():
                pool.submit(one, next(paths))
                next_t += period
                time.sleep(max(next_t - time.monotonic(), 0.0))

    def start(self) -> None:
        self._socks = [silent_ws(self.port) for _ in range(self.silent)]
        for fn in (self._ws_thread, self._rest_thread):
            t = threading.Thread(target=fn, daemon=True)
            t.start()
            self._threads.append(t)

    def finish(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(10)
        for s in self._socks:
            s.close()


def phase(http: httpx.Client, name: str, seconds: float) -> dict:
    before = http.get("/api/state").json()["loop"]
    r = http.post("/api/trials", json={"name": f"bench {name}", "timeout_s": seconds + 30,
                                       "target": {"from_pressure_kpa": [15, 0]},
                                       "controller": {"stop_error": 1e-3}})
    r.raise_for_status()
    tid = r.json()["id"]
    time.sleep(seconds)
    loop = http.get("/api/state").json()["loop"]
    http.post(f"/api/trials/{tid}/stop").raise_for_status()
    http.post("/api/pressure", json={"pressure_kpa": [0, 0]})
    return {"phase": name, "p50_ms": loop["step_p50_ms"], "p99_ms": loop["step_p99_ms"],
            "missed": loop["missed"] - before["missed"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=25.0)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--silent", type=int, default=2)
    ap.add_argument("--rest", type=float, default=50.0, help="REST requests per second")
    ap.add_argument("--state", choices=("vision", "truth"), default="vision")
    args = ap.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        proc = start_server(tmp, port, args.state)
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH,
                              timeout=10) as http:
                time.sleep(2.0)
                idle = phase(http, "idle", args.seconds)
                load = Load(port, args.clients, args.silent, args.rest)
                load.start()
                t0 = time.monotonic()
                loaded = phase(http, "loaded", args.seconds)
                elapsed = time.monotonic() - t0
                load.finish()
                health = http.get("/api/health").json()
        finally:
            proc.terminate()
            proc.wait(15)
    print(json.dumps({"idle": idle, "loaded": loaded, "ws_messages_received": load.received,
                      "rest_requests": load.requests, "rest_errors": load.errors,
                      "rest_rate_per_s": round(load.requests / elapsed, 1),
                      "state_after": health["state"]}, indent=2))
    print("\n| phase | step p50 | step p99 | missed periods |\n|---|---|---|---|")
    for row in (idle, loaded):
        print(f"| {row['phase']} | {row['p50_ms']:.2f} ms | {row['p99_ms']:.2f} ms | "
              f"{row['missed']} |")
    print(f"\np99 loaded / idle = {loaded['p99_ms'] / max(idle['p99_ms'], 1e-9):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
