"""Shared by the browser tests: find Debian's Chromium (skip, or fail when
SOFTARM_REQUIRE_BROWSER=1), one headless Chromium for all of them (`browser_for`), a dashboard
tab (`open_page`), and `softarm serve` as a subprocess with a small REST client.
Never downloads a browser (`playwright install`)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "browser-test-token-42"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]
VIEWPORT = {"width": 1600, "height": 1000}
# Where the tests leave their pictures to look at: the temporary directory, or
# SOFTARM_SCREENSHOT_DIR (several checkouts on one machine would overwrite each other's).
SHOT_DIR = Path(os.environ.get("SOFTARM_SCREENSHOT_DIR") or tempfile.gettempdir())


def _chromium() -> str | None:
    candidates = ("/usr/bin/chromium", shutil.which("chromium"), shutil.which("chromium-browser"))
    for candidate in candidates:
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


def _unavailable(reason: str):
    if os.environ.get("SOFTARM_REQUIRE_BROWSER") == "1":
        pytest.fail(f"browser tests required (SOFTARM_REQUIRE_BROWSER=1) but {reason}")
    pytest.skip(f"browser tests skipped: {reason} (install Debian's chromium to run them)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _softarm_cmd() -> list[str]:
    script = Path(sys.executable).with_name("softarm")
    if script.is_file():
        return [str(script)]
    return [sys.executable, "-m", "app.cli"]


class Server:
    """`softarm serve` on the sim rig in a subprocess, with a small REST client."""

    def __init__(self, tmp: Path, rig: Path | None = None, viser: bool = True,
                 env: dict[str, str] | None = None) -> None:
        self.tmp = tmp
        self.env = env or {}
        self.rig = rig or ROOT / "rigs" / "sim.toml"
        self.viser = viser
        self.port = _free_port()
        self.viser_port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log_path = tmp / "server.log"
        self.start()

    def start(self) -> None:
        self.log = open(self.log_path, "a")  # noqa: SIM115 - closed in stop()
        # The in-process sim (lock-step, exact periods) unless asked: the dashboard tests read
        # trial timings and sweeps that a real-time twin on a loaded box makes ragged; the twin
        # process has its own tests (tests/server/test_twin.py).
        env = {**os.environ, "SOFTARM_TOKEN": TOKEN,
               "SOFTARM_TWIN": os.environ.get("SOFTARM_TWIN", "false"), **self.env}
        self.proc = subprocess.Popen(
            [*_softarm_cmd(), "serve", "--rig", str(self.rig), "--port", str(self.port),
             *(["--viser-port", str(self.viser_port)] if self.viser else ["--no-viser"]),
             "--db", str(self.tmp / "lab.db")],
            cwd=ROOT, env=env, stdout=self.log, stderr=subprocess.STDOUT)

    def wait_healthy(self, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"softarm serve exited ({self.proc.returncode}):\n{self.logs()}")
            try:
                health = self.request("GET", "/api/health")
                if health.get("status") == "ok":
                    return health
            except (OSError, urllib.error.URLError, ValueError):
                pass
            time.sleep(0.2)
        raise RuntimeError(f"softarm serve not healthy after {timeout_s} s:\n{self.logs()}")

    def request(self, method: str, path: str, body=None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method, headers={
            "Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as res:
            return json.loads(res.read() or b"null")

    def error(self, method: str, path: str, body) -> tuple[int, dict]:
        """The status and JSON body of a request that is expected to fail."""
        try:
            self.request(method, path, body)
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read())
        raise AssertionError(f"{method} {path} {body} did not fail")

    def wait_still(self, tol_rad: float = 0.003, over_s: float = 0.5,
                   timeout_s: float = 20.0) -> dict:
        """Until the arm's estimated shape moves less than ``tol_rad`` at every marker over
        ``over_s`` of the loop's own time (the chain stops swinging); the last state."""
        deadline = time.monotonic() + timeout_s
        ref = self.request("GET", "/api/state")
        while True:
            s = self.request("GET", "/api/state")
            a, b = ref.get("theta_markers_rad"), s.get("theta_markers_rad")
            if a is None or b is None or s["t"] < ref["t"]:
                ref = s
            elif s["t"] - ref["t"] >= over_s:
                if max(abs(x - y) for x, y in zip(a, b, strict=True)) < tol_rad:
                    return s
                ref = s
            assert time.monotonic() < deadline, f"the arm did not come to rest: {s}"
            time.sleep(0.05)

    def logs(self) -> str:
        self.log.flush()
        return self.log_path.read_text()[-4000:]

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self.log.close()




