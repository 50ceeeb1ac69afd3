"""A tracking trial from the dashboard (issue 26), in Chromium: the Target panel's Follow tab
(two shapes and a frequency) starts a trial whose target moves in the live θ chart and in the
snapshot viser draws; the history shows its summary, the playback its moving target; a bad
frequency is said next to its field. Writes softarm-tracking.png into SHOT_DIR (browser_harness)
with the real 3D view, mid-swing, to look at."""

from __future__ import annotations

import pytest

from tests.helpers.browser_harness import (
    SHOT_DIR,
    VIEWPORT,
    VISER_STAND_IN,
    Server,
)

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "softarm-tracking.png"


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("tracking-server"))
    try:
        srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


def _follow(page, frequency: str, duration: str) -> None:
    page.click(".tab[data-tab=follow]")
    page.check("input[name=follow-kind][value=periodic]")
    shapes = page.locator(".follow-shape")
    assert shapes.count() == 2
    shapes.nth(0).fill("10, 0")
    shapes.nth(1).fill("0, 10")
    page.fill("#follow-frequency", frequency)
    page.fill("#follow-duration", duration)
    page.fill("#trial-name", "swing")


def test_a_bad_frequency_is_said_at_its_field_and_starts_nothing(page, server):
    before = server.request("GET", "/api/trials")
    _follow(page, "0", "10")
    page.click("#trial-start")
    slot = page.locator("[data-tab-body=follow] .field-msg[data-field=frequency_hz]")
    page.wait_for_function("document.querySelector('[data-tab-body=follow] "
                           ".field-msg[data-field=frequency_hz]').textContent !== ''")
    # The schema's minimum: half a cycle in the longest duration (issue 35).
    assert "greater than or equal to" in slot.inner_text()
    assert server.request("GET", "/api/trials") == before
    assert page.locator("#target-set").is_disabled()  # a moving target is not "set"


