"""The comparison page in Chromium (issue 39): three recorded trials on one time axis, reached
from the history's "Compare selected"; a scrub moves every trial's frame, every rod in the side
view and the cursor of every plot together; a shift typed over replaces the computed one; a
refused comparison draws nothing and says why. Writes softarm-compare.png (1280x800) into
SHOT_DIR to look at."""

from __future__ import annotations

import time

import pytest

from tests.helpers.browser_harness import SHOT_DIR, TOKEN, Server, open_page

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "softarm-compare.png"
PLOTS = ["#cmp-plot-error", "#cmp-plot-pressure", "#cmp-plot-theta"]


def _rest(srv) -> None:
    """Vent and wait for the hanging arm, so the next trial starts from it."""
    srv.request("POST", "/api/pressure", {"pressure_kpa": [0, 0]})
    deadline = time.monotonic() + 180
    while True:
        st = srv.request("GET", "/api/state")
        theta, measured = st["theta_markers_rad"], st["measured_kpa"] or [1.0]
        if theta is not None and max(map(abs, theta)) < 0.05 and max(measured) < 0.2:
            return
        assert time.monotonic() < deadline, "the arm did not come to rest"
        time.sleep(0.1)


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    # The in-process sim at 3x (lock-step): three 2 s trials and the rests between them in a
    # few seconds.
    srv = Server(tmp_path_factory.mktemp("compare-server"), viser=False,
                 env={"SOFTARM_SIM_SPEED": "3"})
    try:
        srv.wait_healthy()
        ids = []
        for name, p1, gain in (("soft", 8.0, 1e5), ("softer", 8.0, 5e4), ("far", 12.0, 1e5)):
            ids.append(srv.request("POST", "/api/trials", {
                "name": name, "target": {"from_pressure_kpa": [p1, 0]}, "timeout_s": 2.0,
                "controller": {"stop_error": 1e-6, "gain_lower_bound": gain},
                "tags": ["campaign:cmp"] if p1 == 8.0 else []})["id"])
            deadline = time.monotonic() + 180  # lock-step: a starved box only makes it later
            while srv.request("GET", f"/api/trials/{ids[-1]}")["status"] == "running":
                assert time.monotonic() < deadline
                time.sleep(0.1)
            _rest(srv)
        srv.ids = ids
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def page(browser, server):
    """The comparison page of the three trials, opened from the dashboard's history."""
    context, dash = open_page(browser, server)
    ids = server.ids
    dash.evaluate("window.softarm.history.load()")  # awaited: the rows are in
    # Tick the three (the panel's own selection; one render, so no row is re-made under a
    # click on a loaded box).
    dash.evaluate("""(ids) => { const h = window.softarm.history;
        ids.forEach((i) => h.selected.add(i)); h.render(); }""", ids)
    for tid in ids:
        assert dash.is_checked(f"#hist-table tbody tr[data-id='{tid}'] input[type=checkbox]")
    assert dash.is_enabled("#hist-compare")
    with context.expect_page() as opened:
        dash.click("#hist-compare")
    pg = opened.value
    pg.errors = []
    pg.on("pageerror", lambda e: pg.errors.append(f"pageerror: {e}"))
    pg.on("console", lambda m: pg.errors.append(m.text) if m.type == "error" else None)
    pg.set_viewport_size({"width": 1280, "height": 800})
    # Waits on conditions, generously: a starved box makes them later, not different.
    pg.set_default_timeout(120000)
    # The new tab may not have its document yet (CI: "null .dataset", which ends the wait
    # at once rather than retrying): wait for it, and for the page's own word.
    pg.wait_for_load_state("domcontentloaded")
    pg.wait_for_function("document.querySelector('#compare')?.dataset.state === 'ready'")
    yield pg
    context.close()


def _scrub(page, t: float) -> None:
    page.evaluate("""(t) => { const s = document.querySelector('#cmp-scrub');
        s.value = String(t); s.dispatchEvent(new Event('input')); }""", t)


