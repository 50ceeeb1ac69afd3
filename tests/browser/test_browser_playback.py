"""The trial view in Chromium (shared harness tests/helpers/browser_harness.py): a recorded trial is
scrubbed and played back, and its camera frame, the viser 3D pose and the cursor of every plot
move together. Also the chosen-signal plots (signals, log axis) and the overlay grouped by
target. Writes softarm-playback.png into SHOT_DIR (browser_harness) to look at."""

from __future__ import annotations

import time

import pytest

from tests.helpers.browser_harness import SHOT_DIR, Server

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "softarm-playback.png"


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("playback-server"))
    try:
        srv.wait_healthy()
        ids = []
        for name, p1 in (("near", 6.0), ("far-a", 12.0), ("far-b", 12.0)):
            # A stop error no noisy estimate reaches: each trial runs its full 2 s (the twin
            # converges at 6 kPa within that since the plant's BDF2 stepping, issue 12).
            ids.append(srv.request("POST", "/api/trials", {
                "name": name, "target": {"from_pressure_kpa": [p1, 0]}, "timeout_s": 2.0,
                "controller": {"stop_error": 1e-6},
                "tags": ["playback"], "note": f"{name} target"})["id"])
            deadline = time.monotonic() + 30
            while srv.request("GET", f"/api/trials/{ids[-1]}")["status"] == "running":
                assert time.monotonic() < deadline
                time.sleep(0.1)
        srv.ids = ids
        yield srv
    finally:
        srv.stop()


PLOTS = ["#tv-plot-error", "#tv-plot-pressure", "#tv-plot-theta"]


def _scrub(page, t: float) -> None:
    page.evaluate("""(t) => { const s = document.querySelector('#tv-scrub');
        s.value = String(t); s.dispatchEvent(new Event('input')); }""", t)


def _view(page, server) -> dict:
    frames = page.evaluate("window.softarm.trialView.frames")
    want = page.evaluate("""() => { const v = window.softarm.trialView;
        return v.frames.length ? v.frameLoad.want : null; }""")
    try:
        page.wait_for_function(f"document.querySelector('#tv-frame')?.dataset.n === '{want}'",
                               timeout=10000)
    except Exception as exc:
        state = page.evaluate("() => { const v = window.softarm.trialView; return {...v.frameLoad,"
                              " n: document.querySelector('#tv-frame').dataset.n,"
                              " src: document.querySelector('#tv-frame').src}; }")
        raise AssertionError(f"frame {want} not shown: {state}") from exc
    page.wait_for_function("() => { const v = window.softarm.trialView;"
                           " return !v.viz.busy && v.viz.want === null; }", timeout=10000)
    shown = server.request("GET", "/api/viz/playback")
    return {
        "t": float(page.get_attribute("#panel-trialview", "data-t")),
        "frame": int(page.get_attribute("#tv-frame", "data-n")),
        "n_frames": len(frames),
        "viz_t": shown["t_s"], "viz_k": shown["k"], "tip": shown["points_m"][-1],
        "cursors": [float(page.get_attribute(p, "data-cursor-t")) for p in PLOTS],
    }


