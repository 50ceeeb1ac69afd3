"""Choosing a controller on the dashboard (issue 37), in Chromium: the Trial panel lists the
server's controllers (GET /api/controllers: the built-ins, the example package's tip-p, a
package that does not load greyed out), draws the chosen one's parameters as typed inputs
holding their defaults; a bad parameter shows the server's 409 next to the form and starts
nothing; a good choice runs a trial whose controller (name, version, parameters) the history
row and the trial detail name, and the queue's "Add target" takes the same choice. Writes
softarm-controller-form.png (the Trial panel with tip-p chosen), softarm-controller-refused.png
(its 409 shown) and softarm-controller-history.png (the row and the detail) into SHOT_DIR."""

from __future__ import annotations

import time

import pytest

from tests.helpers.browser_harness import SHOT_DIR, Server, open_page
from tests.helpers.plugins import install, write_dist

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "softarm-controller-form.png"
OPTIONS = "[...document.querySelectorAll('#trial-controller option')]"


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    """`softarm serve` (the in-process sim at 3x) with the example package, the tests'
    misbehaving controller and a broken package installed (PYTHONPATH reaches the server)."""
    tmp = tmp_path_factory.mktemp("controllers-server")
    with pytest.MonkeyPatch.context() as mp:
        write_dist(tmp / "site", "softarm-test-broken", "0.0.1",
                   {"test-broken": "no_such_module_for_softarm:Nothing"})
        install(mp, tmp / "site")
        srv = Server(tmp, env={"SOFTARM_SIM_SPEED": "3"})  # viser: a stand-in page
        try:
            srv.wait_healthy()
            yield srv
        finally:
            srv.stop()


@pytest.fixture(scope="module")
def page(browser, server):
    context, pg = open_page(browser, server)
    # Waits on conditions, generously: a starved box makes them later, not different.
    pg.set_default_timeout(60000)
    pg.wait_for_function(f"{OPTIONS}.some((o) => o.value === 'tip-p')")
    yield pg
    context.close()


def _trials(server) -> list[int]:
    """The newest trials' ids (the history's first page)."""
    return [t["id"] for t in server.request("GET", "/api/trials?limit=10")]


def _choose_tip_p(page) -> None:
    page.select_option("#trial-controller", "tip-p")
    page.wait_for_selector("#ctl-param-gain_pa_per_rad")


def test_the_form_offers_each_controller_with_its_parameters(page):
    options = page.evaluate(f"{OPTIONS}.map((o) => [o.value, o.textContent, o.disabled])")
    values = [o[0] for o in options]
    # The paper's QP as before (no name sent) is the default, then the server's list.
    assert page.input_value("#trial-controller") == "" and values[:3] == ["", "paper-p",
                                                                          "paper-pd"]
    assert ["tip-p", "tip-p 0.1.0", False] in options
    assert ["test-broken", "test-broken (does not load)", True] in options
    _choose_tip_p(page)
    assert page.input_value("#ctl-param-gain_pa_per_rad") == "20000"
    assert page.get_attribute("#ctl-param-gain_pa_per_rad", "inputmode") == "decimal"
    assert page.is_checked("#ctl-param-feedforward")
    about = page.inner_text("#trial-ctl-about")
    assert "plain proportional controller" in about and "softarm-tip-p" in about, about
    assert "Pa per rad" in page.inner_text("#trial-ctl-params")  # its docstring's words
    page.locator("#panel-trial").screenshot(path=str(SCREENSHOT))
    # A built-in without parameters says so; back to the default hides the form.
    page.select_option("#trial-controller", "paper-pd")
    assert "no parameters" in page.inner_text("#trial-ctl-params")
    page.select_option("#trial-controller", "")
    assert page.is_hidden("#trial-ctl-params")
    assert page.errors == [], "\n".join(page.errors)


@pytest.mark.parametrize("typed, words", [("-5", "gain_pa_per_rad: must be > 0"),
                                          ("fast", "gain_pa_per_rad: needs a number")])
def test_a_bad_parameter_shows_the_servers_409_and_starts_nothing(page, server, typed, words):
    before = _trials(server)
    seen = page.evaluate("window.softarm.events.length")
    page.click(".tab[data-tab=pressure]")
    page.fill("#tp-p1", "12")
    page.fill("#trial-name", "bad gain")
    _choose_tip_p(page)
    page.fill("#ctl-param-gain_pa_per_rad", typed)
    page.click("#trial-start")
    page.wait_for_function("document.querySelector('#trial-ctl-msg').textContent.includes("
                           f"{words!r})")
    msg = page.inner_text("#trial-ctl-msg")
    assert msg.startswith("controller.params") and "tip-p" in msg, msg
    assert "invalid" in page.get_attribute("#ctl-param-gain_pa_per_rad", "class")
    assert "not started" in page.inner_text("#trial-msg")
    page.locator("#panel-trial").screenshot(path=str(SHOT_DIR / "softarm-controller-refused.png"))
    # Nothing started: no record, no start event (the refusal came before either).
    assert _trials(server) == before
    assert not page.evaluate(f"window.softarm.events.slice({seen})"
                             ".some((e) => e.event === 'trial_started')")
    assert page.errors and all("status of 409" in e for e in page.errors), page.errors
    page.errors.clear()


