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

Issue 22 added a third phase, ``--busy-seconds`` (0: none) of back-to-back trials with
``--spinners`` processes spinning on the CPU beside the server, counting the faults (none is
injected: every fault there is spurious) and each trial's end; and each phase's load average
(1 min, at its start and end: the box is shared) and the achieved loop rate.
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
# The rig's muscle count (from /api/health) and each phase's trial target (--target): set in
# main, read by the phases.
N_MUSCLES = [2]
PHASE_TARGET: list[dict] = [{"from_pressure_kpa": [15, 0]}]
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(tmp: str, port: int, state: str, in_process: bool,
                 log_path: str | None = None, loop: str | None = None,
                 rig: str | None = None) -> subprocess.Popen:
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN)
    if in_process:
        env["SOFTARM_TWIN"] = "false"
    if loop is not None:  # the loop as a thread of the web process, or a process of its own
        env["SOFTARM_LOOP_PROCESS"] = "true" if loop == "process" else "false"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--db", f"{tmp}/b.db",
                             "--port", str(port), "--viser-port", "0", "--state", state,
                             *(["--rig", rig] if rig else [])],
                            env=env, stdout=subprocess.DEVNULL,
                            stderr=open(log_path, "w") if log_path else subprocess.DEVNULL)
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


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                ppid = int(f.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for kid in children.get(todo.pop(), []):
            out.append(kid)
            todo.append(kid)
    return out


def renice_browser(nice: int) -> int:
    """Every thread of the Chromium processes this bench started to ``nice``: run as root,
    Chromium raises its GPU process to nice -8 (and renders WebGL in software here), which an
    operator's browser, run as a user, cannot (issue 22). Returns the threads set."""
    n = 0
    for pid in _descendants(os.getpid()):
        try:
            with open(f"/proc/{pid}/comm") as f:
                if "chrom" not in f.read():
                    continue
            for tid in os.listdir(f"/proc/{pid}/task"):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
                n += 1
        except OSError:
            continue
    return n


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
        # --clients 0 / --rest 0 switch a load off (issue 22: which load inflates the loop).
        fns = ([self._ws_thread] if self.clients > self.silent else []) + \
            ([self._rest_thread] if self.rest_per_s > 0 else [])
        for fn in fns:
            t = threading.Thread(target=fn, daemon=True)
            t.start()
            self._threads.append(t)

    def finish(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(10)
        for s in self._socks:
            s.close()


def _spin() -> None:
    while True:
        pass


def busy_phase(http: httpx.Client, seconds: float, spinners: int, twin: Twin | None) -> dict:
    """Back-to-back trials for ``seconds`` with ``spinners`` processes spinning beside the
    server. A fault is counted, its reason kept, and the loop resumed."""
    import multiprocessing

    procs = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(spinners)]
    for pr in procs:
        pr.start()
    load0 = os.getloadavg()[0]
    before = http.get("/api/state").json()["loop"]
    wall0 = time.monotonic()
    ends: dict[str, int] = {}
    faults: list[str] = []
    steps_p99: list[float] = []
    n = N_MUSCLES[0]
    targets = itertools.cycle(([5.0] + [0.0] * (n - 1), [0.0, 5.0] + [0.0] * (n - 2)))
    t_end = time.monotonic() + seconds
    try:
        while time.monotonic() < t_end:
            r = http.post("/api/trials", json={
                "name": "bench busy", "timeout_s": 25.0,
                "target": {"from_pressure_kpa": next(targets)},
                "controller": {"gain_lower_bound": 3e4}})
            if r.status_code != 201:
                state = http.get("/api/state").json()
                if state["state"] in ("fault", "estop"):
                    faults.append((state.get("fault") or {}).get("reason", "?"))
                    http.post("/api/resume")
                    time.sleep(1.0)
                    continue
                ends["refused"] = ends.get("refused", 0) + 1
                time.sleep(1.0)
                continue
            tid = r.json()["id"]
            while True:
                time.sleep(0.5)
                row = http.get(f"/api/trials/{tid}").json()
                if row["status"] != "running":
                    break
            ends[row["status"]] = ends.get(row["status"], 0) + 1
            loop = http.get("/api/state").json()
            steps_p99.append(loop["loop"]["step_p99_ms"])
            if loop["state"] == "fault":
                faults.append((loop.get("fault") or {}).get("reason", "?"))
                http.post("/api/resume")
                time.sleep(1.0)
            http.post("/api/pressure", json={"pressure_kpa": [0] * N_MUSCLES[0]})
            time.sleep(1.0)  # the arm hangs back toward rest between trials
    finally:
        for pr in procs:
            pr.terminate()
            pr.join(5)
    after = http.get("/api/state").json()["loop"]
    return {"phase": f"busy ({spinners} spinners)", "seconds": seconds, "trial_ends": ends,
            "spurious_faults": len(faults), "fault_reasons": faults,
            "p50_ms": after["step_p50_ms"], "p99_ms": after["step_p99_ms"],
            "p99_after_each_trial_ms_max": max(steps_p99) if steps_p99 else None,
            "missed": after["missed"] - before["missed"],
            "late": after.get("late", 0) - before.get("late", 0),
            "rate_hz": round((after.get("periods", 0) - before.get("periods", 0))
                             / (time.monotonic() - wall0), 2),
            "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
            "parts": after.get("parts")}


def phase(http: httpx.Client, name: str, seconds: float, twin: Twin | None) -> dict:
    load0 = os.getloadavg()[0]
    before = http.get("/api/state").json()["loop"]
    wall0 = time.monotonic()
    t_before = twin.sample() if twin is not None else None
    r = http.post("/api/trials", json={"name": f"bench {name}", "timeout_s": seconds + 30,
                                       "target": PHASE_TARGET[0],
                                       "controller": {"stop_error": 1e-3}})
    r.raise_for_status()
    tid = r.json()["id"]
    rtfs = []
    window_p99 = []  # the server's percentiles cover its last 600 periods (20 s): one a window
    window_parts = []  # and the parts' percentiles of the same windows
    t_start = time.monotonic()
    t_end = t_start + seconds
    next_window = t_start + 20.0
    while time.monotonic() < t_end:
        time.sleep(1.0)
        if twin is not None:
            rtfs.append(twin.sample()[2])
        if time.monotonic() >= next_window:
            loop_now = http.get("/api/state").json()["loop"]
            window_p99.append(loop_now["step_p99_ms"])
            window_parts.append(loop_now.get("parts"))
            next_window += 20.0
    state = http.get("/api/state").json()
    loop = state["loop"]
    window_p99.append(loop["step_p99_ms"])
    window_parts.append(loop.get("parts"))
    t_after = twin.sample() if twin is not None else None
    trial = http.get(f"/api/trials/{tid}").json()
    if trial["status"] == "running":
        http.post(f"/api/trials/{tid}/stop").raise_for_status()
    if state["state"] in ("fault", "estop"):
        http.post("/api/resume")
        time.sleep(1.0)
    http.post("/api/pressure", json={"pressure_kpa": [0] * N_MUSCLES[0]})
    row = {"phase": name, "p50_ms": loop["step_p50_ms"], "p99_ms": max(window_p99),
           "p99_windows_ms": window_p99,
           # What the worst window's step was made of (the phase-end parts are the last 20 s).
           "worst_window_parts": window_parts[max(range(len(window_p99)),
                                                  key=window_p99.__getitem__)],
           "missed": loop["missed"] - before["missed"], "parts": loop.get("parts"),
           "late": loop.get("late", 0) - before.get("late", 0),
           "rate_hz": round((loop.get("periods", 0) - before.get("periods", 0))
                            / (time.monotonic() - wall0), 2),
           "rate_hz_last_5s": loop.get("rate_hz"),
           "missed_last_minute": loop.get("missed_last_minute"),
           "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
           "state": state["state"], "fault": state.get("fault"),
           "trial_status": trial["status"], "trial_reason": trial.get("reason")}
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
    ap.add_argument("--browser-nice", type=int, default=None,
                    help="renice Chromium's threads to this once the page is up (default: "
                    "as Chromium sets them; as root its GPU process runs at -8)")
    ap.add_argument("--busy-seconds", type=float, default=0.0,
                    help="back-to-back trials beside spinning processes (0: no such phase)")
    ap.add_argument("--spinners", type=int, default=2)
    ap.add_argument("--server-log", help="the server's stderr to this file (fault reasons)")
    ap.add_argument("--loop", choices=("thread", "process"), default=None,
                    help="the control loop as a thread of the web process or a process of its "
                    "own (loop_process; default: the server's setting)")
    ap.add_argument("--rig", help="the rig file the server runs (default: the server's, "
                    "rigs/sim.toml); e.g. rigs/sim_ring3.toml, the 3D rig and its two cameras")
    ap.add_argument("--target", default=None,
                    help="each phase's trial target as JSON (default: 15 kPa on muscle 1)")
    args = ap.parse_args()
    if args.target is not None:
        PHASE_TARGET[0] = json.loads(args.target)
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        proc = start_server(tmp, port, args.state, args.in_process, args.server_log,
                            args.loop, args.rig)
        twin = None if args.in_process else Twin(proc.pid)
        close_browser = None
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH,
                              timeout=10) as http:
                time.sleep(2.0)
                N_MUSCLES[0] = int(http.get("/api/health").json()["n_muscles"])
                if args.target is None:
                    PHASE_TARGET[0] = {"from_pressure_kpa": [15] + [0] * (N_MUSCLES[0] - 1)}
                idle = phase(http, "idle", args.seconds, twin)
                if not args.no_browser:
                    close_browser = browser_dashboard(port)
                    if close_browser is not None and args.browser_nice is not None:
                        print(f"# {renice_browser(args.browser_nice)} Chromium threads at nice "
                              f"{args.browser_nice}", file=sys.stderr)
                load = Load(port, args.clients, args.silent, args.rest)
                load.start()
                t0 = time.monotonic()
                loaded = phase(http, "loaded", args.seconds, twin)
                elapsed = time.monotonic() - t0
                load.finish()
                if close_browser is not None:
                    close_browser()
                    close_browser = None
                busy = None
                if args.busy_seconds > 0:
                    busy = busy_phase(http, args.busy_seconds, args.spinners, twin)
                health = http.get("/api/health").json()
        finally:
            if close_browser is not None:
                close_browser()
            proc.terminate()
            proc.wait(15)
    print(json.dumps({"idle": idle, "loaded": loaded, "busy": busy,
                      "browser": not args.no_browser,
                      "ws_messages_received": load.received,
                      "rest_requests": load.requests, "rest_errors": load.errors,
                      "rest_rate_per_s": round(load.requests / elapsed, 1),
                      "state_after": health["state"]}, indent=2))
    print("\n| phase | step p50 | step p99 | missed periods | late periods | achieved rate | "
          "twin RTF | load 1 min |\n|---|---|---|---|---|---|---|---|")
    for row in (idle, loaded, *([busy] if busy else [])):
        rtf = row.get("twin", {}).get("real_time_factor", "-")
        print(f"| {row['phase']} | {row['p50_ms']:.2f} ms | {row['p99_ms']:.2f} ms | "
              f"{row['missed']} | {row.get('late')} | {row.get('rate_hz')} Hz | {rtf} | "
              f"{row['load_1min'][0]}-{row['load_1min'][1]} |")
    if busy:
        print(f"\nbusy: trial ends {busy['trial_ends']}, spurious faults "
              f"{busy['spurious_faults']}: {busy['fault_reasons']}")
    print("\n| part | idle p50 | idle p99 | loaded p50 | loaded p99 |\n|---|---|---|---|---|")
    for part in (idle.get("parts") or {}):
        a, b = idle["parts"][part], loaded["parts"][part]
        print(f"| {part} | {a['p50_ms']:.2f} | {a['p99_ms']:.2f} | {b['p50_ms']:.2f} | "
              f"{b['p99_ms']:.2f} |")
    print("\nthe worst 20 s window's parts (p99 ms):")
    for row in (idle, loaded):
        worst = row.get("worst_window_parts") or {}
        print(f"  {row['phase']}: " + ", ".join(f"{k} {v['p99_ms']:.2f}"
                                               for k, v in worst.items()))
    print(f"\np99 loaded / idle = {loaded['p99_ms'] / max(idle['p99_ms'], 1e-9):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
