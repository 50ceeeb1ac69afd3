"""The operator's dashboard in a real browser: Debian's Chromium, headless, driven by Playwright,
against `softarm serve` on the sim rig started as a subprocess (the real CLI, HTTP, websocket,
vision pipeline and viser).

Skips with a plain reason when Chromium is missing, unless SOFTARM_REQUIRE_BROWSER=1 (CI sets it),
in which case a missing browser fails the run. Never downloads a browser (`playwright install`).

The test that watches a converging trial also takes the README's picture: into a temporary file,
or into docs/img/dashboard.png when SOFTARM_SCREENSHOT=docs/img/dashboard.png (or another path) is
set, so `make test` leaves the tracked picture alone.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from tests.helpers.browser_harness import (
    ROOT,
    SHOT_DIR,
    TOKEN,
    VIEWPORT,
    VISER_STAND_IN,
    Server,
    new_context,
    open_page,
)

pytestmark = pytest.mark.browser

SCREENSHOT = Path(os.environ.get("SOFTARM_SCREENSHOT")
                  or SHOT_DIR / "softarm-dashboard.png")
if not SCREENSHOT.is_absolute():
    SCREENSHOT = ROOT / SCREENSHOT


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("browser-server"))
    try:
        srv.health = srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


def _converged(trial_id: int) -> str:
    return ("window.softarm.events.some(e => e.event === 'trial_converged'"
            f" && e.trial_id === {trial_id})")


@pytest.fixture()
def page(browser, server):
    """A fresh tab on the dashboard, with the token, connected; collects console errors."""
    context, pg = open_page(browser, server)
    yield pg
    context.close()


def _settle_at_rest(server: Server, page) -> None:
    """Idle, vented and hanging still, so a trial starts from the straight arm (read from the
    server: the page may lag when the machine is busy)."""
    if server.request("GET", "/api/state")["state"] in ("fault", "estop"):
        server.request("POST", "/api/resume")
    server.request("POST", "/api/pressure", {"pressure_kpa": [0.0, 0.0]})
    deadline = time.monotonic() + 20
    while True:
        s = server.request("GET", "/api/state")
        if s["state"] == "idle" and not s["trial"] and max(s["measured_kpa"]) < 0.3:
            break
        assert time.monotonic() < deadline, f"the arm did not come to rest: {s}"
        time.sleep(0.1)
    server.wait_still()  # the chain stops swinging


def _tidy_viser(page) -> None:
    """Best effort, for the picture only: dismiss viser's software-WebGL notice (headless
    Chromium renders without a GPU; a lab browser with a GPU never shows it)."""
    try:
        page.frame_locator("#viser").locator(".mantine-Notification-closeButton").first.click(
            timeout=5000)
    except Exception:  # noqa: BLE001 - viser's markup is not ours; the picture is still fine
        pass


def _run_trial_from_ui(page, name: str, p1: float = 20.0) -> int:
    """Fill the Target and Trial panels, press Start; the new trial's id (from its event)."""
    page.click(".tab[data-tab=pressure]")
    page.fill("#tp-p1", str(p1))
    page.fill("#tp-p2", "0")
    page.fill("#trial-name", name)
    page.fill("#trial-timeout", "30")
    seen = page.evaluate("window.softarm.events.length")
    page.click("#trial-start")
    started = (f"window.softarm.events.slice({seen})"
               ".find(e => e.event === 'trial_started')")
    page.wait_for_function(f"!!{started}", timeout=10000)
    return page.evaluate(f"{started}.trial_id")


def test_page_loads_without_console_errors(page, server):
    assert page.title().startswith("softarm")
    # Let the charts, camera polling, named targets, history and viser all run for a moment.
    page.wait_for_timeout(2500)
    assert page.evaluate("window.softarm.camera.total") > 0, "camera frames arrive"
    assert page.errors == [], "\n".join(page.errors)