def test_a_chosen_controller_runs_and_the_history_names_it(page, server):
    _choose_tip_p(page)
    page.click(".tab[data-tab=pressure]")
    page.fill("#tp-p1", "15")
    page.fill("#tp-p2", "0")
    page.fill("#trial-name", "tip-p from the dashboard")
    page.fill("#trial-timeout", "3")
    page.fill("#ctl-param-gain_pa_per_rad", "30000")
    seen = page.evaluate("window.softarm.events.length")
    page.click("#trial-start")
    started = f"window.softarm.events.slice({seen}).find((e) => e.event === 'trial_started')"
    page.wait_for_function(f"!!{started}")
    tid = page.evaluate(f"{started}.trial_id")
    deadline = time.monotonic() + 120  # lock-step at 3x: a starved box only makes it later
    while (trial := server.request("GET", f"/api/trials/{tid}"))["status"] == "running":
        assert time.monotonic() < deadline, trial
        time.sleep(0.2)
    assert trial["controller"]["name"] == "tip-p", trial["controller"]
    assert trial["controller"]["params"] == {"gain_pa_per_rad": 30000.0, "feedforward": True}
    page.evaluate("window.softarm.history.load()")
    name = f"#hist-table tbody tr[data-id='{tid}'] td.name"
    page.wait_for_function(
        f"document.querySelector(\"{name} .ctl\")?.textContent === 'tip-p 0.1.0'")
    assert page.get_attribute(f"#hist-table tbody tr[data-id='{tid}']", "data-controller") \
        == "tip-p"
    assert "gain_pa_per_rad 30000" in page.get_attribute(name, "title")
    page.click(f"#hist-table tbody tr[data-id='{tid}'] td.name")
    page.wait_for_function(f"document.querySelector('#detail-title').textContent.includes('#{tid}')")
    page.wait_for_function("document.querySelector('#detail-ctl').textContent.includes('tip-p')")
    detail = page.inner_text("#detail-ctl")
    assert "tip-p 0.1.0" in detail and "gain_pa_per_rad 30000" in detail, detail
    assert "feedforward true" in detail, detail
    page.locator("#panel-history").screenshot(path=str(SHOT_DIR / "softarm-controller-history.png"))
    assert page.errors == [], "\n".join(page.errors)


def test_the_queue_takes_the_trial_panels_choice(page, server):
    _choose_tip_p(page)
    page.fill("#ctl-param-gain_pa_per_rad", "25000")
    page.fill("#q-name", "queued tip-p")
    page.click("#q-add-target")
    row = "#q-table tbody tr[data-controller='tip-p']"
    page.wait_for_selector(row)
    assert "· tip-p" in page.inner_text(f"{row} td:nth-child(2)")
    items = server.request("GET", "/api/queue")["items"]
    queued = [it for it in items if it["status"] == "queued"]
    assert queued[-1]["spec"]["controller"] == {
        "name": "tip-p", "params": {"gain_pa_per_rad": 25000.0, "feedforward": True}}
    server.request("DELETE", "/api/queue/items?which=queued")
    assert page.errors == [], "\n".join(page.errors)


def test_a_learning_controllers_per_cycle_rms_is_live_and_in_playback(page, server):
    """The ilc on a periodic trajectory: the Trial panel shows each cycle's RMS while it
    runs (its per-period record, in the snapshot), and the record keeps them after. Writes
    softarm-ilc-live.png (the Trial panel mid-trial)."""
    periodic = {"kind": "periodic", "between": [{"from_pressure_kpa": [10, 0]},
                                                {"from_pressure_kpa": [0, 10]}],
                "frequency_hz": 0.5, "duration_s": 8.0}
    tid = server.request("POST", "/api/trials", {
        "name": "learn", "target": {"trajectory": periodic},
        "controller": {"name": "ilc", "params": {"warmup_s": 0.0}}})["id"]
    page.wait_for_function("""() => { const el = document.querySelector('#trial-cycles');
        return !el.hidden && /cycle [2-9].*RMS per cycle \\d.* → \\d/.test(el.textContent); }""")
    page.locator("#panel-trial").screenshot(path=str(SHOT_DIR / "softarm-ilc-live.png"))
    deadline = time.monotonic() + 60
    while server.request("GET", f"/api/trials/{tid}")["status"] == "running":
        assert time.monotonic() < deadline, "the ilc trial did not end"
        time.sleep(0.2)
    page.wait_for_function("document.querySelector('#trial-cycles').hidden")
    trial = server.request("GET", f"/api/trials/{tid}")
    assert trial["status"] == "completed" and len(trial["tracking"]["cycle_rms"]) >= 3, trial
