"""Soak the lab server and see what it costs.

One kind of request at a time: the server's RSS and the loop's missed periods before and after
``--seconds`` of that request alone (the issue's fuzz run grew RSS 282 -> 359 MB and missed
~19 % of periods; this isolates which request):

    python bench/bench_soak.py --seconds 15                 # every kind, one after another
    python bench/bench_soak.py --seconds 600 --kinds mixed  # the 10-minute mixed soak

The whole lab at once (issue 23): ``--scenario`` for ``--minutes`` (30 by default), vision
state and the twin: back-to-back trials, 10 websocket readers and 2 that never read, 20 GETs a
second, 2 camera streams, e-stops pressed every ``--estop-every`` s (the operator resumes), and
in the middle a schemathesis pass and four clients posting 25 MB bodies. Reports the e-stop's
worst latency, the RSS of server and twin at the start (after a warm-up) and the end, trials
started = records = converged + aborted (by reason) + other, and whether any trial's samples
have a gap in ``k``:

    python bench/bench_soak.py --scenario --minutes 30

Issue 35 adds to the scenario, after the 25 MB flood: a websocket flood of 16 MiB text frames
(one client, then four, each its own process: bench/bench_estop_flood.py ``ws_flood``) with
e-stops pressed throughout it (``--flood-presses`` per phase), and, in the middle of the run,
a second ``softarm serve`` through a hard link to the database, which must refuse (exit 2,
"another softarm server"; it is stopped and reported if it starts). The server's RSS is read
at the end of every phase. The server may take 30-50 s to start on a loaded box: the bench
waits for its health answer up to ``--start-timeout`` s (and says so if the server exits).
``--minutes`` shortens the scenario (the phases scale with it).

The server is ``softarm serve`` in a subprocess (sim rig, truth state unless --vision), so its
RSS is its own. Prints one table row per kind; record figures in bench/README.md.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import itertools
import json
import os
import random
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

TOKEN = "soak-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _deep(n: int) -> bytes:
    return b"[" * n + b"]" * n


def make_kinds(c: httpx.Client, rng: random.Random, token: str = TOKEN) -> dict:
    names = itertools.count()

    def trial():
        r = c.post("/api/trials", json={"name": "soak", "timeout_s": 2.0,
                                        "target": {"from_pressure_kpa": [rng.uniform(0, 25), 0]}})
        if r.status_code == 201:
            c.post(f"/api/trials/{r.json()['id']}/stop")

    def calibration():
        r = c.post("/api/calibrations", json={"pressures_kpa": [[1, 0], [5, 0], [9, 1]]})
        if r.status_code == 201:
            c.post(f"/api/trials/{r.json()['id']}/stop")

    def estop():
        c.post("/api/estop")
        c.post("/api/resume")

    port = int(str(c.base_url).rsplit(":", 1)[1].strip("/"))

    def mjpeg():
        # What a fuzzer does to a stream: open it at some fps, read a little, go away.
        fps = rng.choice([0.01, 0.5, 5.0, 30.0])
        with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
            s.sendall(f"GET /api/camera.mjpeg?fps={fps} HTTP/1.1\r\nHost: 127.0.0.1:{port}"
                      f"\r\nAuthorization: Bearer {token}\r\n\r\n".encode())
            s.settimeout(0.3)
            try:
                s.recv(65536)
            except TimeoutError:
                pass

    kinds = {
        "health": lambda: c.get("/api/health"),
        "state": lambda: c.get("/api/state"),
        "trials_list": lambda: c.get("/api/trials", params={"limit": 100}),
        "shape": lambda: c.get("/api/shape", params={"p1_kpa": rng.uniform(0, 30),
                                                      "p2_kpa": rng.uniform(0, 30)}),
        "put_target": lambda: c.put("/api/target", json={
            "from_pressure_kpa": [rng.uniform(0, 30), rng.uniform(0, 30)]}),
        "put_controller": lambda: c.put("/api/controller", json={
            "regularization": 10 ** rng.uniform(-6, 3), "gain_lower_bound": 1e5}),
        "named_target": lambda: c.post("/api/targets", json={
            "name": f"soak{next(names)}", "from_pressure_kpa": [5, 0]}),
        "trial_start_stop": trial,
        "calibration_start_stop": calibration,
        "estop_resume": estop,
        "openapi": lambda: c.get("/openapi.json"),
        "bad_422": lambda: c.put("/api/target", json={"from_pressure_kpa": [1e300, "x"]}),
        "deep_json": lambda: c.put("/api/target", content=_deep(100_000),
                                   headers={"Content-Type": "application/json"}),
        "camera_jpg": lambda: c.get("/api/camera.jpg"),
        "camera_mjpeg": mjpeg,
    }
    return kinds


def wait_up(c: httpx.Client, proc: subprocess.Popen, timeout_s: float) -> dict:
    """The server's health answer once it says "ok", waited for up to ``timeout_s`` (it used
    to be 30 s, and a loaded box takes 30-50 s to start the server: the first run crashed);
    SystemExit with one line if the server exits first or does not answer in time."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise SystemExit(f"bench_soak: the server exited ({proc.returncode}) before it "
                             "answered /api/health")
        try:
            r = c.get("/api/health", timeout=5.0)
            if r.status_code == 200 and r.json().get("status") == "ok":
                return r.json()
        except (httpx.HTTPError, ValueError):
            pass
        if time.monotonic() > deadline:
            raise SystemExit(f"bench_soak: no health answer 'ok' within {timeout_s:g} s "
                             "(--start-timeout)")
        time.sleep(0.2)


