"""How much of the embedded 3D view changes when the arm bends (issue 36): the dashboard at
1280×800 in headless Chromium with viser's real client, the board at 20 kPa then 0 kPa, the
share of the view's pixels that differ from the hanging arm; also after a bend made while the
view was scrolled out of sight (the live-staleness suspect). Before the fix viser's panel and
notice covered the view at 1280 px and a bend changed 0.4 % of it.

    .venv/bin/python bench/bench_3d_view.py [--twin] [--width 1280]

Results: bench/README.md, issue 36.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    import numpy as np
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from tests.helpers.browser_harness import CHROMIUM_ARGS, TOKEN, Server

    ap = argparse.ArgumentParser()
    ap.add_argument("--twin", action="store_true", help="the twin process (default in-process)")
    ap.add_argument("--width", type=int, default=1280)
    a = ap.parse_args()
    env = {"SOFTARM_RT_PRIORITY": "0", "SOFTARM_TWIN": "true" if a.twin else "false"}
    srv = Server(Path(tempfile.mkdtemp()), env=env)
    srv.wait_healthy()
    t0 = time.monotonic()

    def log(*what) -> None:
        print(f"[{time.monotonic() - t0:6.1f} s, load {os.getloadavg()[0]:.0f}]", *what,
              flush=True)

    def pixels(loc):
        shot = loc.screenshot(timeout=120000)
        return np.asarray(Image.open(io.BytesIO(shot)).convert("L"), float)

    def changed(x, y) -> float:
        return round(float((np.abs(x - y) > 30).mean()), 4)

    def at(p: float) -> None:
        srv.request("POST", "/api/pressure", {"pressure_kpa": [p, 0.0]})
        while abs(srv.request("GET", "/api/state")["measured_kpa"][0] - p) > 0.5:
            time.sleep(0.2)
        time.sleep(3)

    pw = sync_playwright().start()
    browser = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True,
                                 args=CHROMIUM_ARGS)
    try:
        pg = browser.new_context(viewport={"width": a.width, "height": 800}).new_page()
        pg.goto(f"{srv.base}/?token={TOKEN}")
        pg.wait_for_function("window.softarm && window.softarm.connection === 'connected'",
                             timeout=120000)
        pg.frame_locator("#viser").locator("canvas").first.wait_for(state="attached",
                                                                     timeout=120000)
        time.sleep(3)
        scene = pg.locator("#viser-scene")
        straight = pixels(scene)
        for _ in range(2):
            at(20)
            log("in view, at 20 kPa: changed", changed(pixels(scene), straight))
            at(0)
            log("in view, at 0 kPa: changed", changed(pixels(scene), straight))
            pg.evaluate("window.scrollTo(0, document.body.scrollHeight)")
            at(20)
            pg.evaluate("window.scrollTo(0, 0)")
            time.sleep(2)
            log("bent while scrolled away, back in view: changed",
                [changed(pixels(scene), straight) for _ in range(3)])
            at(0)
    finally:
        browser.close()
        pw.stop()
        srv.stop()


if __name__ == "__main__":
    main()
