"""The dashboard on the four-muscle, two-section rig (rigs/sim_2section.toml) in Chromium: one
slider, one pressure box, one trace pair and one colour per muscle, named from /api/health's
`muscles`; the sliders send 4-vectors, the target panel a 4-vector, the history and the trial
view show four pressures. Writes softarm-dashboard-4muscle.png (the whole page, with the real
viser view), softarm-viser-4muscle.png (the 3D view alone) and softarm-calibration-4muscle.png
into SHOT_DIR (browser_harness) to look at. Same skip/require rules as
tests/browser/test_browser_dashboard.py."""

from __future__ import annotations

import json
import time

import pytest

from tests.helpers.browser_harness import (
    ROOT,
    SHOT_DIR,
    TOKEN,
    VIEWPORT,
    Server,
    collect_errors,
)

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "softarm-dashboard-4muscle.png"
VISER_SCREENSHOT = SHOT_DIR / "softarm-viser-4muscle.png"
CALIBRATION_SCREENSHOT = SHOT_DIR / "softarm-calibration-4muscle.png"
RIG = ROOT / "rigs" / "sim_2section.toml"
NAMES = ["base_plus", "base_minus", "tip_plus", "tip_minus"]


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("browser-4muscle"), rig=RIG)
    try:
        srv.health = srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


def _rest(server: Server) -> None:
    server.request("POST", "/api/pressure", {"pressure_kpa": [0.0] * 4})
    deadline = time.monotonic() + 20
    while max(server.request("GET", "/api/state")["measured_kpa"]) > 0.3:
        assert time.monotonic() < deadline, "the arm did not vent"
        time.sleep(0.1)


def test_health_lists_the_four_muscles_the_page_uses(page, server):
    assert [m["name"] for m in server.health["muscles"]] == NAMES
    assert page.evaluate("window.softarm.muscles.map(m => m.name)") == NAMES


def test_one_slider_box_and_trace_pair_per_muscle_in_its_colour(page, server):
    sliders = page.locator("#ol-sliders input[type=range]")
    assert sliders.count() == 4
    assert [sliders.nth(i).get_attribute("id") for i in range(4)] == \
        [f"ol-p{i}" for i in (1, 2, 3, 4)]
    assert [page.locator("#ol-sliders .muscle-name").nth(i).inner_text() for i in range(4)] == NAMES
    assert [float(sliders.nth(i).get_attribute("max")) for i in range(4)] == \
        [m["max_pressure_kpa"] for m in server.health["muscles"]]
    assert page.locator("#tp-inputs input[type=number]").count() == 4
    assert page.inner_text("#trial-target") == "static shape at 20.0 / 0.0 / 0.0 / 0.0 kPa"
    assert page.locator("#ol-vent").inner_text() == "Vent (0, 0, 0, 0)"
    # One measured and one commanded trace per muscle; the legend names each muscle once.
    labels = page.evaluate("window.softarm.charts.pressure.series.slice(1).map(s => s.label)")
    assert labels == [x for i, n in enumerate(NAMES, 1) for x in (f"P{i} {n}", f"P{i} cmd")]
    legend = page.locator("#chart-pressure .u-legend .u-series:not([hidden])")
    assert [t.strip() for t in legend.all_inner_texts()] == \
        [f"P{i} {n}" for i, n in enumerate(NAMES, 1)]
    # The same colour on the slider, the pressure box and both traces.
    colours = page.evaluate("""() => { const u = window.softarm.charts.pressure;
        const stroke = (i) => (typeof u.series[i].stroke === 'function'
            ? u.series[i].stroke(u, i) : u.series[i].stroke);
        return window.softarm.muscles.map((m, k) => ({ muscle: m.colour,
            meas: stroke(1 + 2 * k), cmd: stroke(2 + 2 * k),
            slider: document.querySelector(`#ol-p${k + 1}`).style.accentColor,
            box: document.querySelector(`#tp-p${k + 1}`).style.borderLeftColor })); }""")
    assert len({c["muscle"] for c in colours}) == 4

    def rgb(hex_: str) -> str:
        return "rgb({}, {}, {})".format(*(int(hex_[k:k + 2], 16) for k in (1, 3, 5)))

    for c in colours:
        assert c["meas"] == c["cmd"] == c["muscle"]
        assert c["slider"] == c["box"] == rgb(c["muscle"])
    assert page.errors == [], "\n".join(page.errors)