def require_chromium() -> str:
    """The Chromium executable, or skip (fail under SOFTARM_REQUIRE_BROWSER=1)."""
    path = _chromium()
    if path is None:
        _unavailable("no Chromium at /usr/bin/chromium or `chromium` on PATH")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _unavailable("the playwright Python package is not installed")
    return path


# -- one Chromium for every browser test module --------------------------------------------------
# Launched by the first module that asks and closed after the last module (in this run's order)
# that is marked `browser`: a Playwright left running would hold its event loop in this thread,
# and every later test that calls asyncio.run() would fail.

_shared: dict = {}


def _last_browser_module(module) -> bool:
    items = module.session.items
    mine = [i for i, it in enumerate(items) if it.getparent(type(module)) is module]
    later = items[max(mine) + 1:] if mine else []
    return not any(it.get_closest_marker("browser") for it in later)


def browser_for(request):
    """The shared headless Chromium, for a module-scoped fixture: ``yield browser_for(request)``.
    The module's own contexts are its business; the browser outlives it unless it is the last."""
    if "browser" not in _shared:
        path = require_chromium()
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        try:
            _shared["browser"] = pw.chromium.launch(executable_path=path, headless=True,
                                                    args=CHROMIUM_ARGS)
        except Exception:
            pw.stop()
            raise
        _shared["playwright"] = pw
    module = request.node

    def done() -> None:
        if _last_browser_module(module):
            close_shared_browser()

    request.addfinalizer(done)
    return _shared["browser"]


def close_shared_browser() -> None:
    browser = _shared.pop("browser", None)
    pw = _shared.pop("playwright", None)
    if browser is not None:
        browser.close()
    if pw is not None:
        pw.stop()


VISER_STAND_IN = "<!doctype html><title>viser stand-in</title>"


def new_context(browser, server, real_viser: bool = False):
    """A browser context at VIEWPORT. viser's WebGL client renders in software here and would
    take the CPU the sim loop needs, so unless asked for it is a stand-in page at its address
    (``context.unroute`` the viser URL to get the real one back)."""
    context = browser.new_context(viewport=VIEWPORT)
    if not real_viser:
        context.route(f"http://127.0.0.1:{server.viser_port}/**", lambda route: route.fulfill(
            status=200, content_type="text/html", body=VISER_STAND_IN))
    return context


def collect_errors(pg) -> None:
    """``pg.errors``: the page's console errors and uncaught exceptions, as they happen."""
    pg.errors = []
    pg.on("console", lambda m: pg.errors.append(f"console.{m.type}: {m.text} @ {m.location}")
          if m.type == "error" else None)
    pg.on("pageerror", lambda e: pg.errors.append(f"pageerror: {e}"))


def open_page(browser, server, path: str = "/", real_viser: bool = False):
    """(context, page): a new tab on ``path`` with the token, connected to the telemetry socket
    and holding a snapshot; ``page.errors`` collects console errors."""
    context = new_context(browser, server, real_viser)
    pg = context.new_page()
    collect_errors(pg)
    sep = "&" if "?" in path else "?"
    pg.goto(f"{server.base}{path}{sep}token={TOKEN}")
    try:
        pg.wait_for_function("window.softarm && window.softarm.connection === 'connected'"
                             " && window.softarm.snapshot", timeout=20000)
    except Exception as exc:
        status = pg.evaluate("window.softarm ? window.softarm.connection : 'no app'")
        context.close()
        raise AssertionError(f"{path} did not connect (link: {status}); page errors: "
                             f"{pg.errors}\nserver log:\n{server.logs()}") from exc
    return context, pg
