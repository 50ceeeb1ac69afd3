"""Shared by the browser tests: find Debian's Chromium (skip, or fail when
SOFTARM_REQUIRE_BROWSER=1), and run `softarm serve` as a subprocess with a small REST client.
Never downloads a browser (`playwright install`)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOKEN = "browser-test-token-42"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]
VIEWPORT = {"width": 1600, "height": 1000}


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

    def __init__(self, tmp: Path, rig: Path | None = None, viser: bool = True) -> None:
        self.tmp = tmp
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
        # process has its own tests (tests/test_twin.py).
        env = {**os.environ, "SOFTARM_TOKEN": TOKEN,
               "SOFTARM_TWIN": os.environ.get("SOFTARM_TWIN", "false")}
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
