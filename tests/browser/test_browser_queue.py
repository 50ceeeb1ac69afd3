"""The dashboard's queue panel (static/js/queue.js) in Chromium against `softarm serve` on the
sim rig: the Fig. 6 button queues 15 trials under one campaign, a row moves and is removed
from the page, Start runs the queue, Pause now stops the running trial, and the panel shows
the state the server reports. Writes softarm-queue.png into SHOT_DIR (browser_harness).
Same skip/require rules as tests/browser/test_browser_dashboard.py."""

from __future__ import annotations

import pytest

from tests.helpers.browser_harness import SHOT_DIR, Server, open_page

pytestmark = pytest.mark.browser

SCREENSHOT = SHOT_DIR / "softarm-queue.png"


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("browser-queue"))
    try:
        srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


def test_the_queue_panel_builds_steers_and_shows_the_queue(browser, server):
    context, pg = open_page(browser, server)
    try:
        pg.click("#q-add-fig6")
        pg.wait_for_function("document.querySelectorAll('#q-table tbody tr').length === 15")
        q = server.request("GET", "/api/queue")
        assert [i["spec"]["name"] for i in q["items"]][:2] == ["Fig6 10 kPa #1", "Fig6 10 kPa #2"]
        assert all("campaign:fig6" in i["spec"]["tags"] for i in q["items"])
        # Move the second row up, remove the (new) first: the server's order follows the page.
        second = q["items"][1]["id"]
        pg.click(f"#q-table button[data-act=up][data-id='{second}']")
        pg.wait_for_function("document.querySelector('#q-table tbody tr td:nth-child(2)')"
                             ".textContent.startsWith('Fig6 10 kPa #2')")
        assert server.request("GET", "/api/queue")["items"][0]["id"] == second
        pg.click(f"#q-table button[data-act=remove][data-id='{second}']")
        pg.wait_for_function("document.querySelectorAll('#q-table tbody tr').length === 14")
        pg.click("#q-start")
        pg.wait_for_function("document.querySelector('#q-state').textContent === 'running'")
        pg.wait_for_function("[...document.querySelectorAll('#q-table tbody tr')]"
                             ".some(r => r.dataset.status === 'running')", timeout=60000)
        pg.click("#q-pause-now")
        pg.wait_for_function("document.querySelector('#q-state').textContent === 'paused'")
        pg.wait_for_function("[...document.querySelectorAll('#q-table tbody tr')]"
                             ".some(r => r.dataset.status === 'interrupted')", timeout=30000)
        assert pg.inner_text("#q-start") == "Resume"
        # "Pause after current": said while it is pausing, gone once the state says paused
        # (it stayed beside "paused", issue 36).
        pg.click("#q-start")
        pg.wait_for_function("document.querySelector('#q-state').textContent === 'running'")
        pg.click("#q-pause")
        pg.wait_for_function("document.querySelector('#q-msg').textContent"
                             " === 'pausing after the current item'")
        pg.wait_for_function("document.querySelector('#q-state').textContent === 'paused'",
                             timeout=120000)
        pg.wait_for_function("document.querySelector('#q-msg').textContent === ''")
        pg.locator("#panel-queue").screenshot(path=str(SCREENSHOT))
        assert pg.errors == []
    finally:
        context.close()