def _view(page) -> dict:
    """What the page shows once every frame and rod it asked for is in."""
    page.wait_for_function("""() => window.softarm.views.every((v) =>
        (!v.img || (!v.frame.busy && v.img.dataset.n === String(v.frame.want)))
        && !v.ghost.busy && v.ghost.want === null && v.ghost.shown)""")
    return page.evaluate("""(plots) => ({
        T: Number(document.querySelector('#compare').dataset.t),
        frames: window.softarm.views.map((v) => Number(v.img.dataset.n)),
        frameTs: window.softarm.views.map((v) =>
            v.frames.find((f) => String(f.n) === v.img.dataset.n).t_s),
        shifts: window.softarm.views.map((v) => v.shift),
        ghosts: [...document.querySelectorAll('#cmp-ghosts polyline.rod')].map((l) =>
            ({id: Number(l.dataset.id), t: Number(l.dataset.t), points: l.getAttribute('points')})),
        cursors: plots.map((s) => Number(document.querySelector(s).dataset.cursorT)),
    })""", PLOTS)


def test_opened_from_the_history_with_the_selected_trials(page, server):
    assert page.url.split("?")[0].endswith("/static/compare.html")
    assert f"ids={'%2C'.join(map(str, server.ids))}" in page.url and TOKEN not in page.url
    assert page.locator("#cmp-frames figure img").count() == 3
    assert page.locator("#cmp-shifts tbody tr").count() == 3
    # The settings that differ: the gain bound (#1, #2) and the target (#3), not the mode.
    keys = page.eval_on_selector_all("#cmp-settings tbody tr", "rs => rs.map(r => r.dataset.key)")
    assert "controller.gain_lower_bound" in keys and "controller.mode" not in keys
    assert "target.pressure_kpa" in keys


def test_rods_asked_for_while_a_realignment_replaced_the_views_are_shown(page, server):
    """A request for the rods in flight while the views are rebuilt (a re-alignment) held
    back the new views' wish, and its end looked only at the old views: the rods were never
    asked for again (CI waited 120 s for them)."""
    held = []
    page.route("**/api/compare/at*", lambda route: held.append(route))
    _scrub(page, 0.2)
    page.wait_for_function("window.softarm.views.some((v) => v.ghost.busy)", timeout=10000)
    page.select_option("#cmp-align", "auto")
    page.click("#cmp-form button[type=submit]")
    page.wait_for_function("window.softarm.data && window.softarm.data.align.mode === 'auto'")
    _scrub(page, 0.3)
    assert len(held) == 1, "one request in flight, the new wish held back"
    held[0].continue_()
    page.unroute("**/api/compare/at*")
    page.wait_for_function("""() => window.softarm.views.every((v) => !v.ghost.busy
        && v.ghost.want === null && v.ghost.shown && Math.abs(v.ghost.shown.t_s
        - Math.min(Math.max(0.3 + v.shift, 0), v.trial.duration_s)) < 0.1)""", timeout=20000)
    assert page.errors == [], "\n".join(page.errors)


def test_a_failed_request_for_the_rods_is_asked_again(page, server):
    failed = []

    def fail_once(route):
        if not failed:
            failed.append(route.request.url)
            route.fulfill(status=503, content_type="application/json",
                          body='{"detail": "busy"}', headers={"Retry-After": "1"})
        else:
            route.continue_()
    page.route("**/api/compare/at*", fail_once)
    _scrub(page, 0.7)
    page.wait_for_function("""() => window.softarm.views.every((v) => !v.ghost.busy
        && v.ghost.want === null && v.ghost.shown && Math.abs(v.ghost.shown.t_s
        - Math.min(Math.max(0.7 + v.shift, 0), v.trial.duration_s)) < 0.1)""", timeout=20000)
    assert len(failed) == 1
    page.unroute("**/api/compare/at*")
    # The browser logs the 503 it was given; that one is this test's own.
    page.errors[:] = [e for e in page.errors if "503" not in e]


