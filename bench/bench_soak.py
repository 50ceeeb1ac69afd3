"""Soak the lab server one kind of request at a time and see what each costs: the server's RSS
and the loop's missed periods before and after ``--seconds`` of that request alone (the issue's
fuzz run grew RSS 282 -> 359 MB and missed ~19 % of periods; this isolates which request).

    python bench/bench_soak.py --seconds 15                 # every kind, one after another
    python bench/bench_soak.py --seconds 600 --kinds mixed  # the 10-minute mixed soak

The server is ``softarm serve`` in a subprocess (sim rig, truth state unless --vision), so its
RSS is its own. Prints one table row per kind; record figures in bench/README.md.
"""

from __future__ import annotations

import argparse
import itertools
import os
import random
import socket
import subprocess
import sys
import tempfile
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


def make_kinds(c: httpx.Client, rng: random.Random) -> dict:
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
                      f"\r\nAuthorization: Bearer {TOKEN}\r\n\r\n".encode())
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="per kind")
    ap.add_argument("--kinds", default="all", help="comma list, 'all', or 'mixed'")
    ap.add_argument("--vision", action="store_true", help="the camera + vision state source")
    args = ap.parse_args()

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
        with httpx.Client(base_url=base, headers=AUTH, timeout=10) as c:
            for _ in range(300):
                try:
                    if c.get("/api/health").json()["status"] == "ok":
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            time.sleep(2.0)  # warm up: imports, first solves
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