def test_connects_with_token_and_shows_status(page, server):
    assert page.locator("#sb-conn-text").inner_text() == "connected"
    assert page.locator("#sb-rig").inner_text() == "sim · 2 muscles"
    assert page.locator("#sb-state").inner_text() in ("IDLE", "RUNNING")
    assert "Hz" in page.locator("#sb-loop").inner_text()
    assert "ms" in page.locator("#sb-step").inner_text()
    assert "?token=" not in page.url, "the token stays out of the address bar"
    # The token survives a reload through sessionStorage.
    page.reload()
    page.wait_for_function("window.softarm && window.softarm.connection === 'connected'",
                           timeout=15000)
    # The 3D view is embedded from the server's viser URL.
    assert str(server.viser_port) in page.locator("#viser").get_attribute("src")


def test_two_muscles_two_sliders_two_boxes_two_trace_pairs(page, server):
    """The paper's arm as it always was: P1/P2 boxes and sliders, four pressure traces."""
    names = [m["name"] for m in server.health.get("muscles", [])] or ["muscle1", "muscle2"]
    assert names == ["muscle1", "muscle2"]
    assert page.evaluate("window.softarm.muscles.map(m => m.name)") == names
    assert page.eval_on_selector_all("#ol-sliders input[type=range]", "els => els.map(e => e.id)"
                                     ) == ["ol-p1", "ol-p2"]
    assert page.eval_on_selector_all("#tp-inputs input", "els => els.map(e => e.id)"
                                     ) == ["tp-p1", "tp-p2"]
    assert [page.input_value("#tp-p1"), page.input_value("#tp-p2")] == ["20", "0"]
    assert page.locator("#ol-vent").inner_text() == "Vent (0, 0)"
    assert page.evaluate("window.softarm.charts.pressure.series.slice(1).map(s => s.label)") == \
        ["P1 muscle1", "P1 cmd", "P2 muscle2", "P2 cmd"]
    # The legend names each muscle once; the hint says dashed is commanded.
    assert [t.strip() for t in page.locator(
        "#chart-pressure .u-legend .u-series:not([hidden])").all_inner_texts()] == \
        ["P1 muscle1", "P2 muscle2"]
    assert page.evaluate("[...window.softarm.trialView.plots[1].chosen]") == \
        ["P1 cmd", "P1 meas", "P2 cmd", "P2 meas"]


def test_a_server_without_the_muscle_list_is_the_two_muscle_arm(browser, server):
    """/api/health before it listed `muscles`: two muscles named muscle1 and muscle2."""
    context = new_context(browser, server)

    def old_health(route):
        res = route.fetch()
        body = res.json()
        body.pop("muscles", None)
        body.pop("n_muscles", None)
        route.fulfill(response=res, json=body)

    context.route("**/api/health", old_health)
    pg = context.new_page()
    pg.goto(f"{server.base}/?token={TOKEN}")
    pg.wait_for_function("window.softarm && window.softarm.connection === 'connected'",
                         timeout=20000)
    assert pg.evaluate("window.softarm.muscles.map(m => m.name)") == ["muscle1", "muscle2"]
    assert pg.locator("#ol-sliders input[type=range]").count() == 2
    assert pg.locator("#ol-sliders .muscle-name").all_inner_texts() == ["muscle1", "muscle2"]
    context.close()


def test_no_token_asks_for_one(browser, server):
    context = new_context(browser, server)
    pg = context.new_page()
    pg.goto(server.base + "/")
    pg.wait_for_selector("#token-prompt:not([hidden])")
    assert pg.locator("#sb-conn-text").inner_text() == "no token"
    pg.fill("#token-input", "wrong-token-123")
    pg.click("#token-save")
    pg.wait_for_function("window.softarm.connection === 'unauthorized'", timeout=10000)
    pg.fill("#token-input", TOKEN)
    pg.click("#token-save")
    pg.wait_for_function("window.softarm.connection === 'connected'", timeout=10000)
    context.close()


