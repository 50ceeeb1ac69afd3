"""The 3D rig through the server, as an operator runs it (issue 38): ``softarm serve --rig
rigs/sim_ring3.toml`` (the 3D chain twin in its own process, its two rendered cameras, the
loop process's stereo estimate, the paper's 3D QP), then posture trials over REST toward the
bends of core.experiments3d.direction_targets' pattern (on a muscle, between two) at a few
magnitudes, one server per seed (``SOFTARM_SEED``: the cameras' pixel noise and the board's
sensor noise). The twin is the controller's own model: a twin's result, not a validation
(the judge is the PyElastica rod: ``softarm experiment convergence --plant elastica``).

    PYTHONPATH=. .venv/bin/python docs/issue38_server3d.py --seeds 5 6 7 \\
        --magnitudes-kpa 0.5 1 1.5 --out docs/results/issue38/server3d

Writes ``trials.jsonl`` (each trial's record: status, reason, time to converge, final error)
and ``summary.md`` (per target and seed), with the load (``uptime``) before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "issue38-server3d-token-0123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
# (label, direction deg) on rigs/sim_ring3.toml: muscle 1 at 90, 2 at 210, 3 at 330.
DIRECTIONS = (("on 1", 90.0), ("between 1,2", 150.0), ("on 2", 210.0), ("between 2,3", 270.0))


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(tmp: str, seed: int, rig: str, state: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, SOFTARM_SEED=str(seed))
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--rig", rig,
                             "--db", f"{tmp}/s.db", "--port", str(port), "--no-viser",
                             "--state", state],
                            env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=open(f"{tmp}/server.log", "w"))
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/api/health", timeout=1).json()["status"] == "ok":
                return proc, base
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.3)
    proc.kill()
    raise RuntimeError(f"the server did not start (see {tmp}/server.log)")


def run_seed(seed: int, magnitudes: list[float], args) -> list[dict]:
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        proc, base = serve(tmp, seed, args.rig, args.state)
        try:
            with httpx.Client(base_url=base, headers=AUTH, timeout=30) as http:
                for m in magnitudes:
                    for label, d in DIRECTIONS:
                        http.post("/api/pressure", json={"pressure_kpa": [0, 0, 0]})
                        time.sleep(args.rest_s)  # back to hanging between trials
                        r = http.post("/api/trials", json={
                            "name": f"{label} @ {m:g} kPa", "timeout_s": args.timeout_s,
                            "target": {"bends": [{"direction_deg": d, "magnitude_kpa": m}]}})
                        if r.status_code != 201:
                            out.append({"seed": seed, "label": label, "magnitude_kpa": m,
                                        "status": f"refused {r.status_code}",
                                        "reason": r.text[:300]})
                            continue
                        tid = r.json()["id"]
                        while (t := http.get(f"/api/trials/{tid}").json())["status"] == \
                                "running":
                            time.sleep(0.25)
                        out.append({"seed": seed, "label": label, "magnitude_kpa": m,
                                    "direction_deg": d, "status": t["status"],
                                    "reason": t.get("reason"),
                                    "time_to_converge_s": t.get("time_to_converge_s"),
                                    "final_error": t.get("final_error"),
                                    "samples": t.get("samples_count")})
                        print(json.dumps(out[-1]), flush=True)
                        if t["status"] == "aborted":  # a fault: resume for the next one
                            http.post("/api/resume")
                            time.sleep(1.0)
        finally:
            proc.terminate()
            proc.wait(30)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[5, 6, 7])
    ap.add_argument("--magnitudes-kpa", type=float, nargs="+", default=[0.5, 1.0, 1.5])
    ap.add_argument("--rig", default="rigs/sim_ring3.toml")
    ap.add_argument("--state", choices=("vision", "truth"), default="vision")
    ap.add_argument("--timeout-s", type=float, default=10.0)
    ap.add_argument("--rest-s", type=float, default=3.0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    load0, t0 = uptime(), time.monotonic()
    rows = [r for s in args.seeds for r in run_seed(s, args.magnitudes_kpa, args)]
    wall, load1 = time.monotonic() - t0, uptime()
    (args.out / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    lines = [f"# The 3D rig through the server ({args.rig}, state {args.state}, the twin: the "
             "controller's own model)", "",
             f"seeds {args.seeds}, timeout {args.timeout_s:g} s, {wall:.0f} s wall; load "
             f"before: {load0}; after: {load1}", "",
             "| target | " + " | ".join(f"seed {s}" for s in args.seeds) + " |",
             "|---|" + "---|" * len(args.seeds)]
    for m in args.magnitudes_kpa:
        for label, _d in DIRECTIONS:
            cells = []
            for s in args.seeds:
                r = next(x for x in rows if x["seed"] == s and x["label"] == label
                         and x["magnitude_kpa"] == m)
                if r["status"] == "converged":
                    cells.append(f"{r['time_to_converge_s']:.2f} s, {r['final_error']:.3f}")
                else:
                    why = (r.get("reason") or "")[:60]
                    cells.append(f"{r['status']}" + (f" ({why})" if why else ""))
            lines.append(f"| {label} @ {m:g} kPa | " + " | ".join(cells) + " |")
    conv = {s: sum(r["status"] == "converged" for r in rows if r["seed"] == s)
            for s in args.seeds}
    lines += ["", f"converged per seed: {conv} of {len(args.magnitudes_kpa) * 4}"]
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
