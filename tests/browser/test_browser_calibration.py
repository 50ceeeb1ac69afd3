"""The model-calibration page (static/calibration.html, issue 8) in a real browser: Debian's
Chromium, headless, driven by Playwright, against `softarm serve` on the mis-specified sim rig
(the real CLI, HTTP, websocket and vision pipeline). Same skip/require rules as
tests/browser/test_browser_dashboard.py (SOFTARM_REQUIRE_BROWSER=1 turns a missing browser into
a failure; never `playwright install`). Writes calibration.png into SHOT_DIR (browser_harness)."""

from __future__ import annotations

import urllib.request

import pytest

from tests.helpers.browser_harness import ROOT, SHOT_DIR, TOKEN, Server, collect_errors

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "calibration.png"
MISSPECIFIED = ROOT / "rigs" / "sim_misspecified.toml"


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    # The sim rig whose plant differs from its rig file, without viser.
    srv = Server(tmp_path_factory.mktemp("browser-calibration"), rig=MISSPECIFIED, viser=False)
    try:
        srv.health = srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


@pytest.fixture()
def page(browser, server):
    context = browser.new_context(viewport={"width": 1600, "height": 1000})
    pg = context.new_page()
    collect_errors(pg)
    yield pg
    context.close()


def test_calibration_page_runs_a_short_sweep_shows_the_fit_and_applies_it(page, server):
    # The dashboard links here.
    with urllib.request.urlopen(f"{server.base}/static/index.html", timeout=10) as res:
        assert 'href="/static/calibration.html"' in res.read().decode()

    page.goto(f"{server.base}/static/calibration.html?token={TOKEN}")
    page.wait_for_function("window.softarm && window.softarm.connection === 'connected'"
                           " && window.softarm.snapshot", timeout=20000)
    assert "?token=" not in page.url
    assert page.locator("#pairs .pair").count() >= 13, "the server's default sweep is filled in"

    # A short sweep with fast settling (tests/server/test_server_calibration.py's numbers).
    page.click("#preset-quick")
    assert page.locator("#pairs .pair").count() == 4
    # Four shapes identify only these: the preset frees no more (else the fit is refused).
    assert page.eval_on_selector_all("#free-list input:checked", "els => els.map(e => e.value)"
                                     ) == ["ej", "force_scale_1", "force_scale_2", "clamp_angle"]
    for name, value in (("settle_window_s", "0.5"), ("settle_tolerance_rad", "0.003"),
                        ("average_frames", "5"), ("settle_timeout_s", "10")):
        page.fill(f"#cal-form input[name={name}]", value)
    for name in ("dead_zone_1", "dead_zone_2", "camera_roll"):
        page.uncheck(f"#free-list input[value={name}]")

    # The server's 422 lands next to the pair and the field it names.
    page.fill("#pairs .pair:nth-child(2) .p1", "45")
    page.click("#cal-start")
    msg = page.locator("#pairs .pair:nth-child(2) .pair-msg")
    msg.wait_for(state="visible", timeout=5000)
    assert "45" in msg.inner_text() and "outside" in msg.inner_text(), msg.inner_text()
    assert "invalid" in page.locator("#pairs .pair:nth-child(2) .p1").get_attribute("class")
    # Chromium logs the refused request itself; that one is expected, nothing else.
    assert all("status of 422" in e for e in page.errors), "\n".join(page.errors)
    page.errors.clear()
    page.fill("#pairs .pair:nth-child(2) .p1", "10")

    page.click("#cal-start")
    page.wait_for_function("window.softarm.events.some(e => e.event === 'calibration_progress')",
                           timeout=15000)
    assert "pairs settled" in page.locator("#prog-text").inner_text()
    page.wait_for_selector("#fit-table tbody tr", timeout=30000)
    rows = page.locator("#fit-table tbody tr")
    assert sorted(rows.nth(i).get_attribute("data-param") for i in range(rows.count())) == \
        ["clamp_angle", "ej", "force_scale_1", "force_scale_2"]
    assert page.locator("#prog-status").inner_text() == "fit done"
    # On the mis-specified rig the fit is better than the rig file (a fit that is not is
    # refused by core.calibration, and the page would say "refused").
    assert "better than the rig file" in page.locator("#fit-summary").inner_text()
    assert page.locator("#resid-table tbody td").count() == 11  # label + 10 markers
    assert page.locator("#chart-shape canvas").count() >= 1
    assert page.locator("#pt-pick option").count() == 4
    page.click("#pt-next")
    assert page.locator("#pt-pick").input_value() == "1"

    page.click("#cal-apply")
    page.wait_for_function("document.querySelector('#apply-msg').textContent.includes('applied')",
                           timeout=10000)
    assert page.locator("#cal-apply").is_disabled()
    page.screenshot(path=SCREENSHOT, full_page=True)
    assert page.errors == [], "\n".join(page.errors)
    # The calibration is on the page's list after a reload, to open again.
    page.reload()
    page.wait_for_function("document.querySelectorAll('#open-list option').length > 1")
    assert "completed" in page.locator("#open-list option").nth(1).inner_text()