def test_trial_from_20kpa_converges_in_the_plot_and_history(page, server):
    _settle_at_rest(server, page)
    trial_id = _run_trial_from_ui(page, "browser-20kpa")
    # The plotted error starts above the stopping line and falls below it.
    page.wait_for_function(_converged(trial_id), timeout=30000)
    plotted = page.evaluate("window.softarm.charts.plotted()")
    assert plotted["stop"] == pytest.approx(0.15)
    assert plotted["error"] < plotted["stop"], plotted
    trial = server.request("GET", f"/api/trials/{trial_id}")
    assert trial["status"] == "converged" and trial["final_error"] < 0.15
    row = page.locator(f"#hist-table tbody tr[data-id='{trial_id}']")
    row.wait_for(timeout=5000)
    # The history is reread on the trial's end event, which can reach the page after the
    # record answered "converged" above (a CI run read the row still "running"): wait for it.
    badge = f"#hist-table tbody tr[data-id='{trial_id}'] .badge"
    page.wait_for_function(
        f"document.querySelector(\"{badge}\")?.textContent.trim() === 'converged'",
        timeout=10000)
    assert row.locator(".badge").inner_text() == "converged"
    assert row.locator(".name").inner_text() == "browser-20kpa"
    # Opening it plots its samples.
    row.click()
    page.wait_for_selector("#chart-detail .uplot")
    assert f"#{trial_id}" in page.locator("#detail-title").inner_text()
    assert page.errors == [], "\n".join(page.errors)


def test_estop_vents_and_the_fault_shows_until_acknowledged(page, server):
    _settle_at_rest(server, page)
    # Open loop from the sliders, then the keyboard shortcut from inside a text field.
    page.locator("#ol-p1").fill("12")
    page.wait_for_function("window.softarm.snapshot.measured_kpa[0] > 6", timeout=10000)
    page.focus("#trial-name")
    page.keyboard.press("Escape")
    banner = page.locator("#fault-banner")
    banner.wait_for(state="visible", timeout=5000)
    assert "e-stop" in page.locator("#fault-reason").inner_text().lower()
    assert page.locator("#sb-state").inner_text() == "ESTOP"
    # Vented: commanded zero at once, the measured pressure follows.
    page.wait_for_function("(() => { const s = window.softarm.snapshot; return s.state === 'estop'"
                           " && Math.max(...s.command_kpa) === 0 && s.measured_kpa[0] < 1; })()",
                           timeout=10000)
    assert page.locator("#ol-p1").is_disabled()
    assert page.locator("#trial-start").is_disabled()
    page.wait_for_timeout(500)
    assert banner.is_visible(), "the fault stays up until acknowledged"
    # One click, answered on the page at once (issue 36: the first click seemed to do nothing):
    # the resume is held here until the page has said it is re-arming.
    held = []
    page.route("**/api/resume", lambda route: held.append(route))
    page.click("#fault-ack")
    page.wait_for_function("document.querySelector('#fault-ack-msg').textContent"
                           " === 're-arming…' && document.querySelector('#fault-ack').disabled")
    page.wait_for_function("window.softarmAcks.length === 1")
    assert len(held) == 1, "one click, one request"
    held[0].continue_()
    page.unroute("**/api/resume")
    banner.wait_for(state="hidden", timeout=5000)
    # The banner goes when a snapshot says the loop re-armed, which may come before the
    # resume's own answer: wait for the answer, then judge it.
    page.wait_for_function("window.softarmAcks[0].answered !== null", timeout=10000)
    acks = page.evaluate("window.softarmAcks")
    assert len(acks) == 1 and acks[0]["status"] == 200, acks
    page.wait_for_function("window.softarm.snapshot.state === 'idle'", timeout=5000)
    assert page.locator("#ol-p1").is_enabled()
    # The big button works as well as the shortcut.
    page.click("#estop")
    banner.wait_for(state="visible", timeout=5000)
    page.click("#fault-ack")
    banner.wait_for(state="hidden", timeout=5000)
    assert page.errors == [], "\n".join(page.errors)


def test_wrong_gain_shows_the_servers_message_next_to_the_field(page, server):
    status, body = server.error("PUT", "/api/controller", {"gain_lower_bound": -5})
    assert status == 422
    page.wait_for_function("document.querySelector('#ctl-gain').value !== ''")
    before = server.request("GET", "/api/controller")
    page.fill("#ctl-gain", "-5")
    page.click("#ctl-apply")
    msg = page.locator(".field-msg[data-field=gain_lower_bound]")
    msg.wait_for(state="visible", timeout=5000)
    page.wait_for_function(
        "document.querySelector('.field-msg[data-field=gain_lower_bound]').textContent !== ''")
    server_msgs = [e["message"] for e in body.get("errors", [])] or [body["detail"]]
    assert any(m in msg.inner_text() for m in server_msgs), (msg.inner_text(), body)
    assert "invalid" in page.locator("#ctl-gain").get_attribute("class")
    assert server.request("GET", "/api/controller") == before, "a refused update changes nothing"
    # A good value clears the message and is applied.
    page.fill("#ctl-gain", "2e5")
    page.click("#ctl-apply")
    page.wait_for_function("document.querySelector('#ctl-msg').textContent === 'applied'")
    assert msg.inner_text() == ""
    assert server.request("GET", "/api/controller")["gain_lower_bound"] == pytest.approx(2e5)
    server.request("PUT", "/api/controller", {"gain_lower_bound": before["gain_lower_bound"]})


