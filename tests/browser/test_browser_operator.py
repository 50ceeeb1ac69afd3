"""The operator's day, round 3 (issue 24), in Chromium: the history's view/CSV links inside the
viewport at 1280 and 1600 px with a rig column and filter, a diff whose second trial stays in
sight, a status bar that says what it means (‖e_θ‖ as written, the loop's achieved rate, the
rig's name and muscle count), the unreachable-target warning at "Set target", the trial message
that follows the trial to its end, "Reset to rig defaults", and the 3D view's legend.

Screenshots (SHOT_DIR, tests/helpers/browser_harness.py): softarm-history-1280.png,
softarm-history-1600.png, softarm-diff.png, softarm-controls.png; look at them."""

from __future__ import annotations

import json
import time

import pytest

from tests.helpers.browser_harness import (
    SHOT_DIR,
    TOKEN,
    Server,
    new_context,
    open_page,
)

pytestmark = pytest.mark.browser

S_SHAPE = [0.5, 1, 1.2, 1, 0.5, 0, -0.5, -1, -1.2, -1]  # no static shape is near it


def _wait_end(srv: Server, tid: int) -> dict:
    deadline = time.monotonic() + 60
    while (t := srv.request("GET", f"/api/trials/{tid}"))["status"] == "running":
        assert time.monotonic() < deadline, t
        time.sleep(0.1)
    return t


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("operator-server")
    # Another rig's trial in the same database first (a shared database's second rig).
    other = Server(tmp, viser=False, env={"SOFTARM_RIG_NAME": "bench-arm"})
    try:
        other.wait_healthy()
        tid = other.request("POST", "/api/trials", {
            "name": "from the bench arm", "target": {"from_pressure_kpa": [8, 0]},
            "timeout_s": 0.5})["id"]
        _wait_end(other, tid)
    finally:
        other.stop()
    srv = Server(tmp)
    try:
        srv.health = srv.wait_healthy()
        srv.ids = []
        for name, target in (
                ("a long trial name to widen the table", {"from_pressure_kpa": [12, 0]}),
                ("marker target", {"theta_markers_rad": [0.05 * i for i in range(1, 11)]})):
            srv.ids.append(srv.request("POST", "/api/trials", {
                "name": name, "target": target, "timeout_s": 1.0,
                "tags": ["round3", "a-rather-long-tag", "fig6"],
                "note": "a note long enough to take the width it is given and more"})["id"])
            _wait_end(srv, srv.ids[-1])
        yield srv
    finally:
        srv.stop()


@pytest.fixture()
def page(browser, server):
    context, pg = open_page(browser, server)
    yield pg
    context.close()


def _rows(page) -> int:
    return page.evaluate("document.querySelectorAll('#hist-table tbody tr[data-id]').length")


