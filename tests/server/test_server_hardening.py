"""The server hardened (issue 13): an e-stop nothing can starve and that needs no token, capped
camera streams, the stored token, strict and ranged input, ids beyond the database's range,
deep JSON, Host/Origin checks, and a websocket whose ``seq`` only increases."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat

import httpx
import pytest
import websockets

from app.server.settings import Settings
from app.server.telemetry import TelemetryHub
from tests.helpers.server_harness import AUTH, TOKEN, LiveServer, raw_json, wait_for

# A hang detector only: the e-stop answers in milliseconds on a quiet box.
HANG_S = 10.0


def _open_stream(port: int, fps: float = 0.2) -> tuple[socket.socket, int]:
    """A raw camera stream request; returns the socket (held open) and the status code."""
    s = socket.create_connection(("127.0.0.1", port), timeout=HANG_S)
    s.sendall(f"GET /api/camera.mjpeg?fps={fps} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
              "\r\n".encode())
    head = b""
    while b"\r\n" not in head:
        chunk = s.recv(256)
        if not chunk:
            break
        head += chunk
    return s, int(head.split(b" ", 2)[1])


def test_estop_is_answered_and_vents_under_40_open_camera_streams(tmp_path):
    with LiveServer(tmp_path, state_source="vision", sim_speed=1.0, twin=False,
                    camera_streams_per_client=40, camera_streams_max=40) as srv:
        wait_for(lambda: srv.lab.runner.latest_view is not None, 20.0, what="a camera frame")
        assert srv.http.post("/api/pressure", json={"pressure_kpa": [10, 0]}).status_code == 200
        streams = [_open_stream(srv.port) for _ in range(40)]
        try:
            # The last slot is kept for a client with the token (issue 35): 39 without it.
            assert [code for _s, code in streams] == [200] * 39 + [429]
            with httpx.Client(base_url=srv.base, timeout=HANG_S) as anon:
                assert anon.get("/api/health").json()["status"] == "ok"
                r = anon.post("/api/estop")  # no token: stopping is always safe
            assert r.status_code == 200 and r.json()["state"] == "estop"
            assert r.json()["vented_by"] == "loop"  # answered once the loop vented
            board = srv.lab.rig.board
            assert not board.status().armed and list(board.commanded_pa) == [0.0, 0.0]
            wait_for(lambda: srv.lab.runner.state == "estop", HANG_S, what="estop state")
        finally:
            for s, _code in streams:
                s.close()
        slots = srv.lab.extras["camera_http"][1]
        wait_for(lambda: slots.open == 0, HANG_S, what="stream slots released")


def test_camera_streams_are_capped_per_client_and_in_all(tmp_path):
    with LiveServer(tmp_path, state_source="vision", sim_speed=1.0,
                    camera_streams_per_client=2, camera_streams_max=3) as srv:
        held = [_open_stream(srv.port) for _ in range(3)]
        try:
            assert [c for _s, c in held] == [200, 200, 429]  # per client (all are 127.0.0.1)
            r = srv.anon.get("/api/camera.mjpeg")
            assert r.status_code == 429 and "without the token" in r.json()["detail"]
        finally:
            for s, _c in held:
                s.close()
        slots = srv.lab.extras["camera_http"][1]
        wait_for(lambda: slots.open == 0, HANG_S, what="stream slots released")
        slots.per_client = 10
        more = [_open_stream(srv.port) for _ in range(4)]
        try:
            # The server's cap, its last slot kept for a client with the token (issue 35).
            assert [c for _s, c in more] == [200, 200, 429, 429]
        finally:
            for s, _c in more:
                s.close()


def test_estop_needs_no_token_but_resume_does(tmp_path):
    with LiveServer(tmp_path) as srv:
        tid = srv.start_trial(target={"from_pressure_kpa": [8, 0]}, timeout_s=30)
        # A stale token (an open dashboard after a token change) must not block the stop.
        r = srv.anon.post("/api/estop", headers={"Authorization": "Bearer stale-token-x"})
        assert r.status_code == 200
        t = srv.wait_trial_end(tid)
        assert t["status"] == "aborted" and t["reason"] == "e-stop"
        assert srv.anon.post("/api/resume").status_code == 401
        assert srv.http.post("/api/resume").json() == {"state": "idle"}


def test_the_token_is_stored_once_owner_only_and_the_environment_overrides(tmp_path,
                                                                           monkeypatch):
    monkeypatch.delenv("SOFTARM_TOKEN", raising=False)
    db = tmp_path / "data" / "lab.db"
    first = Settings(db=db).with_token().token
    path = tmp_path / "data" / "token"
    assert path.read_text().strip() == first
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert Settings(db=db).with_token().token == first  # a restart keeps it
    os.chmod(path, 0o644)
    assert Settings(db=db).with_token().token == first
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    monkeypatch.setenv("SOFTARM_TOKEN", "from-the-environment")
    assert Settings(db=db).with_token().token == "from-the-environment"
    assert path.read_text().strip() == first


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("hard")) as s:
        yield s


STRICT = [
    ("POST", "/api/pressure", '{"pressure_kpa": [true, false]}', "pressure_kpa[0]"),
    ("POST", "/api/pressure", '{"pressure_kpa": ["1", 0]}', "pressure_kpa[0]"),
    ("POST", "/api/trials", '{"name": "x", "timeout_s": "10"}', "timeout_s"),
    ("POST", "/api/trials", '{"name": "x", "timeout_s": 5e-324}', "timeout_s"),
    ("POST", "/api/trials", '{"name": "x", "timeout_s": 0.01}', "one loop period"),
    ("POST", "/api/trials", '{"name": 5}', "name"),
    ("PUT", "/api/controller", '{"regularization": 1e308}', "regularization"),
    ("PUT", "/api/controller", '{"regularization": 0}', "regularization"),
    ("PUT", "/api/controller", '{"gain_lower_bound": 1e300}', "gain_lower_bound"),
    ("PUT", "/api/controller", '{"stop_error": true}', "stop_error"),
    ("PUT", "/api/controller", '{"mode": 1}', "mode"),
    ("PUT", "/api/target", '{"theta_markers_rad": [1e300,0,0,0,0,0,0,0,0,0]}',
     "theta_markers_rad[0]"),
    ("PUT", "/api/target", '{"capture": 1}', "capture"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [1e6, 0]}', "from_pressure_kpa[0]"),
    ("POST", "/api/calibrations", '{"settle_timeout_s": 0.001}', "one loop period"),
    ("POST", "/api/calibrations", '{"average_frames": 2.5}', "average_frames"),
]


@pytest.mark.parametrize("method,url,body,field", STRICT, ids=[f"{m} {u} {b}"
                                                              for m, u, b, _ in STRICT])
def test_strict_types_and_ranges(srv, method, url, body, field):
    before = (srv.http.get("/api/controller").json(), srv.http.get("/api/trials").json())
    r = raw_json(srv.http, method, url, body)
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"] and r.json()["errors"], r.text
    assert (srv.http.get("/api/controller").json(), srv.http.get("/api/trials").json()) == before


@pytest.mark.parametrize("path", ["/api/trials/9223372036854775808",
                                  "/api/trials/99999999999999999999999",
                                  "/api/trials/9223372036854775807/samples",
                                  "/api/calibrations/9223372036854775808"])
def test_ids_beyond_the_database_range_are_unknown(srv, path):
    r = srv.http.get(path)
    assert r.status_code == 404, r.text
    assert srv.http.post("/api/trials/9223372036854775808/stop").status_code == 404


def test_offsets_beyond_the_database_range_are_422(srv):
    for offset in (2**63, 2**53 + 1):
        r = srv.http.get("/api/trials", params={"offset": offset})
        assert r.status_code == 422 and "offset" in r.json()["detail"]
    assert srv.http.get("/api/trials", params={"offset": 2**53}).json() == []


def test_deeply_nested_json_is_422_in_the_error_format(srv):
    r = raw_json(srv.http, "PUT", "/api/target", "[" * 100_000 + "]" * 100_000)
    assert r.status_code == 422, r.text
    body = r.json()
    assert isinstance(body["detail"], str) and body["errors"][0]["field"] == "body"


def test_a_foreign_host_or_origin_is_refused(srv):
    r = srv.anon.get("/api/state", headers={"Host": "evil.example:8000"})
    assert r.status_code == 421
    r = srv.anon.get("/api/state", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403
    # Stopping is always safe: a cross-origin e-stop is taken (issue 35), not refused.
    r = srv.anon.post("/api/estop", headers={"Origin": "http://evil.example"})
    assert r.status_code == 200 and r.json()["state"] == "estop"
    wait_for(lambda: srv.lab.runner.state == "estop", 10.0, what="the e-stop's state")
    assert srv.http.post("/api/resume", json={"clear": "estop"}).status_code == 200
    r = srv.anon.get("/api/health", headers={"Origin": srv.base})
    assert r.status_code == 200
    r = srv.anon.get("/api/health", headers={"Host": f"localhost:{srv.port}"})
    assert r.status_code == 200

    async def handshake(origin):
        try:
            async with websockets.connect(srv.ws_url(TOKEN), origin=origin) as ws:
                return json.loads(await asyncio.wait_for(ws.recv(), 5))["type"]
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    assert asyncio.run(handshake("http://evil.example")) == 403
    assert asyncio.run(handshake(srv.base)) == "snapshot"


def test_resume_with_the_board_gone_is_409(tmp_path):
    # The loop as a thread of this process: the test replaces its board's arm().
    with LiveServer(tmp_path, loop_process=False) as srv:
        board = srv.lab.rig.board
        assert srv.http.post("/api/estop").status_code == 200
        original = board.arm

        def gone():
            raise OSError("board unplugged")

        board.arm = gone
        try:
            r = srv.http.post("/api/resume")
            assert r.status_code == 409 and "board unplugged" in r.json()["detail"], r.text
            assert srv.lab.runner.state == "estop"
        finally:
            board.arm = original
        assert srv.http.post("/api/resume", headers=AUTH).json() == {"state": "idle"}


def test_a_new_subscriber_never_sees_a_snapshot_twice_or_older_events():
    async def run():
        hub = TelemetryHub(4)
        hub.attach(asyncio.get_running_loop())
        hub.publish_event("fault")       # pending, seq 1
        hub.publish_snapshot({"type": "snapshot"})  # pending, seq 2: also the latest
        sub = hub.subscribe()            # gets seq 2 at once
        await asyncio.sleep(0.01)        # the scheduled delivery runs
        first = [json.loads(t)["seq"] for t in sub.next_batch()]
        hub.publish_snapshot({"type": "snapshot"})
        await asyncio.sleep(0.01)
        return first + [json.loads(t)["seq"] for t in sub.next_batch()]

    assert asyncio.run(run()) == [2, 3]
