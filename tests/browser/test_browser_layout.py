"""Nothing cut off, nothing moving (issue 36), at 1280×800 and 1600×900: P2's "kPa" inside the
Target panel, the history's filter selects and search box showing their whole text, its
tags · note column (a tracking trial's RMS and lag, a note) not clipped, and the panels in one
order whether the queue is empty or full (it sat above the Target panel at first and below the
history once it filled). Writes softarm-layout-<width>.png into SHOT_DIR to look at."""

from __future__ import annotations

import time

import pytest

from tests.helpers.browser_harness import SHOT_DIR, Server, open_page

pytestmark = pytest.mark.browser

SIZES = [(1280, 800), (1600, 900)]

# The width a control needs for its text: the text in the control's own font, plus its padding
# and (a select) the arrow. A control narrower than that cuts it ("trials + calibratio").
NEEDS = """(sel) => {
  const el = document.querySelector(sel);
  const cs = getComputedStyle(el);
  const text = el.tagName === 'SELECT' ? el.options[el.selectedIndex].text : el.placeholder;
  const ctx = document.createElement('canvas').getContext('2d');
  ctx.font = `${cs.fontWeight} ${cs.fontSize} ${cs.fontFamily}`;
  const pad = parseFloat(cs.paddingLeft) + parseFloat(cs.paddingRight)
    + parseFloat(cs.borderLeftWidth) + parseFloat(cs.borderRightWidth)
    + (el.tagName === 'SELECT' ? 20 : 0);
  return {text, need: ctx.measureText(text).width + pad, have: el.getBoundingClientRect().width};
}"""


@pytest.fixture(scope="module")
def server(browser, tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("layout-server"))
    try:
        srv.wait_healthy()
        trial = srv.request("POST", "/api/trials", {
            "name": "a trial with tags and a note", "target": {"from_pressure_kpa": [10, 0]},
            "timeout_s": 1.0, "tags": ["campaign:fig6", "follow-up", "10kPa"],
            "note": "following the S shape, see the lag"})
        deadline = time.monotonic() + 60
        while srv.request("GET", f"/api/trials/{trial['id']}")["status"] == "running":
            assert time.monotonic() < deadline
            time.sleep(0.2)
        yield srv
    finally:
        srv.stop()


@pytest.fixture(params=SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def page(request, browser, server):
    context, pg = open_page(browser, server)
    pg.set_viewport_size({"width": request.param[0], "height": request.param[1]})
    pg.width = request.param[0]
    pg.locator("#hist-table tbody tr[data-id]").first.wait_for(timeout=20000)
    yield pg
    context.close()


def _box(pg, sel: str) -> dict:
    return pg.locator(sel).first.bounding_box()


def _inside(inner: dict, outer: dict) -> bool:
    return inner["x"] >= outer["x"] - 0.5 and \
        inner["x"] + inner["width"] <= outer["x"] + outer["width"] + 0.5


def test_nothing_is_cut_off(page):
    panel = _box(page, "#panel-target")
    for i in (1, 2):
        unit = _box(page, f"#tp-inputs label:nth-child({i}) .unit")
        assert _inside(unit, panel), (page.width, i, unit, panel)
        assert page.inner_text(f"#tp-inputs label:nth-child({i}) .unit") == "kPa"
    for sel in ("#hf-status", "#hf-rig", "#hf-kind", "#hf-group", "#hf-q"):
        m = page.evaluate(NEEDS, sel)
        assert m["have"] >= m["need"] - 0.5, (page.width, sel, m)
    # The tags · note cell shows all it holds (it was cut to "car", "not").
    cell = page.evaluate("""() => { const td = document.querySelector('#hist-table tbody td.meta');
        const wrap = document.querySelector('.hist-table-wrap');
        return {cell: [td.scrollWidth, td.clientWidth], wrap: [wrap.scrollWidth, wrap.clientWidth],
                text: td.textContent}; }""")
    assert cell["cell"][0] <= cell["cell"][1], (page.width, cell)
    assert cell["wrap"][0] <= cell["wrap"][1], (page.width, cell)
    assert "see the lag" in cell["text"] and "follow-up" in cell["text"]
    assert _inside(_box(page, "#hist-table tbody td.meta"), _box(page, "#panel-history"))
    page.set_viewport_size({"width": page.width,
                            "height": page.evaluate("document.documentElement.scrollHeight")})
    page.screenshot(path=str(SHOT_DIR / f"softarm-layout-{page.width}.png"))
    assert page.errors == [], page.errors


def _order(pg) -> list[str]:
    ids = ["panel-target", "panel-queue", "panel-history"]
    tops = {i: pg.locator(f"#{i}").bounding_box()["y"] for i in ids}
    return sorted(ids, key=tops.get)


def test_the_panels_keep_their_order_as_the_queue_fills(page, server):
    server.request("DELETE", "/api/queue/items?which=queued")
    page.evaluate("window.softarm.queue.load()")
    page.wait_for_function("document.querySelectorAll('#q-table tbody tr').length === 0",
                           timeout=20000)
    empty = _order(page)
    controls = page.locator(".controls").bounding_box()
    queue = page.locator("#panel-queue").bounding_box()
    # Under the controls, above the history, across the page.
    assert queue["y"] >= controls["y"] + controls["height"] - 0.5, (controls, queue)
    assert empty == ["panel-target", "panel-queue", "panel-history"], empty
    page.click("#q-add-fig6")
    page.wait_for_function("document.querySelectorAll('#q-table tbody tr').length >= 15",
                           timeout=20000)
    assert _order(page) == empty
    server.request("DELETE", "/api/queue/items?which=queued")