def test_a_slider_sends_a_four_vector_and_its_trace_follows(page, server):
    _rest(server)
    with page.expect_request(lambda r: r.url.endswith("/api/pressure") and r.method == "POST") \
            as sent:
        page.locator("#ol-p3").fill("12")
    assert json.loads(sent.value.post_data) == {"pressure_kpa": [0, 0, 12, 0]}
    deadline = time.monotonic() + 15
    while True:
        s = server.request("GET", "/api/state")
        if s["measured_kpa"][2] > 8:
            break
        assert time.monotonic() < deadline, s
        time.sleep(0.1)
    assert s["command_kpa"] == pytest.approx([0, 0, 12, 0])
    # Channel 3's measured trace (column 2·2 of the window) rises; the others stay near zero.
    page.wait_for_function("(() => { const c = window.softarm.charts.pressureWin.cols;"
                           " return c.length === 8 && c[4][c[4].length - 1] > 8; })()",
                           timeout=10000)
    last = page.evaluate("window.softarm.charts.pressureWin.cols.map(c => c[c.length - 1])")
    assert max(last[0], last[2], last[6]) < 1.0, last
    _rest(server)


def test_target_from_four_pressures_a_trial_and_its_history(page, server):
    _rest(server)
    server.wait_still()
    page.click(".tab[data-tab=pressure]")
    for i, p in enumerate((15, 0, 0, 15), 1):  # an S: the sections bend opposite ways
        page.fill(f"#tp-p{i}", str(p))
    with page.expect_request(lambda r: r.url.endswith("/api/target") and r.method == "PUT") \
            as sent:
        page.click("#target-set")
    assert json.loads(sent.value.post_data) == {"from_pressure_kpa": [15, 0, 0, 15]}
    page.wait_for_function("document.querySelector('#target-msg').textContent === 'target set'",
                           timeout=30000)
    assert server.request("GET", "/api/target")["pressure_kpa"] == pytest.approx([15, 0, 0, 15])
    assert "15.0 / 0.0 / 0.0 / 15.0 kPa" in page.inner_text("#target-summary")
    assert "15.0 / 0.0 / 0.0 / 15.0 kPa" in page.inner_text("#trial-target")

    page.fill("#trial-name", "s-shape")
    page.fill("#trial-timeout", "6")
    seen = page.evaluate("window.softarm.events.length")
    page.click("#trial-start")
    ended = (f"window.softarm.events.slice({seen}).find(e => e.event.startsWith('trial_')"
             " && e.event !== 'trial_started')")
    page.wait_for_function(f"!!{ended}", timeout=30000)
    tid = page.evaluate(f"{ended}.trial_id")
    trial = server.request("GET", f"/api/trials/{tid}")
    assert len(trial["final_pressure_kpa"]) == 4
    row = page.locator(f"#hist-table tbody tr[data-id='{tid}']")
    row.wait_for(timeout=30000)
    # The row may first show the running trial ("—"): wait for the history's reread after the
    # end (CI saw the cell read between the two), then check it lists four final pressures.
    page.wait_for_function(
        f"(document.querySelector(\"#hist-table tbody tr[data-id='{tid}'] td.pressures\")"
        "?.textContent || '').split('/').length === 4", timeout=30000)
    assert row.locator("td.pressures").inner_text().count("/") == 3  # four final pressures
    row.click()
    page.wait_for_function("document.querySelector('#chart-detail-p')?.dataset.muscles"
                           f" === '{','.join(NAMES)}'", timeout=30000)
    # The trial view: its pressure plot shows every muscle's commanded and measured pressure.
    row.locator("a.view").click()
    page.wait_for_function(f"document.querySelector('#panel-trialview')?.dataset.trial === '{tid}'",
                           timeout=30000)
    assert page.get_attribute("#tv-plot-pressure", "data-signals") == \
        ",".join(f"P{i} {k}" for i in range(1, 5) for k in ("cmd", "meas"))
    assert page.inner_text("#tv-time").count(" / ") >= 4  # "t / T s · … · P a / b / c / d kPa"
    page.click("#tv-close")
    assert page.errors == [], "\n".join(page.errors)


