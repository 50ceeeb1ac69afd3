"""The fixtures every browser module shares: the one headless Chromium (browser_harness keeps
it across modules) and a fresh tab on the module's own ``server`` fixture, connected. A module
that needs another tab (a viewport, no dashboard) defines its own ``page``."""

from __future__ import annotations

import pytest

from tests.helpers.browser_harness import browser_for, open_page


@pytest.fixture(scope="module")
def browser(request):
    return browser_for(request)


@pytest.fixture(scope="module")
def page(browser, server):
    """A fresh tab on the dashboard, with the token, connected; collects console errors.
    viser's WebGL client is a stand-in page (it would take the CPU the loop needs)."""
    context, pg = open_page(browser, server)
    yield pg
    context.close()