@pytest.mark.parametrize("width", [1280, 1600])
def test_history_links_stay_in_sight_with_a_rig_column(page, server, width):
    page.set_viewport_size({"width": width, "height": 1000})
    page.evaluate("window.softarm.history.load()")
    page.wait_for_function("document.querySelectorAll('#hist-table tbody tr[data-id]').length"
                           " === 3")
    page.locator("#panel-history").scroll_into_view_if_needed()
    # Measured in one turn of the page's script: a history reload (the page rereads it on
    # events) re-renders the rows, and an element handle taken before it measures as None.
    wrap, boxes = page.evaluate("""() => {
        const box = (e) => { const r = e.getBoundingClientRect();
                             return {x: r.x, width: r.width}; };
        const links = (sel) => [...document.querySelectorAll('#hist-table tbody ' + sel)];
        return [box(document.querySelector('.hist-table-wrap')),
                {'a.view': links('a.view').map(box), 'a.csv': links('a.csv').map(box)}];
    }""")
    for link in ("a.view", "a.csv"):
        assert len(boxes[link]) == 3, (link, boxes)
        for box in boxes[link]:
            assert box is not None and box["width"] > 0
            # Inside the window and inside the table's visible part (not scrolled away).
            assert 0 <= box["x"] and box["x"] + box["width"] <= width, (link, box)
            assert box["x"] + box["width"] <= wrap["x"] + wrap["width"] + 0.5, (link, box, wrap)
    rigs = page.locator("#hist-table tbody td.rig").all_inner_texts()
    assert sorted(rigs) == ["bench-arm", "sim", "sim"]
    page.locator("#panel-history").screenshot(path=SHOT_DIR / f"softarm-history-{width}.png")
    # One rig's trials: the API's ?rig=.
    options = page.eval_on_selector_all("#hf-rig option", "os => os.map(o => o.textContent)")
    assert options == ["all rigs", "sim (this rig)", "bench-arm"], options
    page.select_option("#hf-rig", "bench-arm")
    page.wait_for_function("document.querySelectorAll('#hist-table tbody tr[data-id]').length"
                           " === 1")
    assert page.locator("#hist-table tbody td.rig").all_inner_texts() == ["bench-arm"]
    page.select_option("#hf-rig", "")
    page.wait_for_function("document.querySelectorAll('#hist-table tbody tr[data-id]').length"
                           " === 3")
    assert page.errors == [], page.errors


def test_diff_keeps_the_second_trial_in_sight(page, server):
    page.evaluate("window.softarm.history.load()")
    page.wait_for_function("document.querySelectorAll('#hist-table tbody tr[data-id]').length"
                           " === 3")
    for tid in server.ids:
        page.locator(f"#hist-table tbody tr[data-id='{tid}'] input[type=checkbox]").check()
    page.click("#hist-diff")
    page.wait_for_function(
        "document.querySelector('#detail-title').textContent.startsWith('Settings')")
    detail = page.locator(".hist-detail").bounding_box()
    # The θ rows are the long ones (ten marker angles on each side).
    theta = page.locator("#chart-detail tr", has_text="theta_markers_rad").first
    cells = theta.locator("td").all()
    b_cell = cells[3].bounding_box()
    assert b_cell["x"] + b_cell["width"] <= detail["x"] + detail["width"] + 0.5, (b_cell, detail)
    assert b_cell["x"] + b_cell["width"] <= page.viewport_size["width"]
    assert "0.5" in cells[3].inner_text()  # trial B's own θ10, wrapped, not cut
    page.locator("#panel-history").screenshot(path=SHOT_DIR / "softarm-diff.png")
    assert page.errors == [], page.errors


def _slow_loop(ws) -> None:
    """The telemetry socket passed through, each snapshot's loop made a loop that keeps 8.34 of
    its 30 periods a second (the sim cannot be made to miss periods on purpose)."""
    server = ws.connect_to_server()

    def relay(message) -> None:
        try:
            msg = json.loads(message)
        except (TypeError, ValueError):
            ws.send(message)
            return
        if msg.get("type") == "snapshot":
            msg["loop"] = {**msg["loop"], "rate_hz": 8.34, "nominal_hz": 30.0,
                           "missed_last_minute": 1300, "missed": 5000}
        ws.send(json.dumps(msg))

    server.on_message(relay)


def test_status_bar_says_what_it_means(browser, server):
    context = new_context(browser, server)
    context.route_web_socket("**/ws/telemetry*", _slow_loop)
    page = context.new_page()
    page.goto(f"{server.base}/?token={TOKEN}")
    page.wait_for_function("window.softarm && window.softarm.connection === 'connected'"
                           " && window.softarm.snapshot", timeout=20000)
    # ‖e_θ‖ as written: upper case made it "‖EΘ‖".
    assert page.locator(".sb-label.sb-math").inner_text() == "‖eθ‖"
    assert page.locator("#sb-rig").inner_text() == "sim · 2 muscles"
    # The rate the loop kept, not the nominal one.
    page.wait_for_function("document.querySelector('#sb-loop').textContent !== '—'")
    assert page.locator("#sb-loop").inner_text() == "8.3 Hz · 1300 missed/min"
    assert "of 30.0 Hz nominal" in page.get_attribute("#sb-loop", "title")
    context.close()