def test_screenshot_of_the_four_muscle_dashboard(page, server):
    """The whole page with the real viser view, the arm held in an S by open-loop pressures."""
    page.context.unroute(f"http://127.0.0.1:{server.viser_port}/**")
    page.evaluate("window.softarm.reloadViser()")
    page.frame_locator("#viser").locator("canvas").first.wait_for(timeout=15000)
    try:
        page.frame_locator("#viser").locator(".mantine-Notification-closeButton").first.click(
            timeout=5000)
    except Exception:  # noqa: BLE001 - viser's markup is not ours; the picture is still fine
        pass
    server.request("POST", "/api/pressure", {"pressure_kpa": [20.0, 0.0, 0.0, 20.0]})
    page.wait_for_timeout(4000)
    height = page.evaluate("document.documentElement.scrollHeight")
    page.set_viewport_size({"width": VIEWPORT["width"], "height": height})
    page.screenshot(path=SCREENSHOT)
    page.set_viewport_size(VIEWPORT)
    values = page.evaluate("window.softarm.snapshot.measured_kpa")
    assert values[0] > 10 and values[3] > 10 and max(values[1], values[2]) < 1, values
    assert page.errors == [], "\n".join(page.errors)
    assert TOKEN not in page.url
    # The 3D view on its own, larger: four muscles, each on its span and side, two pressurised.
    view = page.context.new_page()
    view.set_viewport_size({"width": 900, "height": 700})
    view.goto(f"http://127.0.0.1:{server.viser_port}/")
    view.locator("canvas").first.wait_for(timeout=15000)
    view.wait_for_timeout(3000)
    view.screenshot(path=VISER_SCREENSHOT)
    view.close()


def test_calibration_page_has_a_column_and_parameters_per_muscle(browser, server):
    context = browser.new_context(viewport=VIEWPORT)
    pg = context.new_page()
    collect_errors(pg)
    pg.goto(f"{server.base}/static/calibration.html?token={TOKEN}")
    pg.wait_for_function("window.softarm && window.softarm.connection === 'connected'"
                         " && window.softarm.snapshot", timeout=20000)
    assert pg.locator("#pairs-head .muscle-name").all_inner_texts() == NAMES
    assert pg.inner_text("#pairs-title") == "PRESSURE VECTORS [KPA]"  # h3: uppercase by CSS
    # The default sweep: each muscle alone at six levels with a vent after each, then the two
    # antagonist pairs (base, tip) together at six pressure pairs: 1 + 4 * 7 + 2 * 6 rows.
    assert pg.locator("#pairs .pair").count() == 41
    assert pg.locator("#pairs .pair:first-child input").count() == 4
    free = pg.eval_on_selector_all("#free-list input", "els => els.map(e => e.value)")
    assert free == ["ej", *(f"force_scale_{k}" for k in range(1, 5)),
                    *(f"dead_zone_{k}" for k in range(1, 5)), "clamp_angle", "camera_roll"]
    assert "base_plus force scale" in pg.inner_text("#free-list")
    assert pg.inner_text("#sb-pressure-label") == "P1 / P2 / P3 / P4 MEASURED"  # CSS uppercase
    assert pg.inner_text("#sb-pressure").count(" / ") == 3
    # The quick sweep: vented, each muscle alone at 10 kPa, then all together.
    pg.click("#preset-quick")
    rows = pg.locator("#pairs .pair")
    assert rows.count() == 6
    values = [[float(v) for v in rows.nth(i).locator("input").evaluate_all(
        "els => els.map(e => e.value)")] for i in range(6)]
    assert values == [[0, 0, 0, 0], [10, 0, 0, 0], [0, 10, 0, 0], [0, 0, 10, 0], [0, 0, 0, 10],
                      [20, 10, 10, 10]]
    assert pg.eval_on_selector_all("#free-list input:checked", "els => els.map(e => e.value)") \
        == ["ej", *(f"force_scale_{k}" for k in range(1, 5)), "clamp_angle"]
    pg.screenshot(path=CALIBRATION_SCREENSHOT, full_page=True)
    # The server's 422 about one pressure lands next to its row and box.
    pg.fill("#pairs .pair:nth-child(3) .p4", "45")
    pg.click("#cal-start")
    msg = pg.locator("#pairs .pair:nth-child(3) .pair-msg")
    msg.wait_for(state="visible", timeout=5000)
    assert "45" in msg.inner_text(), msg.inner_text()
    assert "invalid" in pg.get_attribute("#pairs .pair:nth-child(3) .p4", "class")
    assert all("status of 422" in e for e in pg.errors), "\n".join(pg.errors)
    context.close()