def test_overlay_and_screenshot_during_a_converging_trial(page, server):
    """Converged 20 kPa trials overlaid with mean ± 1 std (the paper's Fig. 6), then the README's
    screenshot, with the real viser view, taken while one more trial converges."""
    ids = [t["id"] for t in server.request("GET", "/api/trials?status=converged&limit=2")]
    while len(ids) < 2:
        _settle_at_rest(server, page)
        ids.append(_run_trial_from_ui(page, f"fig6-20kpa-{len(ids) + 1}"))
        page.wait_for_function(_converged(ids[-1]), timeout=30000)
    page.evaluate("window.softarm.history.load()")
    for trial_id in ids:
        page.locator(f"#hist-table tbody tr[data-id='{trial_id}'] input[type=checkbox]").check()
    page.click("#hist-overlay")
    page.wait_for_function(
        "document.querySelector('#detail-title').textContent.startsWith('Overlay')")
    assert page.locator("#chart-detail .u-legend").inner_text().count("#") == len(ids)

    # The real 3D view for the picture (the other tests keep viser's software WebGL off the CPU).
    page.context.unroute(f"http://127.0.0.1:{server.viser_port}/**")
    page.evaluate("window.softarm.reloadViser()")
    page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=15000)
    _tidy_viser(page)
    _settle_at_rest(server, page)
    _run_trial_from_ui(page, "fig6-20kpa-3")
    try:
        page.wait_for_function("(() => { const s = window.softarm.snapshot; return s.trial"
                               " && s.error_norm !== null && s.error_norm < 0.6; })()",
                               timeout=10000, polling="raf")
    except Exception:  # noqa: BLE001 - a busy machine: the picture a little later is still fine
        pass
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    # A viewport as tall as the page: full_page scrolling would paint the sticky bar mid-page.
    height = page.evaluate("document.documentElement.scrollHeight")
    page.set_viewport_size({"width": VIEWPORT["width"], "height": height})
    page.screenshot(path=str(SCREENSHOT))
    assert SCREENSHOT.stat().st_size > 50_000
    assert page.errors == [], "\n".join(page.errors)
    page.set_viewport_size(VIEWPORT)
    page.context.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.fulfill(
        status=200, content_type="text/html", body=VISER_STAND_IN))


def test_server_restart_reconnects_and_brings_the_3d_view_back(page, server):
    """Last: it restarts the module's server on the same ports and database."""
    page.evaluate("window.viserLoads = 0;"
                  " document.querySelector('#viser').addEventListener('load',"
                  " () => { window.viserLoads += 1; })")
    server.stop()
    page.wait_for_function("window.softarm.connection === 'reconnecting'", timeout=10000)
    assert page.locator("#sb-conn-text").inner_text() == "reconnecting"
    assert page.locator("#viser-overlay").is_visible()
    # The last numbers are stale: greyed, and the state pill says what the link says.
    assert page.locator("#sb-state").inner_text() == "RECONNECTING"
    assert "stale" in page.get_attribute("#statusbar", "class")
    page.errors.clear()  # refused connections while it is down are expected
    server.start()
    server.wait_healthy()
    page.wait_for_function("window.softarm.connection === 'connected'", timeout=20000)
    page.wait_for_function("!document.querySelector('#statusbar').classList.contains('stale')"
                           " && document.querySelector('#sb-state').textContent !== 'DISCONNECTED'",
                           timeout=10000)
    page.wait_for_function("window.viserLoads >= 1", timeout=15000)
    page.locator("#viser-overlay").wait_for(state="hidden", timeout=15000)
    # The history is read again from the restarted server.
    page.locator("#hist-table tbody tr[data-status]").first.wait_for(timeout=5000)
