"""The embedded 3D view is the arm (issue 36): viser's real client in the dashboard's iframe, at
1280×800 and 1600×900, its pixels followed as the arm bends and straightens, live and in
playback. At 1280 px viser's control panel and its "software rendering" notice covered all but
a corner of it (bending the arm changed 0.4 % of its pixels); in playback it went stale (the
iframe was moved into the playback panel, which reloads it). Writes softarm-3d-<width>-*.png
into SHOT_DIR to look at.

Each wait is on a condition (the pixels, the caption), never a fixed sleep; the share of pixels
that must change is far below what a bend changes (~5 %) and far above the noise of the estimate
at rest (< 0.4 %)."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from tests.helpers.browser_harness import SHOT_DIR, Server, open_page

pytestmark = pytest.mark.browser

SIZES = [(1280, 800), (1600, 900)]
MOVED = 0.015  # share of the view's pixels a bend from 0 to 20 kPa must change
STILL = 0.008  # and the most a straight arm may differ from another straight arm
WAIT_S = 120.0  # software WebGL on a loaded 2-core box


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("3d-view-server"))
    try:
        srv.wait_healthy()
        trial = srv.request("POST", "/api/trials", {
            "name": "bend", "target": {"from_pressure_kpa": [20, 0]}, "timeout_s": 20})
        deadline = time.monotonic() + 60
        while srv.request("GET", f"/api/trials/{trial['id']}")["status"] == "running":
            assert time.monotonic() < deadline, "the trial did not end"
            time.sleep(0.2)
        srv.trial_id = trial["id"]
        yield srv
    finally:
        srv.stop()


@pytest.fixture(params=SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def view(request, browser, server):
    width, height = request.param
    context, pg = open_page(browser, server, real_viser=True)
    # Software WebGL beside a loaded box: a plain bounding_box once waited past Playwright's
    # 30 s default for the page's main thread (load 17-28, 3 of 4 cases).
    pg.set_default_timeout(WAIT_S * 1000)
    pg.set_viewport_size({"width": width, "height": height})
    pg.frame_locator("#viser").locator("canvas").first.wait_for(state="attached",
                                                                 timeout=WAIT_S * 1000)
    pg.width = width
    yield pg
    if server.request("GET", "/api/viz/playback").get("mode") != "live":
        server.request("DELETE", "/api/viz/playback")
    context.close()


def _pixels(locator) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(locator.screenshot(timeout=WAIT_S * 1000)))
                      .convert("L"), dtype=float)


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """The share of pixels that differ visibly (by more than 30 of 255 in grey)."""
    return float((np.abs(a - b) > 30).mean())


def _wait_pixels(locator, ok, what: str) -> np.ndarray:
    """Screenshots of ``locator`` until ``ok(pixels)``: viser draws when its message arrives."""
    deadline = time.monotonic() + WAIT_S
    seen = []
    while True:
        px = _pixels(locator)
        verdict, value = ok(px)
        seen.append(round(value, 4))
        if verdict:
            return px
        assert time.monotonic() < deadline, f"{what}: changed shares seen {seen[-8:]}"


def _at(server: Server, p1: float) -> None:
    server.request("POST", "/api/pressure", {"pressure_kpa": [p1, 0.0]})
    deadline = time.monotonic() + 60
    while abs(server.request("GET", "/api/state")["measured_kpa"][0] - p1) > 0.5:
        assert time.monotonic() < deadline, f"the board did not reach {p1} kPa"
        time.sleep(0.1)


def _scene_is_the_centre_of_viser(pg) -> None:
    """viser's chrome (its panel at the top right, its notices at the top left) lies in the
    iframe's cropped margins: the iframe is wider than the visible scene on both sides."""
    scene = pg.locator("#viser-scene").bounding_box()
    frame = pg.locator("#viser").bounding_box()
    assert frame["x"] <= scene["x"] - 340 and \
        frame["x"] + frame["width"] >= scene["x"] + scene["width"] + 340, (scene, frame)
    assert abs((frame["x"] + frame["width"] / 2) - (scene["x"] + scene["width"] / 2)) < 2
    # viser's desktop layout (its phone layout opens the panel over the scene below 576 px).
    assert frame["width"] > 576


def test_the_live_view_follows_the_arm(view, server):
    scene = view.locator("#viser-scene")
    _scene_is_the_centre_of_viser(view)
    _at(server, 0.0)
    straight = _pixels(scene)
    _at(server, 20.0)
    bent = _wait_pixels(scene, lambda px: (_changed(px, straight) > MOVED,
                                           _changed(px, straight)),
                        f"the live 3D view at {view.width} px did not bend with the arm")
    view.locator("#viser-box").screenshot(path=str(SHOT_DIR / f"softarm-3d-{view.width}-live.png"))
    _at(server, 0.0)
    _wait_pixels(scene, lambda px: (_changed(px, bent) > MOVED and _changed(px, straight) < STILL,
                                    _changed(px, straight)),
                 f"the live 3D view at {view.width} px did not straighten with the arm")


def _seek(pg, t: float) -> None:
    pg.evaluate("(t) => window.softarm.trialView.seek(t)", t)
    pg.wait_for_function(f"document.querySelector('#tv-viz').textContent.includes('at {t:.2f} s')",
                         timeout=WAIT_S * 1000)


def test_the_playback_view_follows_the_scrubber(view, server):
    view.evaluate("window.viserLoads = 0; document.querySelector('#viser')"
                  ".addEventListener('load', () => { window.viserLoads += 1; })")
    _at(server, 0.0)
    view.evaluate(f"window.softarm.trialView.open({server.trial_id})")
    view.wait_for_function("document.querySelector('#panel-trialview')?.dataset.viz === 'docked'")
    _scene_is_the_centre_of_viser(view)
    scene = view.locator("#viser-scene")
    end = view.evaluate("window.softarm.trialView.duration")
    _seek(view, 0.0)
    # The trial's first instant is the hanging arm, as the live arm is now.
    first = _pixels(scene)
    _seek(view, end)
    late = _wait_pixels(scene, lambda px: (_changed(px, first) > MOVED, _changed(px, first)),
                        f"the 3D view at {view.width} px stayed put when scrubbed to {end:.2f} s")
    view.locator("#viser-box").screenshot(
        path=str(SHOT_DIR / f"softarm-3d-{view.width}-playback.png"))
    _seek(view, 0.0)
    _wait_pixels(scene, lambda px: (_changed(px, late) > MOVED and _changed(px, first) < STILL,
                                    _changed(px, first)),
                 f"the 3D view at {view.width} px did not go back to the start when scrubbed")
    # Laid over the playback's slot, never moved (a moved iframe reloads: that was the stale view).
    assert view.evaluate("window.viserLoads") == 0
    view.click("#tv-close")
    view.wait_for_function("document.querySelector('#panel-trialview').hidden")