def test_scrub_moves_frame_pose_and_cursors_together(page, server):
    tid = server.ids[0]
    page.evaluate("window.softarm.history.load()")
    page.locator(f"#hist-table tbody tr[data-id='{tid}'] a.view").click()
    page.wait_for_function(f"document.querySelector('#panel-trialview')?.dataset.trial === '{tid}'"
                           " && !document.querySelector('#panel-trialview').hidden")
    assert "playback" in page.inner_text(f"#hist-table tbody tr[data-id='{tid}'] td.meta")
    _three_d_beside_the_frame(page)
    _scrub(page, 0.3)
    a = _view(page, server)
    _scrub(page, 1.6)
    b = _view(page, server)
    assert a["n_frames"] > 20
    assert (a["t"], b["t"]) == (0.3, 1.6)
    assert a["cursors"] == [0.3] * 3 and b["cursors"] == [1.6] * 3
    assert a["viz_t"] == 0.3 and b["viz_t"] == 1.6 and a["viz_k"] < b["viz_k"]
    assert a["frame"] < b["frame"]
    assert a["tip"] != b["tip"]  # the arm moved between the two instants
    # The frame shown is the one taken at or just before the instant (the loop's period).
    ft = page.evaluate("(n) => window.softarm.trialView.frames[n].t_s", b["frame"])
    assert 1.6 - 0.1 < ft <= 1.6 + 1e-9

    # Play at 4x to the end (2 s of trial in about half a second), where it stops by itself.
    _scrub(page, 0.0)
    page.select_option("#tv-speed", "4")
    page.click("#tv-play")
    page.wait_for_function("!window.softarm.trialView.playing", timeout=10000)
    end = _view(page, server)
    assert end["t"] == pytest.approx(page.evaluate("window.softarm.trialView.duration"))
    assert end["frame"] == end["n_frames"] - 1 and end["cursors"] == [end["t"]] * 3
    # At 1x, pause mid-way: time, frame and cursors advanced on their own, and pause holds.
    _scrub(page, 0.0)
    page.select_option("#tv-speed", "1")
    page.click("#tv-play")
    page.wait_for_function("Number(document.querySelector('#panel-trialview')?.dataset.t) > 0.5",
                           timeout=10000)
    page.click("#tv-play")
    c = _view(page, server)
    assert 0.5 < c["t"] < end["t"] and c["cursors"] == [c["t"]] * 3
    assert c["viz_t"] == pytest.approx(c["t"], abs=1e-3)
    time.sleep(0.3)
    assert float(page.get_attribute("#panel-trialview", "data-t")) == c["t"]
    page.screenshot(path=SCREENSHOT, full_page=True)

    page.click("#tv-close")
    page.wait_for_function("document.querySelector('#panel-trialview').hidden")
    assert server.request("GET", "/api/viz/playback")["mode"] == "live"
    # The 3D view is back in its live panel (never moved in the document: that reloads it).
    assert page.evaluate("document.querySelector('#viser-box').parentElement.id") == "viser-home"
    assert "docked" not in page.get_attribute("#viser-box", "class")
    assert page.locator("#viser-box").is_visible() and page.locator("#viser-away").is_hidden()
    home = page.locator("#viser-home").bounding_box()
    box = page.locator("#viser-box").bounding_box()
    assert abs(box["y"] - home["y"]) < 2 and abs(box["x"] - home["x"]) < 2, (home, box)
    assert page.errors == [], page.errors


def _three_d_beside_the_frame(page) -> None:
    """The trial's 3D view sits beside its recorded frame, in sight with the timeline (it was
    a scroll away, "3D view (above)")."""
    # Laid over the playback's slot, not moved into it (moving an iframe reloads it).
    assert page.evaluate("document.querySelector('#viser-box').parentElement.id") == "viser-home"
    assert "docked" in page.get_attribute("#viser-box", "class")
    frame = page.locator(".tv-frame-box").bounding_box()
    viz = page.locator("#viser-box").bounding_box()
    slot = page.locator("#tv-viz-slot").bounding_box()
    assert abs(viz["x"] - slot["x"]) < 2 and abs(viz["y"] - slot["y"]) < 2, (slot, viz)
    scrub = page.locator("#tv-scrub").bounding_box()
    assert abs(viz["y"] - frame["y"]) < 2 and viz["x"] >= frame["x"] + frame["width"], (frame, viz)
    # Wider than 576 px: below that viser's client opens its panel over the scene.
    assert viz["height"] >= 300 and viz["width"] > 576, viz
    # Timeline, frame and 3D in one view, without scrolling between them (boxes are in the
    # viewport's coordinates).
    height = page.viewport_size["height"]
    for box in (viz, scrub, frame):
        assert 0 <= box["y"] and box["y"] + box["height"] <= height, (box, height)
    # The live panel says where the 3D view went.
    assert page.locator("#viser-away").is_visible()
    assert "above" not in page.inner_text("#tv-viz")


def test_chosen_signals_and_log_axis(page, server):
    tid = server.ids[1]
    page.locator(f"#hist-table tbody tr[data-id='{tid}'] a.view").click()
    page.wait_for_function(f"document.querySelector('#panel-trialview')?.dataset.trial === '{tid}'")
    plot = "#tv-plot-theta"
    page.click(f"{plot} .sp-pick summary")
    page.check(f"{plot} .sp-list input[value='P1 cmd']")
    page.uncheck(f"{plot} .sp-list input[value='θ5']")
    assert page.get_attribute(plot, "data-signals") == "P1 cmd,θ5 target,θ10,θ10 target"
    assert page.get_attribute(plot, "data-scale") == "linear"
    page.check(f"{plot} .sp-log input")
    assert page.get_attribute(plot, "data-scale") == "log"
    # The live view has one too, fed by the socket.
    page.wait_for_function("window.softarm.liveChosen.t.length > 5")
    assert page.get_attribute("#live-chosen", "data-signals") == "‖e‖,residual"
    page.click("#tv-close")


