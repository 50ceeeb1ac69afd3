"""The dashboard on a 3D rig (issue 38): `softarm serve --rig rigs/sim_ring3.toml` (three
muscles at 90/210/330 deg around the rod) in headless Chromium, as the other browser tests run
it (tests/helpers/browser_harness.py).

A bend target (direction, magnitude) is set and a trial toward it converges; a magnitude past
the muscles' limit shows the server's words and starts nothing; the error per bending plane and
the top view follow the snapshots; what is planar-only is disabled with its reason; and the
planar rig shows none of it.

The converging trial also takes the 3D dashboard's picture: into a temporary file, or into
docs/img/dashboard_3d.png when SOFTARM_SCREENSHOT_3D=docs/img/dashboard_3d.png (or another
path) is set, so a test run leaves the tracked picture alone.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import pytest

from tests.helpers.browser_harness import (
    ROOT,
    SHOT_DIR,
    VIEWPORT,
    VISER_STAND_IN,
    Server,
    open_page,
)

pytestmark = pytest.mark.browser

RING3 = ROOT / "rigs" / "sim_ring3.toml"
PICTURE = bool(os.environ.get("SOFTARM_SCREENSHOT_3D"))
SCREENSHOT = Path(os.environ.get("SOFTARM_SCREENSHOT_3D")
                  or SHOT_DIR / "softarm-dashboard-3d.png")
if not SCREENSHOT.is_absolute():
    SCREENSHOT = ROOT / SCREENSHOT


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("browser-3d"), rig=RING3)
    try:
        srv.health = srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


def _wait_3d(page) -> None:
    page.wait_for_function("window.softarm.rig3d === true", timeout=20000)


def _settle_at_rest(server: Server) -> None:
    """Idle, vented and hanging still: a trial starts from the straight rod."""
    if server.request("GET", "/api/state")["state"] in ("fault", "estop"):
        server.request("POST", "/api/resume")
    server.request("POST", "/api/pressure", {"pressure_kpa": [0.0, 0.0, 0.0]})
    deadline = time.monotonic() + 30
    while True:
        s = server.request("GET", "/api/state")
        if s["state"] == "idle" and not s["trial"] and max(s["measured_kpa"]) < 0.3:
            break
        assert time.monotonic() < deadline, f"the arm did not come to rest: {s}"
        time.sleep(0.1)
    server.wait_still(timeout_s=30)


def _tidy_viser(page) -> None:
    """Best effort, for the picture only: dismiss viser's software-WebGL notice."""
    try:
        page.frame_locator("#viser").locator(".mantine-Notification-closeButton").first.click(
            timeout=5000)
    except Exception:  # noqa: BLE001 - viser's markup is not ours; the picture is still fine
        pass


def _fill_bend(page, direction: float, magnitude: float) -> None:
    page.click(".tab[data-tab=bend]")
    page.fill("#bend-dir-1", str(direction))
    page.fill("#bend-mag-1", str(magnitude))


def _trial_bodies(page) -> list:
    return page.evaluate("window.__trialBodies || []")


def _record_trial_posts(page) -> None:
    """Every POST /api/trials body the page sends, kept on the page (window.__trialBodies)."""
    page.evaluate("""() => {
      if (window.__trialBodies) return;
      window.__trialBodies = [];
      const real = window.fetch;
      window.fetch = (url, init) => {
        if (String(url).endsWith('/api/trials') && init && init.method === 'POST')
          window.__trialBodies.push(JSON.parse(init.body));
        return real(url, init);
      };
    }""")


