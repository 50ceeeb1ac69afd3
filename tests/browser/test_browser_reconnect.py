"""A telemetry reconnect in Chromium (issue 24, item 5): the socket is dropped once by the
page's route; while it is down STATE says what the link says (not "DISCONNECTED" beside LINK
"reconnecting"), and when it is back the embedded 3D view is not reloaded (viser's own client
reconnects by itself; the reload left it blank or "Inactive"). Same skip/require rules as
tests/browser/test_browser_dashboard.py."""

from __future__ import annotations

import pytest

from tests.helpers.browser_harness import TOKEN, Server, new_context

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("browser-reconnect"))
    try:
        srv.wait_healthy()
        yield srv
    finally:
        srv.stop()


def test_a_reconnect_keeps_the_3d_view_and_says_reconnecting(browser, server):
    context = new_context(browser, server)
    sockets = []

    def route(ws) -> None:
        # Each socket relayed to the server; the test closes the first (a dropped link).
        sockets.append(ws)
        ws.connect_to_server()

    context.route_web_socket("**/ws/telemetry*", route)
    page = context.new_page()
    page.goto(f"{server.base}/?token={TOKEN}")
    page.wait_for_function("window.softarm && window.softarm.connection === 'connected'"
                           " && window.softarm.snapshot", timeout=20000)
    page.wait_for_function("document.querySelector('#viser').src !== ''")
    page.evaluate("""() => {
        window.viserLoads = 0;
        document.querySelector('#viser').addEventListener('load', () => window.viserLoads++);
    }""")
    src = page.get_attribute("#viser", "src")
    sockets[0].close(code=1011, reason="test: link dropped")
    page.wait_for_function("window.softarm.connection !== 'connected'", timeout=10000)
    link = page.locator("#sb-conn-text").inner_text()
    assert page.locator("#sb-state").inner_text() == link.upper(), link
    page.wait_for_function("window.softarm.connection === 'connected'", timeout=20000)
    assert len(sockets) >= 2
    page.wait_for_timeout(1500)  # a reload, if any, would have started and fired by now
    assert page.evaluate("window.viserLoads") == 0
    assert page.get_attribute("#viser", "src") == src
    assert page.locator("#viser-overlay").is_hidden()
    context.close()