def test_overlay_groups_by_target(page, server):
    page.evaluate("window.softarm.history.load()")
    for tid in server.ids:
        page.locator(f"#hist-table tbody tr[data-id='{tid}'] input[type=checkbox]").check()
    page.click("#hist-overlay")
    page.wait_for_function("document.querySelector('#detail-title').textContent"
                           ".includes('grouped by target')")
    assert page.get_attribute("#panel-history", "data-groups") == "2"
    assert "(2 groups)" in page.text_content("#detail-title")
    legend = page.text_content("#chart-detail .u-legend")
    assert "mean from 6.0 / 0.0 kPa (n=1)" in legend and "mean from 12.0 / 0.0 kPa (n=2)" in legend
    assert page.locator("#chart-detail-p").is_visible()  # pressures overlaid too
    page.check("#detail-log")
    page.wait_for_function("document.querySelector('#detail-title').textContent"
                           ".includes('grouped by target')")
    assert page.errors == [], page.errors


def test_search_groups_diff_and_tags(page, server):
    near, far_a, far_b = server.ids
    page.fill("#hf-q", "FAR-")
    page.click("#hist-filters button[type=submit]")
    page.wait_for_function(
        "document.querySelectorAll('#hist-table tbody tr[data-id]').length === 2")
    page.select_option("#hf-group", "target")
    page.wait_for_function("document.querySelectorAll('#hist-groups tbody tr').length === 1")
    assert "from 12.0 / 0.0 kPa" in page.text_content("#hist-groups")
    page.fill("#hf-q", "")
    page.click("#hist-filters button[type=submit]")
    page.wait_for_function("document.querySelectorAll('#hist-groups tbody tr').length === 2")
    page.select_option("#hf-group", "")

    page.evaluate("window.softarm.history.selected.clear(); window.softarm.history.render()")
    for tid in (near, far_a):
        page.locator(f"#hist-table tbody tr[data-id='{tid}'] input[type=checkbox]").check()
    page.click("#hist-diff")
    page.wait_for_function(
        "document.querySelector('#detail-title').textContent.startsWith('Settings')")
    differs = page.locator("#chart-detail tr.differs")
    assert differs.count() == int(page.get_attribute("#panel-history", "data-differing")) >= 1
    assert "pressure_kpa" in differs.first.text_content()

    page.locator(f"#hist-table tbody tr[data-id='{near}'] a.view").click()
    page.wait_for_function(
        f"document.querySelector('#panel-trialview')?.dataset.trial === '{near}'")
    page.fill("#tv-tags", "playback, looked-at")
    page.fill("#tv-note", "seen in the trial view")
    page.click("#tv-meta button")
    page.wait_for_function("document.querySelector('#tv-msg').textContent === 'saved'")
    t = server.request("GET", f"/api/trials/{near}")
    assert t["tags"] == ["playback", "looked-at"] and t["note"] == "seen in the trial view"
    page.fill("#tv-tags", "bad,,tag!")
    page.click("#tv-meta button")
    page.wait_for_function("document.querySelector('#tv-msg').textContent.includes('tags')")
    page.click("#tv-close")
    # The refused PATCH is the browser's one logged 422; nothing else went wrong.
    assert [e for e in page.errors if "status of 422" not in e] == [], page.errors


def test_reload_shows_the_live_target_and_marker_tab_counts_from_one(page, server):
    server.request("PUT", "/api/target", {"from_pressure_kpa": [7, 0]})
    page.reload()
    page.wait_for_function("window.softarm && window.softarm.connection === 'connected'",
                           timeout=20000)
    page.wait_for_function("document.querySelector('#target-summary').textContent"
                           ".includes('7.0 / 0.0 kPa')", timeout=10000)
    # A bad 4th angle: the message names θ4 (as the box is labelled), not index 3.
    page.click(".tab[data-tab=markers]")
    page.fill("[data-marker='3']", "99")
    page.click("#target-set")
    page.wait_for_function("document.querySelector('#target-msg').textContent.includes('θ4')",
                           timeout=5000)
    assert "theta_markers_rad[3]" not in page.text_content("#target-msg")
    assert "invalid" in page.get_attribute("[data-marker='3']", "class")
    assert "rad" in page.text_content("#panel-target .tab-body[data-tab-body=markers]")
    page.click(".tab[data-tab=pressure]")