def test_a_3d_rig_gets_its_controls_and_the_planar_ones_say_why(page, server):
    assert server.health["n_muscles"] == 3
    _wait_3d(page)
    # The Bend tab is offered and chosen; Marker angles and Follow are disabled, with a reason.
    assert page.locator(".tab[data-tab=bend]").is_visible()
    assert page.locator(".tab.active").inner_text() == "Bend"
    for tab in ("markers", "follow"):
        el = page.locator(f".tab[data-tab={tab}]")
        assert el.is_disabled(), tab
        assert "planar rigs only" in el.get_attribute("title")
    assert page.locator("#planar-only-target").is_visible()
    assert "planar rigs" in page.locator("#planar-only-target").inner_text()
    # One bend per section (ring3: one), its compass and the limit toward the chosen direction.
    assert page.locator(".bend-section").count() == 1
    page.fill("#bend-dir-1", "90")
    assert page.locator(".bend-limit").inner_text() == "at most 30.0 kPa toward 90°"
    page.fill("#bend-dir-1", "120")  # between muscle 1 (90) and 2 (210): 1.15 of it on muscle 1
    assert page.locator(".bend-limit").inner_text() == "at most 26.0 kPa toward 120°"
    # The compass's click sets the direction: below the centre is +y, muscle 1's 90 deg.
    compass = page.locator(".bend-compass")
    compass.scroll_into_view_if_needed()
    box = compass.bounding_box()
    compass.click(position={"x": box["width"] / 2, "y": box["height"] * 0.9})
    assert page.input_value("#bend-dir-1") == "90"
    # Calibration and the planar controllers are not offered.
    assert page.locator("#calibrate-link").is_hidden()
    assert "planar rigs only" in page.locator("#calibrate-off").inner_text()
    page.wait_for_function("document.querySelectorAll('#trial-controller option').length > 2",
                           timeout=10000)
    options = page.eval_on_selector_all(
        "#trial-controller option", "os => os.map(o => [o.value, o.disabled])")
    assert dict(options)["paper-p"] is True and dict(options)["paper3d"] is False, options
    assert "3D" in page.locator("#trial-controller option[value='']").inner_text()
    # Both cameras, labelled, the box in the frame's shape (no letterbox).
    page.wait_for_function("window.softarm.camera.total > 0", timeout=15000)
    assert page.locator(".cam-label").all_inner_texts() == ["camera 1", "camera 2"]
    shape = page.evaluate("""() => { const c = window.softarm.camera;
      const b = document.querySelector('#camera').parentElement;
      return [c.naturalWidth, c.naturalHeight, b.clientWidth, b.clientHeight]; }""")
    assert shape[:2] == [2560, 720]
    assert shape[2] / shape[3] == pytest.approx(2560 / 720, rel=0.03), shape
    left = page.eval_on_selector_all(".cam-label", "ls => ls.map(l => l.offsetLeft)")
    assert left[1] == pytest.approx(shape[2] / 2 + 4, abs=2), left
    assert page.locator("#panel-shape3d").is_visible()
    assert page.errors == [], "\n".join(page.errors)


def test_an_over_limit_magnitude_shows_the_servers_message_and_starts_nothing(page, server):
    _wait_3d(page)
    n_before = len(server.request("GET", "/api/trials"))
    seen = page.evaluate("window.softarm.events.length")
    _fill_bend(page, 120, 28)
    page.click("#trial-start")
    msg = page.locator(".bend-msg")
    page.wait_for_function(
        "document.querySelector('.bend-msg').textContent.includes('at most')", timeout=10000)
    assert "at most 26 kPa that way" in msg.inner_text()
    assert "invalid" in page.locator("#bend-mag-1").get_attribute("class").split()
    assert "not started" in page.locator("#trial-msg").inner_text()
    # Set target: the same words, and the live target is left as it was.
    live = server.request("GET", "/api/target")
    page.click("#target-set")
    page.wait_for_function(
        "document.querySelector('#target-msg').textContent.includes('not set')", timeout=10000)
    assert "at most 26 kPa that way" in msg.inner_text()
    assert server.request("GET", "/api/target") == live
    page.wait_for_timeout(500)
    assert not any(e["event"] == "trial_started"
                   for e in page.evaluate(f"window.softarm.events.slice({seen})"))
    assert len(server.request("GET", "/api/trials")) == n_before