def children(pid: int) -> list[int]:
    """The process's children, whichever of its threads started them (the twin is started
    from a worker thread of the server's start)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


class Scenario:
    """The whole lab at once for ``minutes`` (see the module docstring)."""

    def __init__(self, c: httpx.Client, port: int, minutes: float, estop_every_s: float,
                 vision: bool, db: Path | None = None, flood_presses: int = 20) -> None:
        self.c, self.port, self.vision = c, port, vision
        self.minutes, self.estop_every_s = minutes, estop_every_s
        self.db, self.flood_presses = db, flood_presses
        self.rss: list[tuple[str, float]] = []  # (phase ended, server MB)
        self.link_timeout_s = 300.0
        self.second_server: dict = {}
        self.stop = threading.Event()
        self.started: list[int] = []
        self.ended: dict[int, dict] = {}
        self.estops_ms: list[tuple[float, str]] = []  # (ms, what else was going on)
        self.phase = "steady"
        self.errors: collections.Counter = collections.Counter()
        self.gets = 0

    # -- the parts -------------------------------------------------------------------------
    def trials(self) -> None:
        rng = random.Random(2)
        with httpx.Client(base_url=self.c.base_url, headers=AUTH, timeout=30) as c:
            while not self.stop.is_set():
                r = c.post("/api/trials", json={
                    "name": "soak", "timeout_s": 10.0, "tags": ["soak"],
                    "target": {"from_pressure_kpa": [rng.uniform(2, 20), 0]}})
                if r.status_code != 201:
                    self.errors[f"trial start {r.status_code}"] += 1
                    time.sleep(0.5)
                    continue
                tid = r.json()["id"]
                self.started.append(tid)
                while not self.stop.is_set():
                    t = c.get(f"/api/trials/{tid}").json()
                    if t["status"] != "running":
                        self.ended[tid] = t
                        break
                    time.sleep(0.2)

    def gets20(self) -> None:
        paths = ["/api/health", "/api/state", "/api/trials?limit=20", "/api/controller"]
        with httpx.Client(base_url=self.c.base_url, headers=AUTH, timeout=30) as c:
            k = 0
            next_t = time.monotonic()
            while not self.stop.is_set():
                try:
                    c.get(paths[k % len(paths)])
                    self.gets += 1
                except httpx.HTTPError as exc:
                    self.errors[f"GET {type(exc).__name__}"] += 1
                k += 1
                next_t += 0.05
                self.stop.wait(max(0.0, next_t - time.monotonic()))

    async def websockets_(self) -> None:
        import websockets

        url = f"ws://127.0.0.1:{self.port}/ws/telemetry?token={TOKEN}"

        async def reader() -> None:
            async with websockets.connect(url, max_size=None) as ws:
                while not self.stop.is_set():
                    try:
                        await asyncio.wait_for(ws.recv(), 1.0)
                    except TimeoutError:
                        pass

        async def silent() -> None:
            async with websockets.connect(url, max_size=None) as ws:
                ws.transport.pause_reading()
                while not self.stop.is_set():
                    await asyncio.sleep(0.5)

        tasks = [reader() for _ in range(10)] + [silent() for _ in range(2)]
        results = await asyncio.gather(*tasks, return_exceptions=True)
        for res in results:
            if isinstance(res, BaseException):
                self.errors[f"websocket {type(res).__name__}"] += 1

    def camera(self) -> None:
        with httpx.Client(base_url=self.c.base_url, headers=AUTH, timeout=30) as c:
            while not self.stop.is_set():
                try:
                    with c.stream("GET", "/api/camera.mjpeg", params={"fps": 10}) as r:
                        for _chunk in r.iter_bytes():
                            if self.stop.is_set():
                                return
                except httpx.HTTPError as exc:
                    self.errors[f"camera {type(exc).__name__}"] += 1
                    time.sleep(1.0)

    def estops(self) -> None:
        with httpx.Client(base_url=self.c.base_url, timeout=60) as anon:
            while not self.stop.wait(self.estop_every_s):
                t0 = time.perf_counter()
                r = anon.post("/api/estop")
                self.estops_ms.append((1e3 * (time.perf_counter() - t0), self.phase))
                if r.status_code != 200:
                    self.errors[f"estop {r.status_code}"] += 1
                self.stop.wait(0.5)
                anon.post("/api/resume", headers=AUTH, json={"clear": "estop"})

    def flood(self, seconds: float) -> None:
        body = json.dumps({"pressure_kpa": [1.0] * 5_000_000}).encode()
        head = (f"POST /api/pressure HTTP/1.1\r\nHost: 127.0.0.1:{self.port}\r\n"
                f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
                ).encode()
        end = time.monotonic() + seconds

        def one() -> None:
            while time.monotonic() < end and not self.stop.is_set():
                try:
                    with socket.create_connection(("127.0.0.1", self.port), timeout=30) as s:
                        s.sendall(head)
                        try:
                            s.sendall(body)
                        except OSError:
                            pass
                        s.recv(64)
                except OSError:
                    pass

        threads = [threading.Thread(target=one, daemon=True) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def press(self, anon: httpx.Client) -> None:
        """One e-stop, timed under the current phase's name; the operator resumes."""
        t0 = time.perf_counter()
        r = anon.post("/api/estop")
        self.estops_ms.append((1e3 * (time.perf_counter() - t0), self.phase))
        if r.status_code != 200:
            self.errors[f"estop {r.status_code}"] += 1
        self.stop.wait(0.3)
        anon.post("/api/resume", headers=AUTH, json={"clear": "estop"})

    def ws_flood(self, clients: int, presses: int) -> dict:
        """``clients`` processes sending 16 MiB websocket text frames while ``presses``
        e-stops are pressed; returns the flood's outcomes (closed 1009 on today's server)."""
        import multiprocessing

        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from bench_estop_flood import ws_flood

        stop = multiprocessing.Event()
        results: multiprocessing.Queue = multiprocessing.Queue()
        procs = [multiprocessing.Process(target=ws_flood, daemon=True,
                                         args=(self.port, 16.0, stop, results))
                 for _ in range(clients)]
        for p in procs:
            p.start()
        counts: collections.Counter = collections.Counter()
        try:
            time.sleep(2.0)  # under way
            with httpx.Client(base_url=self.c.base_url, timeout=120) as anon:
                for _ in range(presses):
                    self.press(anon)
        finally:
            stop.set()
            for _ in procs:
                try:
                    counts.update(results.get(timeout=120))
                except Exception:  # noqa: BLE001 - a client that never reported
                    counts["no report"] += 1
            for p in procs:
                p.join(30)
                if p.is_alive():
                    p.kill()
        return dict(counts)

    def hard_link_server(self) -> dict:
        """A second ``softarm serve`` on the same database through a hard link in another
        folder: it must refuse at once (exit 2, one line naming the first server)."""
        if self.db is None:
            return {"skipped": "no database path"}
        other = Path(tempfile.mkdtemp(prefix="softarm-soak-link-"))
        link = other / "link.db"
        os.link(self.db, link)
        env = dict(os.environ, SOFTARM_TOKEN=TOKEN)
        port = free_port()
        t0 = time.monotonic()
        p = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--db", str(link),
                              "--port", str(port), "--no-viser"],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True)
        # Refused (it exits) or started (its health answers): on a loaded box even its
        # imports take a minute, so neither is assumed from a silence.
        out: dict = {"rc": None, "line": f"undecided: neither refused nor answered within "
                     f"{self.link_timeout_s:g} s"}
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as probe:
                while time.monotonic() - t0 < self.link_timeout_s:
                    if p.poll() is not None:
                        err = (p.stderr.read() if p.stderr else "").strip().splitlines()
                        out = {"rc": p.returncode, "stderr_lines": len(err),
                               "line": err[-1][:200] if err else ""}
                        break
                    try:
                        probe.get("/api/health")
                        out = {"rc": None, "line": "STARTED: a second server answered on the "
                               "same database"}
                        break
                    except httpx.HTTPError:
                        time.sleep(0.5)
            out["seconds"] = round(time.monotonic() - t0, 1)
        finally:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(10)
            link.unlink(missing_ok=True)
        health = self.c.get("/api/health").json()
        out["first_server"] = health["status"]
        return out

    def note_rss(self, server_pid: int) -> None:
        self.rss.append((self.phase, round(rss_mb(server_pid), 1)))

    def schemathesis(self, budget_s: float) -> int | str:
        """One pass of the fuzzer (its fuzzing and stateful phases; the coverage phase alone
        took over 8 minutes on a loaded box), stopped after ``budget_s``."""
        exe = Path(sys.executable).with_name("schemathesis")
        try:
            out = subprocess.run(
                [str(exe), "run", f"http://127.0.0.1:{self.port}/openapi.json",
                 "-H", f"Authorization: Bearer {TOKEN}", "--max-examples", "5",
                 "--workers", "1", "--phases", "fuzzing,stateful",
                 # Not the soak's own records: it counts them afterwards.
                 "--exclude-method", "DELETE", "--exclude-method", "PATCH"],
                capture_output=True, text=True, timeout=budget_s,
                cwd=tempfile.mkdtemp(prefix="softarm-st-"))  # its cache stays out of the tree
        except subprocess.TimeoutExpired:
            return f"stopped after {budget_s:g} s"
        return out.returncode

    # -- the run ---------------------------------------------------------------------------
    def run(self, server_pid: int) -> dict:
        c = self.c
        controller = c.get("/api/controller").json()
        threads = [threading.Thread(target=f, daemon=True)
                   for f in (self.trials, self.gets20, self.estops)]
        threads.append(threading.Thread(target=lambda: asyncio.run(self.websockets_()),
                                        daemon=True))
        if self.vision:
            threads += [threading.Thread(target=self.camera, daemon=True) for _ in range(2)]
        for t in threads:
            t.start()
        total = self.minutes * 60.0
        t_start = time.monotonic()
        time.sleep(min(60.0, 0.1 * total))  # warm-up: RSS is measured from here
        twin = children(server_pid)
        rss0 = {"server": rss_mb(server_pid), "twin": rss_mb(twin[0]) if twin else None}
        s0 = c.get("/api/state").json()
        self.note_rss(server_pid)
        time.sleep(max(0.0, t_start + 0.45 * total - time.monotonic()))
        self.note_rss(server_pid)
        self.phase = "hard-link second server"
        self.second_server = self.hard_link_server()
        self.note_rss(server_pid)
        self.phase = "schemathesis"
        st_rc = self.schemathesis(max(60.0, 0.25 * total))
        self.note_rss(server_pid)
        # The fuzzer changes the controller and may leave the loop stopped: put both back.
        c.put("/api/controller", json={k: controller[k] for k in (
            "mode", "gain_lower_bound", "k_theta", "gain_upper_ratio", "regularization",
            "pressure_regularization", "p_max_kpa", "stop_error", "hold_s")})
        if c.get("/api/state").json()["state"] in ("estop", "fault"):
            c.post("/api/resume")
        self.phase = "25 MB flood"
        self.flood(min(60.0, 0.05 * total))
        self.note_rss(server_pid)
        self.ws_outcomes = {}
        for n in (1, 4):
            self.phase = f"ws flood x{n}"
            self.ws_outcomes[self.phase] = self.ws_flood(n, self.flood_presses)
            self.note_rss(server_pid)
        self.phase = "steady"
        time.sleep(max(0.0, t_start + total - time.monotonic()))
        self.note_rss(server_pid)
        s1 = c.get("/api/state").json()
        rss1 = {"server": rss_mb(server_pid), "twin": rss_mb(twin[0]) if twin else None}
        self.stop.set()
        for t in threads:
            t.join(30)
        return self.report(rss0, rss1, s0, s1, st_rc)

    def report(self, rss0, rss1, s0, s1, st_rc) -> dict:
        c = self.c
        records = {}
        for tid in self.started:
            r = c.get(f"/api/trials/{tid}")
            if r.status_code == 200:
                records[tid] = r.json()
        statuses = collections.Counter(t["status"] for t in records.values())
        reasons = collections.Counter(t["reason"] for t in records.values()
                                      if t["status"] == "aborted")
        gaps = []
        for tid in self.started:
            ks = [s["k"] for s in c.get(f"/api/trials/{tid}/samples").json()["samples"]]
            if ks != list(range(1, len(ks) + 1)):
                gaps.append(tid)
        ms = sorted(v for v, _ in self.estops_ms)
        worst = max(self.estops_ms, default=(float("nan"), ""))
        by_phase: dict[str, list[float]] = collections.defaultdict(list)
        for v, phase in self.estops_ms:
            by_phase[phase].append(v)
        phases = {phase: {"n": len(v), "p50": round(statistics.median(v), 1),
                          "max": round(max(v), 1)} for phase, v in by_phase.items()}
        # An e-stop's abort says "e-stop", with what was done where the loop did not confirm.
        spurious = sum(n for r, n in reasons.items() if not str(r).startswith("e-stop"))
        missed = s1["loop"]["missed"] - s0["loop"]["missed"]
        periods = round((s1["t"] - s0["t"]) * s1["loop"]["rate_hz"])
        return {
            "minutes": self.minutes,
            "load_avg_1min_end": round(os.getloadavg()[0], 1),
            "estop_ms": {"n": len(ms), "p50": round(statistics.median(ms), 1) if ms else None,
                         "max": round(worst[0], 1), "max_during": worst[1],
                         "by_phase": phases},
            "rss_mb": {"start": rss0, "end": rss1, "by_phase": self.rss},
            "ws_flood": getattr(self, "ws_outcomes", {}),
            "hard_link_second_server": self.second_server,
            "trials": {"started": len(self.started), "records": len(records),
                       "by_status": dict(statuses), "aborted_by_reason": dict(reasons),
                       "spurious_aborts": spurious,
                       "started_without_record": sorted(set(self.started) - set(records))},
            "samples_with_gaps_in_k": gaps,
            "loop_missed": {"missed": missed, "periods": periods + missed},
            "gets": self.gets, "schemathesis_rc": st_rc, "errors": dict(self.errors),
        }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="per kind")
    ap.add_argument("--kinds", default="all", help="comma list, 'all', or 'mixed'")
    ap.add_argument("--vision", action="store_true", help="the camera + vision state source")
    ap.add_argument("--scenario", action="store_true",
                    help="the whole lab at once (see the docstring); implies --vision")
    ap.add_argument("--minutes", type=float, default=30.0, help="--scenario's length")
    ap.add_argument("--estop-every", type=float, default=15.0, help="--scenario: s")
    ap.add_argument("--flood-presses", type=int, default=20,
                    help="--scenario: e-stops pressed in each websocket flood phase")
    ap.add_argument("--start-timeout", type=float, default=180.0,
                    help="s to wait for the server's health answer (30-50 s on a loaded box)")
    ap.add_argument("--hard-link-only", action="store_true",
                    help="start the server, try a second one through a hard link, report")
    args = ap.parse_args()
    if args.scenario:
        args.vision = True

    tmp = Path(tempfile.mkdtemp(prefix="softarm-soak-"))
    port = free_port()
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN)
    proc = subprocess.Popen(
        # ``python -m app.cli``: the app importable from the cwd (run it in another tree to
        # compare two versions of the server).
        [sys.executable, "-m", "app.cli", "serve", "--db", str(tmp / "soak.db"), "--port",
         str(port), "--no-viser", "--state", "vision" if args.vision else "truth"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    rng = random.Random(1)
    try:
        with httpx.Client(base_url=base, headers=AUTH, timeout=30) as c:
            wait_up(c, proc, args.start_timeout)
            time.sleep(2.0)  # warm up: imports, first solves
            if args.hard_link_only:
                scenario = Scenario(c, port, 0.0, 1e9, args.vision, db=tmp / "soak.db")
                print(json.dumps({"load_avg_1min": round(os.getloadavg()[0], 1),
                                  **scenario.hard_link_server()}, indent=1))
                return 0
            if args.scenario:
                report = Scenario(c, port, args.minutes, args.estop_every, args.vision,
                                  db=tmp / "soak.db", flood_presses=args.flood_presses
                                  ).run(proc.pid)
                print(json.dumps(report, indent=1))
                return 0
            kinds = make_kinds(c, rng)
            chosen = list(kinds) if args.kinds in ("all", "mixed") else args.kinds.split(",")
            plan = [("mixed", chosen)] if args.kinds == "mixed" else [(k, [k]) for k in chosen]
            print("| kind | requests | RSS before MB | RSS after MB | missed periods | "
                  "periods | missed % |")
            print("|---|---|---|---|---|---|---|")
            for label, group in plan:
                s0 = c.get("/api/state").json()
                r0 = rss_mb(proc.pid)
                n = 0
                t_end = time.monotonic() + args.seconds
                while time.monotonic() < t_end:
                    kinds[rng.choice(group)]()
                    n += 1
                if c.get("/api/health").json()["state"] in ("estop", "fault"):
                    c.post("/api/resume")
                s1 = c.get("/api/state").json()
                missed = s1["loop"]["missed"] - s0["loop"]["missed"]
                periods = round((s1["t"] - s0["t"]) * s1["loop"]["rate_hz"])
                print(f"| {label} | {n} | {r0:.0f} | {rss_mb(proc.pid):.0f} | {missed} | "
                      f"{periods} | {100 * missed / max(periods + missed, 1):.1f} |", flush=True)
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:  # e.g. worker threads stuck in a stream's sleep
            proc.kill()
            proc.wait(15)
    return 0


if __name__ == "__main__":
    sys.exit(main())