def test_the_selection_is_what_is_ticked_and_the_diff_shows_what_differs_first(page, server):
    """Issue 36: after a refresh two rows were ticked while the button read "Overlay 3
    selected" and Diff stayed disabled, with no way to clear; the diff listed ~90 identical rig
    keys before the one that differed."""
    near, far_a, _far_b = server.ids
    page.errors.clear()  # the tab is the module's: an earlier test's refused PATCH is logged
    page.fill("#hf-q", "")
    page.click("#hist-filters button[type=submit]")
    page.wait_for_function(
        "document.querySelectorAll('#hist-table tbody tr[data-id]').length === 3")
    if page.locator("#hist-clear").is_enabled():
        page.click("#hist-clear")
    for tid in (near, far_a):
        page.locator(f"#hist-table tbody tr[data-id='{tid}'] input[type=checkbox]").check()
    assert page.inner_text("#hist-clear") == "Clear selection (2)"
    assert page.locator("#hist-diff").is_enabled()
    # Near leaves the page: it leaves the selection, which is what the ticks say.
    page.fill("#hf-q", "far")
    page.click("#hist-filters button[type=submit]")
    page.wait_for_function(
        "document.querySelectorAll('#hist-table tbody tr[data-id]').length === 2")
    ticked = page.eval_on_selector_all("#hist-table tbody input[type=checkbox]:checked",
                                       "els => els.length")
    assert ticked == 1 == page.evaluate("window.softarm.history.selected.size")
    assert page.inner_text("#hist-clear") == "Clear selection (1)"
    assert page.locator("#hist-overlay").is_disabled() and page.locator("#hist-diff").is_disabled()
    page.click("#hist-clear")
    assert page.evaluate("window.softarm.history.selected.size") == 0
    assert page.eval_on_selector_all("#hist-table tbody input:checked", "els => els.length") == 0
    assert page.locator("#hist-clear").is_disabled()

    page.fill("#hf-q", "")
    page.click("#hist-filters button[type=submit]")
    page.wait_for_function(
        "document.querySelectorAll('#hist-table tbody tr[data-id]').length === 3")
    for tid in (near, far_a):
        page.locator(f"#hist-table tbody tr[data-id='{tid}'] input[type=checkbox]").check()
    page.click("#hist-diff")
    page.wait_for_function(
        "document.querySelector('#detail-title').textContent.startsWith('Settings')")
    rows = page.locator("#chart-detail tbody tr")
    assert "differs" in rows.first.get_attribute("class")
    assert "pressure_kpa" in rows.first.text_content()
    # The identical ones are folded: one row per part says how many, and opens them.
    fold = page.locator("#chart-detail tr.diff-fold[data-part=rig]")
    assert "identical setting" in fold.text_content()
    hidden = page.locator("#chart-detail tr.same[data-part=rig]")
    n = hidden.count()
    assert n > 10 and not hidden.first.is_visible()
    assert f"{n} identical settings" in fold.text_content()
    fold.locator("button").click()
    assert hidden.first.is_visible() and hidden.last.is_visible()
    fold.locator("button").click()
    assert not hidden.first.is_visible()
    page.locator("#panel-history").screenshot(path=SHOT_DIR / "softarm-diff-folded.png")
    page.click("#hist-clear")
    assert page.errors == [], page.errors


def test_playback_plots_at_1280_have_y_ticks_and_read_the_scrubbers_instant(page, server):
    """Issue 36: at 1280 px the pressure and θ plots had one y tick ("0"), and their readouts
    said "—" unless hovered, even with the scrubber placed."""
    page.errors.clear()
    page.set_viewport_size({"width": 1280, "height": 800})
    try:
        tid = server.ids[1]
        page.evaluate(f"window.softarm.trialView.open({tid})")
        page.wait_for_function(
            f"document.querySelector('#panel-trialview').dataset.trial === '{tid}'")
        page.mouse.move(2, 2)  # off every plot: the readouts are the scrubber's
        page.evaluate("window.softarm.trialView.seek(1.0)")
        plots = page.evaluate("""() => window.softarm.trialView.plots.map((p) => ({
            ticks: (p.chart.axes[1]._splits || []).length,
            idx: p.chart.legend.idx,
            t: p.t[p.chart.legend.idx],
            values: [...p.el.querySelectorAll('.u-legend .u-series:not(:first-child) .u-value')]
                .map((e) => e.textContent.trim())}))""")
        sample_ts = page.evaluate("window.softarm.trialView.sampleTs")
        at = max(i for i, t in enumerate(sample_ts) if t <= 1.0 + 1e-9)
        for name, p in zip(PLOTS, plots, strict=True):
            assert p["ticks"] >= 3, (name, p)
            assert p["idx"] == at, (name, p)
            assert p["values"] and all(v not in ("", "—", "--") for v in p["values"]), (name, p)
        page.locator("#panel-trialview").screenshot(path=SHOT_DIR / "softarm-playback-1280.png")
        page.click("#tv-close")
    finally:
        page.set_viewport_size({"width": 1600, "height": 1000})
    assert page.errors == [], page.errors