def test_a_tracking_trial_from_the_dashboard_shows_a_target_that_moves(page, server):
    page.errors.clear()  # the refused start before logged its 422
    # 0.2 Hz: the shapes swap every 2.5 s; 15 s leaves time for the real 3D view to load
    # for the picture while the target still moves.
    _follow(page, "0.2", "15")
    assert "follow" in page.locator("#trial-target").inner_text()
    seen = page.evaluate("window.softarm.events.length")
    page.click("#trial-start")
    page.wait_for_function(f"window.softarm.events.slice({seen})"
                           ".some(e => e.event === 'trial_started')", timeout=20000)
    trial_id = page.evaluate(f"window.softarm.events.slice({seen})"
                             ".find(e => e.event === 'trial_started').trial_id")
    # The live snapshot's target (what the θ chart and viser draw) swings: the tip's target
    # angle crosses from one side to the other while the trial runs.
    page.evaluate("""() => { window.tipSeen = [];
        window.tipTimer = setInterval(() => { const s = window.softarm.snapshot;
          const c = window.softarm.charts.latestTheta.target;
          if (s && s.trial && s.target_markers_rad)
            window.tipSeen.push([s.target_markers_rad[9], c[9]]);
        }, 50); }""")
    page.wait_for_function("""() => { const v = window.tipSeen.map(p => p[0]);
        return v.length > 5 && Math.max(...v) > 1 && Math.min(...v) < -1; }""", timeout=30000)
    # The θ chart draws the same moving target.
    chart = page.evaluate("window.tipSeen.map(p => p[1])")
    assert max(chart) > 1 and min(chart) < -1, chart

    # The picture: the real 3D view, mid-swing.
    page.context.unroute(f"http://127.0.0.1:{server.viser_port}/**")
    page.evaluate("window.softarm.reloadViser()")
    try:
        page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=15000)
        page.frame_locator("#viser").locator(".mantine-Notification-closeButton").first.click(
            timeout=3000)
    except Exception:  # noqa: BLE001 - viser's markup is not ours; the picture is still fine
        pass
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    height = page.evaluate("document.documentElement.scrollHeight")
    page.set_viewport_size({"width": VIEWPORT["width"], "height": height})
    page.screenshot(path=str(SCREENSHOT))
    page.set_viewport_size(VIEWPORT)
    page.context.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.fulfill(
        status=200, content_type="text/html", body=VISER_STAND_IN))
    page.evaluate("clearInterval(window.tipTimer)")

    page.wait_for_function(f"document.querySelector('#trial-msg').textContent"
                           f".includes('#{trial_id} completed')", timeout=120000)
    trial = server.request("GET", f"/api/trials/{trial_id}")
    assert trial["status"] == "completed" and trial["tracking"]["worst_error"] is not None

    # The history row says how well it followed.
    page.evaluate("window.softarm.history.load()")
    row = page.locator(f"#hist-table tbody tr[data-id='{trial_id}']")
    row.wait_for(timeout=10000)
    assert "RMS" in row.locator(".tracking").inner_text()

    # The playback: the θ plot's target and the 3D view's ghost move with the instant.
    row.locator(".view").click()
    page.wait_for_function(f"document.querySelector('#panel-trialview').dataset.trial === "
                           f"'{trial_id}' && window.softarm.trialView.samples.length > 0")
    targets = page.evaluate("""() => { const v = window.softarm.trialView;
        const at = (t) => v.samples.filter(s => s.t_s <= t).pop().target_markers_rad[9];
        return [at(0.2), at(2.5)]; }""")
    assert targets[0] > 1 and targets[1] < -1, targets
    shown = []
    for t in (0.2, 2.5):
        page.evaluate("""(t) => { const s = document.querySelector('#tv-scrub');
            s.value = String(t); s.dispatchEvent(new Event('input')); }""", t)
        page.wait_for_function("() => { const v = window.softarm.trialView;"
                               " return !v.viz.busy && v.viz.want === null; }", timeout=10000)
        shown.append(server.request("GET", "/api/viz/playback")["target_markers_rad"][9])
    assert shown[0] > 1 and shown[1] < -1, shown
    page.click("#tv-close")
    assert page.errors == [], "\n".join(page.errors)


def test_a_sequence_with_and_back_from_the_follow_tab(page, server):
    page.errors.clear()
    page.click(".tab[data-tab=follow]")
    page.check("input[name=follow-kind][value=sequence]")
    assert page.locator("#follow-add").is_visible() and page.locator("#follow-hold").is_visible()
    assert not page.locator("#follow-frequency").is_visible()
    page.click("#follow-add")
    shapes = page.locator(".follow-shape")
    assert shapes.count() == 3
    page.click("#follow-remove")
    assert shapes.count() == 2
    shapes.nth(0).fill("10, 0")
    shapes.nth(1).fill("0, 10")
    page.fill("#follow-hold", "0.3")
    page.fill("#follow-transition", "1")
    page.fill("#follow-duration", "")  # one pass
    page.check("#follow-and-back")
    page.fill("#trial-name", "walk")
    assert "and back" in page.locator("#trial-target").inner_text()
    seen = page.evaluate("window.softarm.events.length")
    page.click("#trial-start")
    page.wait_for_function(f"window.softarm.events.slice({seen})"
                           ".some(e => e.event === 'trial_completed')", timeout=60000)
    trial_id = page.evaluate(f"window.softarm.events.slice({seen})"
                             ".find(e => e.event === 'trial_completed').trial_id")
    trial = server.request("GET", f"/api/trials/{trial_id}")
    assert trial["target"]["kind"] == "sequence" and trial["target"]["and_back"] is True
    assert [t["pressure_kpa"] for t in trial["target"]["targets"]] == [[10, 0], [0, 10], [10, 0]]
    assert trial["timeout_s"] == pytest.approx(3 * 0.3 + 2 * 1.0)
    assert page.errors == [], "\n".join(page.errors)
