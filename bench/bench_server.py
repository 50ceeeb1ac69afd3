"""Server loop under load: the compute per period (newest frame in hand -> pressures written)
p50/p99, each part's p50/p99 and missed periods, idle vs the dashboard open in Chromium + 20
websocket clients (two of them never reading) + 50 REST requests/s; and the twin's real-time
factor (bench/README.md, "Server loop").

The server runs as its own process (``softarm serve``, the sim rig, the real vision path, a
temporary database, viser on a free port); on the sim rig it starts the digital twin as its
child (``softarm twin``), whose side channel this bench reads for the real-time factor. The
load comes from this process (and a headless Chromium, ``--no-browser`` to leave it out). Each
phase runs a trial that cannot converge (stop_error 1e-3), so every period is a full
closed-loop step, and lasts ``--seconds`` (the server's statistics cover its last 600 periods =
20 s at 30 Hz, so a phase of >= 20 s reports that phase alone; missed periods are counted over
the phase).

    .venv/bin/python bench/bench_server.py            # --seconds 60 --clients 20 --rest 50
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


def start_server(tmp: str, port: int, state: str, in_process: bool) -> subprocess.Popen:
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN)
    if in_process:
        env["SOFTARM_TWIN"] = "false"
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


class Twin:
    """The server's child twin: its side channel (real-time factor, plant time) and CPU time."""

    def __init__(self, server_pid: int) -> None:
        from core.devices.shm_camera import ShmTruthReader

        self.pid = None
        deadline = time.monotonic() + 10
        while self.pid is None and time.monotonic() < deadline:
            for task in os.listdir(f"/proc/{server_pid}/task"):
                with open(f"/proc/{server_pid}/task/{task}/children") as f:
                    kids = [int(k) for k in f.read().split()]
                for k in kids:
                    with open(f"/proc/{k}/cmdline", "rb") as f:
                        if b"twin" in f.read():
                            self.pid = k
            time.sleep(0.2)
        if self.pid is None:
            raise SystemExit("no twin process under the server")
        self.truth = ShmTruthReader(f"softarm-{self.pid}-truth")

    def sample(self) -> tuple[float, float, float, float]:
        """(wall s, plant s, last-second real-time factor, twin CPU s)."""
        _theta, plant_t, rtf, _commands, _stamp = self.truth.read()
        with open(f"/proc/{self.pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        cpu = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        return time.monotonic(), plant_t, rtf, cpu


def browser_dashboard(port: int):
    """Chromium on the dashboard (the page the operator has open); None when unavailable."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return None
    exe = next((p for p in ("/usr/bin/chromium", "/usr/bin/chromium-browser")
                if os.path.exists(p)), None)
    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    page.goto(f"http://127.0.0.1:{port}/?token={TOKEN}")
    page.wait_for_function("window.softarm && window.softarm.connection === 'connected'",
                           timeout=30000)

    def close() -> None:
        browser.close()
        pw.stop()
    return close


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


def phase(http: httpx.Client, name: str, seconds: float, twin: Twin | None) -> dict:
    before = http.get("/api/state").json()["loop"]
    t_before = twin.sample() if twin is not None else None
    r = http.post("/api/trials", json={"name": f"bench {name}", "timeout_s": seconds + 30,
                                       "target": {"from_pressure_kpa": [15, 0]},
                                       "controller": {"stop_error": 1e-3}})
    r.raise_for_status()
    tid = r.json()["id"]
    rtfs = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        time.sleep(1.0)
        if twin is not None:
            rtfs.append(twin.sample()[2])
    state = http.get("/api/state").json()
    loop = state["loop"]
    t_after = twin.sample() if twin is not None else None
    http.post(f"/api/trials/{tid}/stop").raise_for_status()
    http.post("/api/pressure", json={"pressure_kpa": [0, 0]})
    row = {"phase": name, "p50_ms": loop["step_p50_ms"], "p99_ms": loop["step_p99_ms"],
           "missed": loop["missed"] - before["missed"], "parts": loop.get("parts"),
           "state": state["state"], "fault": state.get("fault")}
    if t_before is not None and t_after is not None:
        wall = t_after[0] - t_before[0]
        row["twin"] = {"real_time_factor": round((t_after[1] - t_before[1]) / wall, 4),
                       "rtf_min_1s": round(min(rtfs), 3) if rtfs else None,
                       "cpu_share": round((t_after[3] - t_before[3]) / wall, 3)}
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--silent", type=int, default=2)
    ap.add_argument("--rest", type=float, default=50.0, help="REST requests per second")
    ap.add_argument("--state", choices=("vision", "truth"), default="vision")
    ap.add_argument("--in-process", action="store_true",
                    help="the old in-process lock-step sim instead of the twin process")
    ap.add_argument("--no-browser", action="store_true", help="no Chromium in the load")
    args = ap.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        proc = start_server(tmp, port, args.state, args.in_process)
        twin = None if args.in_process else Twin(proc.pid)
        close_browser = None
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH,
                              timeout=10) as http:
                time.sleep(2.0)
                idle = phase(http, "idle", args.seconds, twin)
                if not args.no_browser:
                    close_browser = browser_dashboard(port)
                load = Load(port, args.clients, args.silent, args.rest)
                load.start()
                t0 = time.monotonic()
                loaded = phase(http, "loaded", args.seconds, twin)
                elapsed = time.monotonic() - t0
                load.finish()
                health = http.get("/api/health").json()
        finally:
            if close_browser is not None:
                close_browser()
            proc.terminate()
            proc.wait(15)
    print(json.dumps({"idle": idle, "loaded": loaded, "browser": close_browser is not None,
                      "ws_messages_received": load.received,
                      "rest_requests": load.requests, "rest_errors": load.errors,
                      "rest_rate_per_s": round(load.requests / elapsed, 1),
                      "state_after": health["state"]}, indent=2))
    print("\n| phase | step p50 | step p99 | missed periods | twin RTF |\n|---|---|---|---|---|")
    for row in (idle, loaded):
        rtf = row.get("twin", {}).get("real_time_factor", "-")
        print(f"| {row['phase']} | {row['p50_ms']:.2f} ms | {row['p99_ms']:.2f} ms | "
              f"{row['missed']} | {rtf} |")
    print("\n| part | idle p50 | idle p99 | loaded p50 | loaded p99 |\n|---|---|---|---|---|")
    for part in (idle.get("parts") or {}):
        a, b = idle["parts"][part], loaded["parts"][part]
        print(f"| {part} | {a['p50_ms']:.2f} | {a['p99_ms']:.2f} | {b['p50_ms']:.2f} | "
              f"{b['p99_ms']:.2f} |")
    print(f"\np99 loaded / idle = {loaded['p99_ms'] / max(idle['p99_ms'], 1e-9):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
