"""Six 30 s trials compared (issue 39), measured: recorded on the in-process sim (lock-step at
``--speed``, the vision estimate, so every frame is kept), then
- the automatic alignment's recovery of a known shift: a copy of trial 2 whose record starts
  0.713 s before its arm moved, aligned against trial 1 beside trial 2 itself (the difference
  of the two shifts against 0.713 s; one control period is 33.3 ms);
- GET /api/compare for the six (start and auto), its CSV and its MCAP: time and size;
- the comparison page in Chromium (1280x800): after each of ``--scrubs`` scrubs, the time
  until all six frames, all six rods and the three plot cursors show the new instant.

    .venv/bin/python bench/bench_compare.py [--seconds 30] [--speed 3 | --speed 0] [--scrubs 12]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.helpers.server_harness import TOKEN, LiveServer  # noqa: E402
from tests.server.test_compare import _late_copy, _rest  # noqa: E402

SCRUB_JS = """async (T) => {
  const t0 = performance.now();
  const s = document.querySelector('#cmp-scrub');
  s.value = String(T); s.dispatchEvent(new Event('input'));
  const want = window.softarm.views.map((v) =>
      Math.min(Math.max(T + v.shift, 0), v.trial.duration_s));
  const done = () => window.softarm.views.every((v, i) =>
      (!v.img || (!v.frame.busy && v.img.dataset.n === String(v.frame.want)))
      && !v.ghost.busy && v.ghost.want === null && v.ghost.shown
      && Math.abs(v.ghost.shown.t_s - Number(want[i].toFixed(4))) < 1e-3)
    && ['#cmp-plot-error', '#cmp-plot-pressure', '#cmp-plot-theta'].every((p) =>
      Number(document.querySelector(p).dataset.cursorT) === window.softarm.T);
  await new Promise((resolve) => {
    const check = () => (done() ? resolve() : requestAnimationFrame(check));
    check();
  });
  return performance.now() - t0;
}"""


def timed(fn, n=3):
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        r = fn()
        out.append(time.perf_counter() - t0)
    return r, statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--speed", type=float, default=3.0)
    ap.add_argument("--scrubs", type=int, default=12)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()}")
    # --speed: the in-process sim, lock-step, faster than real time (its vision loop then runs
    # in the web process, beside the requests measured); 0: the default path (the twin and
    # the loop process, real time).
    extra = dict(twin=False, sim_speed=args.speed) if args.speed > 0 else {}
    with LiveServer(Path(tempfile.mkdtemp()), state_source="vision", **extra) as srv:
        import httpx

        srv.http.timeout = httpx.Timeout(300.0)  # a loaded box: slow, not wrong
        ids = []
        t0 = time.monotonic()
        for p1, gain in ((8, 1e5), (8, 5e4), (12, 1e5), (12, 5e4), (16, 1e5), (16, 5e4)):
            tid = srv.start_trial(name=f"{p1} kPa {gain:g}", target={"from_pressure_kpa": [p1, 0]},
                                  controller={"stop_error": 1e-6, "gain_lower_bound": gain},
                                  timeout_s=args.seconds)
            srv.wait_trial_end(tid, timeout_s=20 * args.seconds)
            ids.append(tid)
            _rest(srv)
        srv.lab.recorder.flush()
        srv.lab.frames.flush()
        print(f"recorded {len(ids)} trials of {args.seconds:g} s in "
              f"{time.monotonic() - t0:.0f} s wall; samples "
              f"{[srv.trial(i)['samples_count'] for i in ids]}")
        late = _late_copy(srv, ids[1], 0.713)
        pair = srv.http.get("/api/compare", params={"ids": f"{ids[0]},{ids[1]},{late}",
                                                    "align": "auto"}).json()
        s = {x["id"]: x for x in pair["align"]["shifts"]}
        err = s[late]["shift_s"] - s[ids[1]]["shift_s"] - 0.713
        print(f"auto: trial {ids[1]} vs {ids[0]} shift {s[ids[1]]['shift_s']:+.4f} s, its copy "
              f"started 0.713 s late {s[late]['shift_s']:+.4f} s: recovered 0.713 s "
              f"{err * 1e3:+.1f} ms off (one period 33.3 ms); rms {s[late]['rms_rad']:.4f} "
              f"rad vs {s[late]['rms_at_zero_rad']:.4f} unshifted")
        q = ",".join(map(str, ids))
        for align in ("start", "auto"):
            r, dt = timed(lambda align=align: srv.http.get("/api/compare",
                                                           params={"ids": q, "align": align}))
            assert r.status_code == 200, r.text
            print(f"GET /api/compare six trials align={align}: {dt * 1e3:.0f} ms (median of "
                  f"3), {len(r.content) / 1e6:.2f} MB JSON")
        r, dt = timed(lambda: srv.http.get("/api/compare", params={"ids": q, "format": "csv"}))
        print(f"CSV: {dt * 1e3:.0f} ms, {len(r.content) / 1e6:.2f} MB, "
              f"{r.text.count(chr(10))} lines")
        r, dt = timed(lambda: srv.http.get("/api/compare/export.mcap", params={"ids": q},
                                           timeout=300), n=1)
        print(f"MCAP: {dt:.1f} s, {len(r.content) / 1e6:.1f} MB")

        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True,
                                         args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            t0 = time.perf_counter()
            page.goto(f"{srv.base}/static/compare.html?ids={q}&align=auto&token={TOKEN}")
            page.wait_for_function("document.querySelector('#compare').dataset.state === "
                                   "'ready'", timeout=120000)
            print(f"page: ready in {time.perf_counter() - t0:.1f} s")
            tmax = page.evaluate("window.softarm.tMax")
            page.evaluate(SCRUB_JS, 0.5)  # warm: every trial's timeline read once
            for overlay in (True, False):
                page.set_checked("#cmp-overlay", overlay)
                times = []
                for i in range(args.scrubs):
                    T = (i + 1) * tmax / (args.scrubs + 1)
                    times.append(page.evaluate(SCRUB_JS, T))
                    time.sleep(0.3)
                times.sort()
                print(f"scrub → all 6 frames ({'detections drawn' if overlay else 'raw'}), 6 "
                      f"rods, 3 cursors: median {statistics.median(times):.0f} ms, p90 "
                      f"{times[int(0.9 * (len(times) - 1))]:.0f} ms, max {times[-1]:.0f} ms over "
                      f"{len(times)} scrubs (aim: within 100 ms; load "
                      f"{os.getloadavg()[0]:.1f})")
            page.screenshot(path="/tmp/softarm-compare-six.png", full_page=True)
            browser.close()
        # What the page waits for, one request at a time from here (no browser).
        frames = srv.http.get(f"/api/trials/{ids[0]}/frames").json()["frames"]
        at = ",".join(f"{i}:12.5" for i in ids)
        for what, path in (("a frame, detections drawn", f"/api/trials/{ids[0]}/frames/"
                            f"{frames[len(frames) // 2]['n']}.jpg"),
                           ("a frame, raw", f"/api/trials/{ids[0]}/frames/"
                            f"{frames[len(frames) // 2]['n']}.jpg?overlay=false"),
                           ("six rods (/api/compare/at)", f"/api/compare/at?at={at}")):
            times = []
            for _ in range(12):
                t0 = time.perf_counter()
                assert srv.http.get(path).status_code == 200
                times.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.1)
            times.sort()
            print(f"GET {what}: median {statistics.median(times):.0f} ms, max {times[-1]:.0f} ms "
                  f"(load {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
