"""What grows in the server's memory: a short mixed soak against an in-process lab server with
``tracemalloc`` on, the allocations still held at the end compared with those after a warm-up,
grouped by where they were made (issue 23: RSS rose ~3 MB/min through a 9-minute soak).

    python bench/bench_memory.py --minutes 3 [--vision] [--top 20]

In-process (tests/helpers/server_harness.LiveServer, the lock-step sim, viser off) so that
tracemalloc sees the server's own allocations; the request mix is bench/bench_soak.py's. Prints
the RSS and tracemalloc totals and the sites that grew most.
"""

from __future__ import annotations

import argparse
import gc
import random
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_soak import make_kinds, rss_mb  # noqa: E402
from tests.helpers.server_harness import TOKEN, LiveServer  # noqa: E402


def sqlite_mb() -> float:
    """SQLite's own heap (page caches and all), which tracemalloc does not see."""
    import ctypes
    import ctypes.util
    import sqlite3  # noqa: F401 - loads the library whose counter is read

    try:
        lib = ctypes.CDLL(ctypes.util.find_library("sqlite3") or "libsqlite3.so.0")
        lib.sqlite3_memory_used.restype = ctypes.c_int64
        return lib.sqlite3_memory_used() / 2**20
    except (OSError, AttributeError):
        return float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--warmup", type=float, default=30.0, help="s before the first snapshot")
    ap.add_argument("--vision", action="store_true")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--frames", type=int, default=6, help="traceback depth kept")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="softarm-mem-"))
    overrides = dict(state_source="vision", sim_speed=1.0) if args.vision else {}
    with LiveServer(tmp, **overrides) as srv:
        import os

        # Traced from here: what the start allocated is not what grows (and tracing it made
        # the start too slow for the harness on a loaded box).
        tracemalloc.start(args.frames)

        rng = random.Random(1)
        kinds = make_kinds(srv.http, rng, TOKEN)
        names = [k for k in kinds if k not in ("camera_mjpeg", "camera_jpg")
                 or args.vision]

        def soak(seconds: float) -> int:
            n, end = 0, time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    kinds[rng.choice(names)]()
                except Exception:  # noqa: BLE001 - a refused request is part of the mix
                    pass
                n += 1
                if srv.lab.runner.state in ("estop", "fault"):
                    srv.http.post("/api/resume")
            return n

        soak(args.warmup)
        gc.collect()
        first, rss0, t0 = tracemalloc.take_snapshot(), rss_mb(os.getpid()), time.monotonic()
        sq0 = sqlite_mb()
        n = soak(args.minutes * 60.0 - args.warmup)
        gc.collect()
        last, rss1 = tracemalloc.take_snapshot(), rss_mb(os.getpid())
        _current, peak = tracemalloc.get_traced_memory()
        sq1 = sqlite_mb()
        minutes = (time.monotonic() - t0) / 60.0
    keep = [tracemalloc.Filter(False, tracemalloc.__file__)]
    first, last = first.filter_traces(keep), last.filter_traces(keep)
    total0 = sum(s.size for s in first.statistics("filename")) / 2**20
    total1 = sum(s.size for s in last.statistics("filename")) / 2**20
    print(f"{n} requests over {minutes:.1f} min after a {args.warmup:g} s warm-up")
    print(f"RSS {rss0:.0f} -> {rss1:.0f} MB ({(rss1 - rss0) / minutes:+.2f} MB/min); "
          f"traced {total0:.1f} -> {total1:.1f} MB ({(total1 - total0) / minutes:+.2f} MB/min)")
    print(f"SQLite heap {sq0:.1f} -> {sq1:.1f} MB")
    print(f"traced peak {peak / 2**20:.1f} MB (transient: what the allocator may keep)")
    print(f"\nthe {args.top} sites that grew most (size diff, count diff):")
    for stat in last.compare_to(first, "traceback")[:args.top]:
        frames = [f"{Path(f.filename).name}:{f.lineno}" for f in stat.traceback][-4:]
        print(f"  {stat.size_diff / 1024:+9.1f} KiB {stat.count_diff:+7d}  {' <- '.join(frames)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
