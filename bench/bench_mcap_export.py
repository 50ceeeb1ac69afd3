"""Where a trial's MCAP export spends its time, on a loaded box (issue 36: 25.7 s for a 2-s
trial at load 48, 0.3-0.7 s quiet).

Starts `softarm serve` on the sim rig (the in-process sim, frames recorded), runs one trial of
--trial-s seconds, then with --load busy processes beside it: times GET export.mcap end to end
(first and second request), and, in this process on the same records, each part of the export:
reading the samples, reading the frame index, the MCAP writer with the options the route used
before (zstd, compression threads = the CPUs, seekable) and with the ones it uses now
(app/server/records/export_mcap.py stream_options), wall and CPU time.

    .venv/bin/python bench/bench_mcap_export.py [--trial-s 2] [--load 0|8|24]

Results: bench/README.md, issue 36.
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if "--root" in sys.argv:  # another checkout's server and export (the route before, say)
    ROOT = Path(sys.argv[sys.argv.index("--root") + 1]).resolve()
sys.path.insert(0, str(ROOT))


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trial-s", type=float, default=2.0)
    ap.add_argument("--load", type=int, default=0)
    ap.add_argument("--root", default=None, help="the checkout to run (default this one)")
    a = ap.parse_args()
    import tests.helpers.browser_harness as harness
    from tests.helpers.browser_harness import TOKEN, Server

    # `python -m app.cli` in ROOT: the venv's `softarm` script is the editable install's checkout.
    harness._softarm_cmd = lambda: [sys.executable, "-m", "app.cli"]

    tmp = Path(tempfile.mkdtemp())
    srv = Server(tmp, viser=False, env={"SOFTARM_RT_PRIORITY": "0"})
    hogs = []
    try:
        srv.wait_healthy()
        tid = srv.request("POST", "/api/trials", {
            "name": "bench", "target": {"from_pressure_kpa": [20, 0]}, "timeout_s": a.trial_s,
            "controller": {"stop_error": 1e-6}})["id"]
        while srv.request("GET", f"/api/trials/{tid}")["status"] == "running":
            time.sleep(0.2)
        trial = srv.request("GET", f"/api/trials/{tid}")
        hogs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(a.load)]
        time.sleep(2 if a.load else 0)
        for which in ("first", "second"):
            req = urllib.request.Request(f"{srv.base}/api/trials/{tid}/export.mcap",
                                         headers={"Authorization": f"Bearer {TOKEN}"})
            t0 = time.perf_counter()
            with urllib.request.urlopen(req, timeout=600) as res:
                first_byte = None
                n = 0
                while chunk := res.read(65536):
                    first_byte = first_byte or time.perf_counter() - t0
                    n += len(chunk)
            print(f"GET export.mcap ({which}): {time.perf_counter() - t0:.2f} s, first bytes "
                  f"after {first_byte:.2f} s, {n / 1024:.0f} KiB; "
                  f"{trial.get('samples_count')} samples; load {os.getloadavg()[0]:.1f}",
                  flush=True)

        from sqlmodel import Session, create_engine, select

        from app.server.records import export_mcap as ex
        from app.server.records.db import Sample
        from app.server.records.frames import read_index
        from core.params import load_rig
        from core.statics import StaticsSolver

        _, w, c = _timed(lambda: __import__("foxglove"))
        print(f"import foxglove: {w:.2f} s wall, {c:.2f} s CPU")
        engine = create_engine(f"sqlite:///{tmp / 'lab.db'}")
        samples, w, c = _timed(lambda: list(Session(engine).exec(
            select(Sample).where(Sample.trial_id == tid).order_by(Sample.k)).all()))
        print(f"read {len(samples)} samples: {w:.3f} s wall, {c:.3f} s CPU")
        frames_dir = next((tmp / "frames").glob(f"trial_{tid}*"), None) if \
            (tmp / "frames").is_dir() else None
        frames, w, c = _timed(lambda: read_index(frames_dir) if frames_dir else [])
        print(f"read the index of {len(frames)} frames: {w:.3f} s wall, {c:.3f} s CPU")
        from datetime import UTC, datetime
        data = ex.TrialExport(trial=trial, started_at=datetime.now(UTC), samples=samples,
                              grid=StaticsSolver(load_rig(None)).model.grid, frames=frames,
                              frames_dir=frames_dir)
        from foxglove.mcap import MCAPWriteOptions
        variants = {"before (zstd, threads = CPUs, seekable)": (None, True)}
        if hasattr(ex, "stream_options"):
            variants["now (stream_options)"] = (ex.stream_options(), False)
        for name, (opts, seekable) in variants.items():
            for _ in range(2):
                sink = io.BytesIO() if seekable else ex.ByteSink(lambda b: None)
                args = (sink, data, opts) if opts is not None else (sink, data)
                _, w, c = _timed(lambda: ex.write_trial_mcap(*args))  # noqa: B023
            print(f"write_trial_mcap, {name}, second run: {w:.3f} s wall, {c:.3f} s CPU "
                  f"(process, all threads)")
        del MCAPWriteOptions
    finally:
        for h in hogs:
            h.kill()
        srv.stop()


if __name__ == "__main__":
    main()