def test_a_scrub_moves_every_frame_rod_and_cursor_together(page, server):
    page.select_option("#cmp-align", "auto")
    page.click("#cmp-form button[type=submit]")
    page.wait_for_function("window.softarm.data && window.softarm.data.align.mode === 'auto'")
    _scrub(page, 0.3)
    a = _view(page)
    _scrub(page, 1.5)
    b = _view(page)
    assert (a["T"], b["T"]) == (0.3, 1.5)
    assert a["cursors"] == [0.3] * 3 and b["cursors"] == [1.5] * 3
    assert all(fa < fb for fa, fb in zip(a["frames"], b["frames"], strict=True)), (a, b)
    # Each trial's frame is the one taken at or just before its own time (aligned + shift).
    for ft, shift in zip(b["frameTs"], b["shifts"], strict=True):
        own = 1.5 + shift
        assert own - 0.1 < ft <= own + 1e-6 or own < 0
    assert sorted(g["id"] for g in b["ghosts"]) == sorted(server.ids)
    moved = {g["id"]: g["points"] for g in a["ghosts"]}
    assert all(moved[g["id"]] != g["points"] for g in b["ghosts"])  # every rod moved
    for g, shift in zip(sorted(b["ghosts"], key=lambda g: server.ids.index(g["id"])),
                        b["shifts"], strict=True):
        assert g["t"] == pytest.approx(min(max(1.5 + shift, 0.0), 2.1), abs=2e-3)
    # Play at 4x to the end, where it stops by itself: every frame at its last.
    _scrub(page, 0.0)
    page.select_option("#cmp-speed", "4")
    page.click("#cmp-play")
    page.wait_for_function("!window.softarm.playing")
    end = _view(page)
    assert end["T"] == pytest.approx(page.evaluate("window.softarm.tMax"))
    assert end["cursors"] == [end["T"]] * 3
    _scrub(page, 1.0)
    _view(page)
    page.screenshot(path=str(SCREENSHOT), full_page=True)
    assert page.errors == [], page.errors


def test_a_typed_shift_replaces_the_computed_one(page, server):
    second = server.ids[1]
    page.fill(f"#cmp-shifts tbody tr[data-id='{second}'] input.shift", "0.4")
    page.click("#cmp-apply-shifts")
    page.wait_for_function(f"""() => {{ const s = window.softarm.data.align.shifts[1];
        return s.id === {second} && s.source === 'override' && s.shift_s === 0.4; }}""")
    assert f"shifts={second}%3A0.4" in page.url
    assert page.inner_text(f"#cmp-shifts tbody tr[data-id='{second}'] .src") == "override"
    _scrub(page, 1.0)
    v = _view(page)
    assert v["shifts"][1] == 0.4 and v["cursors"] == [1.0] * 3


def test_a_refused_comparison_draws_nothing_and_says_why(page, server):
    page.fill("#cmp-ids", str(server.ids[0]))
    page.click("#cmp-form button[type=submit]")
    page.wait_for_function("document.querySelector('#compare')?.dataset.state === 'error'")
    assert "at least 2 trials" in page.inner_text("#cmp-msg")
    assert page.locator("#cmp-frames figure").count() == 0
    assert page.locator("#cmp-shifts tbody tr").count() == 0
    page.fill("#cmp-ids", ",".join(map(str, server.ids[:2])))
    page.select_option("#cmp-align", "convergence")
    page.click("#cmp-form button[type=submit]")
    page.wait_for_function("document.querySelector('#compare')?.dataset.state === 'error'")
    assert f"trial {server.ids[0]} did not converge" in page.inner_text("#cmp-msg")


def test_a_campaign_tag_names_the_trials(page, server):
    page.fill("#cmp-ids", "")
    page.fill("#cmp-tag", "campaign:cmp")
    page.select_option("#cmp-align", "start")
    page.click("#cmp-form button[type=submit]")
    page.wait_for_function("document.querySelector('#compare')?.dataset.state === 'ready'")
    assert page.evaluate("window.softarm.data.ids") == server.ids[:2]
    assert page.input_value("#cmp-ids") == ",".join(map(str, server.ids[:2]))
    assert "tag=campaign%3Acmp" in page.url
    page.fill("#cmp-ids", "")
    page.fill("#cmp-tag", "nobody")
    page.click("#cmp-form button[type=submit]")
    page.wait_for_function("document.querySelector('#compare')?.dataset.state === 'error'")
    assert "tag “nobody” has 0 trials" in page.inner_text("#cmp-msg")
