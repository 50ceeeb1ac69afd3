"""A live lab server for the server tests: uvicorn on a free loopback port in a thread, a
temporary SQLite file, viser off unless asked, and small waiting helpers. Used by
tests/test_server_*.py through the real HTTP and websocket stack."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import uvicorn

from app.server.api.http_server import server_config
from app.server.api.main import create_app
from app.server.settings import Settings

TOKEN = "test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float = 20.0, interval_s: float = 0.02, what: str = ""):
    """Poll ``predicate`` until it returns something truthy; return that value."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what or predicate}")
        time.sleep(interval_s)


class LiveServer:
    def __init__(self, tmp_path: Path, **overrides: Any) -> None:
        # The default path users run (`make run`): the digital twin in its own process,
        # reached through SerialBoard on its pty and its shared-memory blocks. A test that
        # injects faults into the in-process SimBoard/SimCamera, or needs the lock-step sim's
        # speed-up, says twin=False. The state comes through the camera and the marker
        # estimator (state_source "vision"), as users get it (issue 33); a test that reads the
        # twin's true shape instead says state_source="truth" and why.
        # (A first flip to "vision" lost trials to a spurious stall: a torn read of the loop's
        # heartbeat, fixed in app/loop/heartbeat.py and caught by tests/server/test_heartbeat.py.)
        # The stall rule is 1 s here, not the product's 0.2 s: the tests share a loaded CI box
        # on which the loop process (no real-time priority by default) can wait longer than
        # 0.2 s for a CPU. The rule's own tests (test_loop_protocol.py) set 0.2 s.
        defaults: dict[str, Any] = dict(db=tmp_path / "lab.db", token=TOKEN, viser=False,
                                        state_source="vision", sim_speed=3.0, flush_s=0.2,
                                        twin=True, loop_stall_s=1.0)
        defaults.update(overrides)
        self.settings = Settings(**defaults)
        self.app = create_app(self.settings)
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.base = f"http://127.0.0.1:{self.port}"
        config = server_config(self.app, self.settings, log_level="warning", lifespan="on",
                               ws="websockets")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True)
        # 30 s: at load 14 on a 2-core box a tracking trial's samples once took over 10 s.
        self.http = httpx.Client(base_url=self.base, headers=AUTH, timeout=30.0)
        self.anon = httpx.Client(base_url=self.base, timeout=10.0)

    @property
    def lab(self):
        return self.app.state.lab

    def __enter__(self) -> LiveServer:
        self.thread.start()
        try:
            # Generous: a loaded box starts the twin and the loop process slowly.
            wait_for(lambda: self.server.started, 60.0, what="uvicorn start")
            wait_for(lambda: self.lab.hub.latest is not None, 30.0, what="first snapshot")
        except BaseException:
            # A server still starting would start its twin and loop process after the test
            # gave up, and nobody would stop them (each holds a CPU share): stop it here.
            self.server.should_exit = True
            self.thread.join(120.0)
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.http.close()
        self.anon.close()
        self.server.should_exit = True
        self.thread.join(10.0)
        self.sock.close()

    # -- helpers -----------------------------------------------------------------------------
    def ws_url(self, token: str | None = TOKEN) -> str:
        q = f"?token={token}" if token is not None else ""
        return f"ws://127.0.0.1:{self.port}/ws/telemetry{q}"

    def state(self) -> dict:
        r = self.http.get("/api/state")
        r.raise_for_status()
        return r.json()

    def trial(self, trial_id: int) -> dict:
        r = self.http.get(f"/api/trials/{trial_id}")
        r.raise_for_status()
        return r.json()

    def start_trial(self, **body: Any) -> int:
        body.setdefault("name", "t")
        r = self.http.post("/api/trials", json=body)
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def wait_trial_end(self, trial_id: int, timeout_s: float = 30.0) -> dict:
        def done():
            t = self.trial(trial_id)
            return t if t["status"] != "running" else None
        return wait_for(done, timeout_s, 0.05, f"trial {trial_id} to end")

    def wait_reach(self, trial_id: int, timeout_s: float = 60.0) -> dict:
        """The target's reach on the trial's record, once the search after its start is done
        (it runs after the 201, so a loaded box only makes it later)."""
        return wait_for(lambda: self.trial(trial_id)["reach"], timeout_s, 0.05,
                        f"the target's reach of trial {trial_id}")

    def wait_samples(self, trial_id: int, n: int = 1) -> dict:
        self.lab.recorder.flush()
        return wait_for(lambda: (t := self.trial(trial_id))["samples_count"] >= n and t,
                        20.0, 0.05, f"{n} samples of trial {trial_id}")

    def events(self) -> list[dict]:
        return list(self.lab.hub.events_log)


def raw_json(client: httpx.Client, method: str, url: str, text: str) -> httpx.Response:
    """Send a body as given (e.g. with NaN, which json.dumps of a dict would refuse)."""
    return client.request(method, url, content=text.encode(),
                          headers={"Content-Type": "application/json"})


def parse(text: str) -> Any:
    return json.loads(text)