def test_set_target_warns_when_the_arm_cannot_reach_it(page, server):
    page.click(".tab[data-tab=markers]")
    for i, v in enumerate(S_SHAPE):
        page.fill(f"[data-marker='{i}']", str(v))
    page.click("#target-set")
    page.wait_for_function("document.querySelector('#target-warn').textContent"
                           ".startsWith('target set · target unreachable')", timeout=20000)
    # One amber line: no green "target set" beside the warning (issue 36).
    assert page.locator("#target-msg").inner_text() == ""
    assert "warn-msg" in page.get_attribute("#target-warn", "class")
    # A reachable one clears it.
    page.click(".tab[data-tab=pressure]")
    page.fill("#tp-p1", "10")
    page.click("#target-set")
    page.wait_for_function("document.querySelector('#target-warn').textContent === ''"
                           " && document.querySelector('#target-msg').textContent === 'target set'",
                           timeout=10000)


def test_trial_message_follows_the_trial_to_its_end(page, server):
    page.click(".tab[data-tab=pressure]")
    page.fill("#tp-p1", "6")
    page.fill("#trial-name", "message")
    page.fill("#trial-timeout", "2")
    page.click("#trial-start")
    page.wait_for_function("/^trial #\\d+ (running|converged|timeout)/"
                           ".test(document.querySelector('#trial-msg').textContent)")
    page.wait_for_function("/^trial #\\d+ (converged|timeout)/"
                           ".test(document.querySelector('#trial-msg').textContent)",
                           timeout=30000)
    # An end whose event never came (the socket was down): the record says it.
    done = server.ids[0]
    status = server.request("GET", f"/api/trials/{done}")["status"]
    page.evaluate(f"""() => {{ const t = window.softarm.trialPanel;
        t.shownRunning = {done}; t.checkedAt = 0;
        document.querySelector('#trial-msg').textContent = 'trial #{done} running'; }}""")
    page.wait_for_function(f"document.querySelector('#trial-msg').textContent"
                           f".startsWith('trial #{done} {status}')", timeout=10000)
    assert page.errors == [], page.errors


def test_reset_to_the_rigs_controller_defaults(page, server):
    defaults = server.request("GET", "/api/controller/defaults")
    server.request("PUT", "/api/controller", {"gain_lower_bound": 1e4, "k_theta": 3e5})
    page.click("#ctl-reload")
    page.wait_for_function("document.querySelector('#ctl-gain').value === '1.00e4'")
    page.click("#ctl-defaults")
    page.wait_for_function("document.querySelector('#ctl-msg').textContent"
                           " === 'rig defaults applied'")
    assert server.request("GET", "/api/controller") == defaults
    assert page.input_value("#ctl-gain") == f"{defaults['gain_lower_bound']:.2e}".replace(
        "e+0", "e").replace("e+", "e")
    page.locator(".controls").screenshot(path=SHOT_DIR / "softarm-controls.png")
    assert page.errors == [], page.errors


def test_the_3d_view_has_a_legend(page, server):
    legend = page.locator("#viser-legend")
    assert legend.is_visible()
    text = legend.inner_text()
    assert "target" in text and "rod" in text and "markers" in text
    assert [m.strip() for m in page.locator("#viser-legend .lg-muscle").all_inner_texts()] == \
        ["muscle1", "muscle2"]
    # The target's colour is no muscle's (it was green beside muscle 3's, orange as muscle 2's).
    target = page.evaluate("getComputedStyle(document.querySelector("
                           "'#viser-legend .lg-row .lg-line')).borderTopColor")
    muscles = page.eval_on_selector_all("#viser-legend .lg-muscle .lg-line",
                                        "els => els.map(e => getComputedStyle(e).borderTopColor)")
    assert target not in muscles