def test_a_bend_target_trial_converges_and_the_3d_panels_follow(page, server):
    _wait_3d(page)
    page.errors.clear()  # the refusals above were meant
    _settle_at_rest(server)
    _record_trial_posts(page)
    # Toward muscle 1 (90 deg, +y), as tests/server/test_server3d.py: all of it on muscle 1.
    # (Toward 150 deg, between muscles 1 and 2, the in-process sim's camera 2 lost sight of
    # four markers and the trial aborted: a vision matter, not this page's.)
    _fill_bend(page, 90, 1.5)
    page.click("#target-set")
    page.wait_for_function(
        "/target set/.test(document.querySelector('#target-msg').textContent"
        " + document.querySelector('#target-warn').textContent)", timeout=15000)
    live = server.request("GET", "/api/target")
    assert live["source"] == "direction" and live["pressure_kpa"] == [1.5, 0.0, 0.0], live
    if PICTURE:  # viser's real 3D view for the tracked picture only (software WebGL is costly)
        page.context.unroute(f"http://127.0.0.1:{server.viser_port}/**")
        page.evaluate("window.softarm.reloadViser()")
        page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=20000)
        _tidy_viser(page)
    page.fill("#trial-name", "browser-bend-90")
    page.fill("#trial-timeout", "60")
    seen = page.evaluate("window.softarm.events.length")
    page.click("#trial-start")
    started = f"window.softarm.events.slice({seen}).find(e => e.event === 'trial_started')"
    page.wait_for_function(f"!!{started}", timeout=15000)
    trial_id = page.evaluate(f"{started}.trial_id")
    body = _trial_bodies(page)[-1]
    assert body["target"] == {"bends": [{"direction_deg": 90, "magnitude_kpa": 1.5}]}, body
    # Mid-trial: the error per plane and the top view come from the snapshots.
    page.wait_for_function("window.softarm.shape3d.t.length > 20 && window.softarm.snapshot"
                           " && window.softarm.snapshot.trial", timeout=15000)
    now = page.evaluate("""() => { const s = window.softarm.snapshot, p = window.softarm.shape3d;
      return { axes: s.error_axes_rad, norm: s.error_norm,
               cols: p.cols.map(c => c[c.length - 1]), shown: p.root.dataset.errorAxes,
               text: document.querySelector('#error-axes-now').textContent }; }""")
    assert len(now["axes"]) == 3 and now["cols"][:3] == now["axes"], now
    assert now["cols"][3] == now["norm"]
    assert now["shown"] == ",".join(str(v) for v in now["axes"])
    assert "bend axis 1" in now["text"] and "twist" in now["text"]
    page.wait_for_timeout(400)
    planes = page.evaluate("window.softarm.shape3d.chart.data.slice(1, 4)"
                           ".map(c => c.filter(v => v !== null).length)")
    assert min(planes) > 5, planes
    drawn = int(page.locator("#view-top").get_attribute("data-drawn"))
    page.wait_for_timeout(1000)  # the rod partway bent, for the picture
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    # A viewport as tall as the page: full_page scrolling would paint the sticky bar mid-page.
    page.set_viewport_size({"width": VIEWPORT["width"],
                            "height": page.evaluate("document.documentElement.scrollHeight")})
    page.screenshot(path=str(SCREENSHOT))
    page.set_viewport_size(VIEWPORT)
    assert SCREENSHOT.stat().st_size > 50_000
    if PICTURE:
        page.context.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.fulfill(
            status=200, content_type="text/html", body=VISER_STAND_IN))
    assert int(page.locator("#view-top").get_attribute("data-drawn")) > drawn
    page.wait_for_function(
        "window.softarm.events.some(e => e.event === 'trial_converged'"
        f" && e.trial_id === {trial_id})", timeout=90000)
    trial = server.request("GET", f"/api/trials/{trial_id}")
    assert trial["status"] == "converged", trial
    target = trial["target"]
    assert target["source"] == "direction", target
    assert target["bends"] == [{"direction_deg": 90.0, "magnitude_kpa": 1.5}]
    # The top view: the target's tip toward 90 deg (+y), the estimate's beside it.
    page.wait_for_timeout(400)
    got = page.evaluate("""() => { const s = window.softarm.snapshot;
      const r = window.softarm.shape3d.root;
      return { tip: r.dataset.tip.split(',').map(Number),
               ttip: r.dataset.targetTip.split(',').map(Number),
               snap: s.points3d_m[s.points3d_m.length - 1],
               snapT: s.target_points3d_m[s.target_points3d_m.length - 1],
               info: document.querySelector('#view-top-info').textContent }; }""")
    assert got["ttip"] == got["snapT"]
    assert math.dist(got["tip"], got["snap"]) < 0.01, got
    assert math.degrees(math.atan2(got["ttip"][1], got["ttip"][0])) == pytest.approx(90, abs=1)
    assert math.hypot(got["ttip"][0], got["ttip"][1]) > 0.05, got
    assert "toward 90°" in got["info"].split("target")[1], got["info"]
    assert page.errors == [], "\n".join(page.errors)


def test_the_planar_rig_shows_no_3d_controls(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("browser-3d-planar"))
    try:
        srv.wait_healthy()
        context, pg = open_page(browser, srv)
        try:
            pg.wait_for_function("window.softarm.camera.total > 0", timeout=15000)
            pg.wait_for_timeout(1500)  # several snapshots: none turns the 3D view on
            assert pg.evaluate("window.softarm.rig3d") is False
            assert "points3d_m" not in pg.evaluate("window.softarm.snapshot")
            assert pg.locator(".tab[data-tab=bend]").is_hidden()
            assert pg.locator("#panel-shape3d").is_hidden()
            assert pg.locator("#cam-labels").is_hidden()
            assert pg.locator("#planar-only-target").is_hidden()
            assert pg.locator("#calibrate-off").is_hidden()
            assert pg.locator("#calibrate-link").is_visible()
            for tab in ("markers", "follow"):
                assert pg.locator(f".tab[data-tab={tab}]").is_enabled()
            assert pg.locator(".tab.active").inner_text() == "From pressure"
            assert pg.evaluate("document.querySelector('.camera-box').clientHeight") == 250
            pg.wait_for_function(
                "document.querySelectorAll('#trial-controller option').length > 2",
                timeout=10000)
            assert pg.eval_on_selector_all(
                "#trial-controller option", "os => os.filter(o => o.disabled).map(o => o.value)"
            ) == []
            assert pg.locator("#trial-controller option[value='']").inner_text() == \
                "paper's QP (Controller panel)"
            assert pg.errors == [], "\n".join(pg.errors)
        finally:
            context.close()
    finally:
        srv.stop()
