"""Safety round 4 (issue 35): nothing a client sends can hold the e-stop, and every record and
message tells the truth. Each test here failed on the code before it:

- the telemetry websocket refuses frames above its limit (1009), text from a client without
  the token (1008) and floods from one with it (1008), on both of uvicorn's websocket
  protocols; the e-stop is answered while clients flood it with 1 MiB frames;
- a hard link to the database meets the first server's lock (its file's identity);
- the queue refuses what the start refuses (the same bad bodies fed to both);
- a twin stopped with SIGSTOP faults with a reason that says what the log says of the vent;
- a restart on a database that cannot be written is one line and exit 2;
- a cross-origin e-stop is taken, DELETE /api/health is 405, a tracking frequency too slow to
  move the target is refused, and a camera slot is kept for a client with the token.

No timing is asserted: ``HANG_S`` only tells a hang from an answer.
"""

from __future__ import annotations

import asyncio
import os
import resource
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import uvicorn
import websockets

from app.loop.twin_watch import stopped_reason
from app.server.api.errors import TooManyRequests
from app.server.api.http_server import WS_MAX_MESSAGE_BYTES, server_config
from app.server.api.routes.camera import StreamSlots
from app.server.api.routes.telemetry import MAX_MESSAGES_PER_S
from app.server.settings import Settings
from app.server.supervision.instance import InstanceLock, StartupError
from tests.helpers.server_harness import TOKEN, LiveServer, wait_for

# A hang detector only (these answers come in milliseconds on a quiet box).
HANG_S = 20.0
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("round4")) as live:
        yield live


@pytest.fixture(scope="module", params=["websockets", "websockets-sansio"])
def ws_srv(request, tmp_path_factory):
    """A live server on each of uvicorn's websocket protocols (the harness's legacy one, and
    the sans-I/O one ``softarm serve`` gets from ``auto``)."""
    live = LiveServer(tmp_path_factory.mktemp("ws"))
    config = server_config(live.app, live.settings, log_level="warning", lifespan="on",
                           ws=request.param)
    live.server = uvicorn.Server(config)
    live.thread = threading.Thread(target=live.server.run, kwargs={"sockets": [live.sock]},
                                   daemon=True)
    with live:
        yield live


async def _closed_with(ws) -> websockets.frames.Close | None:
    """Read (the snapshots keep coming) until the server closes, within HANG_S; the close
    frame it sent."""
    async def drain() -> None:
        while True:
            await ws.recv()

    try:
        await asyncio.wait_for(drain(), HANG_S)
    except websockets.ConnectionClosed as exc:
        return exc.rcvd
    except TimeoutError:
        raise AssertionError(f"the server did not close the socket within {HANG_S:g} s") \
            from None
    raise AssertionError("unreachable")


# -- 1. the telemetry websocket ----------------------------------------------------------------
def test_a_frame_above_the_limit_is_closed_with_1009(ws_srv):
    """uvicorn's 16 MiB default took 16 MiB text frames (inflated, decoded and queued on the
    event loop that answers the e-stop); 64 KiB is already refused, on its header."""
    async def go():
        async with websockets.connect(ws_srv.ws_url(TOKEN), max_size=None,
                                      compression=None) as ws:
            await asyncio.wait_for(ws.recv(), HANG_S)  # the first snapshot
            await ws.send("x" * (16 * WS_MAX_MESSAGE_BYTES))
            return await _closed_with(ws)

    rcvd = asyncio.run(go())
    assert rcvd is not None and rcvd.code == 1009, rcvd


def test_the_socket_does_not_offer_compression(ws_srv):
    """A client's compressed frame costs the event loop its inflated size: none is agreed."""
    async def go():
        async with websockets.connect(ws_srv.ws_url(TOKEN)) as ws:  # offers deflate
            await asyncio.wait_for(ws.recv(), HANG_S)
            return ws.response.headers.get("Sec-WebSocket-Extensions")

    assert asyncio.run(go()) is None


def test_text_from_a_client_without_the_token_is_closed_with_1008(ws_srv):
    """Reads need no token on loopback; sending anything does."""
    async def go():
        async with websockets.connect(ws_srv.ws_url(None), compression=None) as ws:
            await asyncio.wait_for(ws.recv(), HANG_S)
            await ws.send("hello")
            return await _closed_with(ws)

    rcvd = asyncio.run(go())
    assert rcvd is not None and rcvd.code == 1008 and "token" in rcvd.reason, rcvd


def test_a_client_with_the_token_may_not_flood(ws_srv):
    async def go():
        async with websockets.connect(ws_srv.ws_url(TOKEN), compression=None) as ws:
            await asyncio.wait_for(ws.recv(), HANG_S)
            await ws.send("one")  # a message or two is taken (and dropped)
            for _ in range(10 * MAX_MESSAGES_PER_S):
                await ws.send("x" * 100)
            return await _closed_with(ws)

    rcvd = asyncio.run(go())
    assert rcvd is not None and rcvd.code == 1008 and "a second" in rcvd.reason, rcvd


def test_the_estop_is_answered_while_clients_flood_the_socket(ws_srv):
    """Two clients sending 1 MiB frames in a loop (each connection refused on its first
    frame, and opened again): the e-stop is answered and the loop is in estop."""
    stop = threading.Event()
    sent = []

    def flood():
        async def go():
            while not stop.is_set():
                try:
                    async with websockets.connect(ws_srv.ws_url(None), max_size=None,
                                                  compression=None, open_timeout=HANG_S) as ws:
                        while not stop.is_set():
                            await ws.send("x" * (1 << 20))
                            sent.append(1)
                except (websockets.WebSocketException, OSError):
                    continue
        asyncio.run(go())

    threads = [threading.Thread(target=flood, daemon=True) for _ in range(2)]
    for t in threads:
        t.start()
    try:
        wait_for(lambda: len(sent) >= 4, HANG_S, what="the flood under way")
        r = ws_srv.anon.post("/api/estop", timeout=HANG_S)
        assert r.status_code == 200, r.text
        wait_for(lambda: ws_srv.lab.runner.state == "estop", HANG_S, what="estop")
    finally:
        stop.set()
        for t in threads:
            t.join(HANG_S)
    assert ws_srv.http.post("/api/resume", json={"clear": "estop"}).status_code == 200


# -- 2. one server per database file, whatever its name ---------------------------------------
def test_a_hard_link_to_the_database_meets_the_first_servers_lock(tmp_path):
    db = tmp_path / "a" / "lab.db"
    first = InstanceLock.acquire(Settings(db=db, token="first-token-123"), "sim")
    try:
        other = tmp_path / "b"
        other.mkdir()
        link = other / "link.db"
        os.link(db, link)
        with pytest.raises(StartupError, match="another softarm server.*another name"):
            InstanceLock.acquire(Settings(db=link, token="second-token-12"), "sim")
        # Another rig on the same file has its own lock, as before.
        InstanceLock.acquire(Settings(db=link, token="second-token-12"), "other").release()
    finally:
        first.release()
    # Released: the file may be served again, through either name.
    InstanceLock.acquire(Settings(db=tmp_path / "b" / "link.db", token="third-token-123"),
                         "sim").release()


# -- 3. the queue takes what the start takes --------------------------------------------------
BAD_CALIBRATIONS = [
    ({"pressures_kpa": [[45, 0], [10, 0], [0, 10]]}, "pressures_kpa[0][0]"),
    ({"pressures_kpa": [[5, 0], [10, 0], [0, 10, 0]]}, "pressures_kpa[2]"),
    ({"free": ["force_scale_3"]}, "free[0]"),
    ({"settle_timeout_s": 0.002}, "settle_timeout_s"),
]
BAD_TRIALS = [
    ({"name": "t", "target": {"from_pressure_kpa": [45, 0]}}, "target.from_pressure_kpa[0]"),
    ({"name": "t", "target": {"from_pressure_kpa": [5, 0]}, "timeout_s": 0.001}, "timeout_s"),
    ({"name": "t", "target": {"from_pressure_kpa": [5, 0]}, "controller": {"p_max_kpa": 45}},
     "controller.p_max_kpa"),
]


def _fields(r) -> list[str]:
    body = r.json()
    return [e["field"] for e in body.get("errors") or []] or [body.get("detail", "")]


def _names(fields: list[str], field: str) -> bool:
    return any(f == field or f.startswith(field + ".") or f.startswith(field + "[")
               or f.startswith(field + ":") for f in fields)


@pytest.fixture
def empty_queue(srv):
    yield
    srv.http.delete("/api/queue/items", params={"which": "all"})


@pytest.mark.parametrize("body,field", BAD_CALIBRATIONS)
def test_a_bad_calibration_is_refused_by_its_start_and_by_the_queue(srv, empty_queue, body,
                                                                    field):
    r = srv.http.post("/api/calibrations", json=body)
    assert r.status_code == 422 and _names(_fields(r), field), (r.status_code, r.text)
    r = srv.http.post("/api/queue/items", json={"items": [{"kind": "calibration",
                                                            "calibration": body}]})
    assert r.status_code == 422, r.text
    assert _names(_fields(r), f"items[0].calibration.{field}"), r.text
    assert srv.http.get("/api/queue").json()["items"] == []


@pytest.mark.parametrize("body,field", BAD_TRIALS)
def test_a_bad_trial_is_refused_by_its_start_and_by_the_queue(srv, empty_queue, body, field):
    """The trial's check was one already (queue.validate calls the start's parts): kept as
    the same bodies fed to both."""
    r = srv.http.post("/api/trials", json=body)
    assert r.status_code == 422 and _names(_fields(r), field), (r.status_code, r.text)
    r = srv.http.post("/api/queue/items", json={"items": [{"kind": "trial", "trial": body}]})
    assert r.status_code == 422, r.text
    assert _names(_fields(r), f"items[0].trial.{field}"), r.text
    assert srv.http.get("/api/queue").json()["items"] == []


def test_the_queue_keeps_its_order_and_its_bound(srv, monkeypatch):
    """Adds and moves shift the rows between in SQL (renumbering every row took over 10 s at
    load 30 with thousands of items): the order is as before, and the queue is bounded."""
    from app.server.services import queue as queue_module

    monkeypatch.setattr(queue_module, "MAX_ITEMS", 4)

    def wait(s: float) -> dict:
        return {"kind": "wait", "seconds": s}

    def order() -> list[float]:
        items = srv.http.get("/api/queue").json()["items"]
        assert [i["position"] for i in items] == list(range(len(items)))
        return [i["spec"]["seconds"] for i in items]

    try:
        r = srv.http.post("/api/queue/items", json={"items": [wait(1), wait(2)]})
        assert r.status_code == 201, r.text
        r = srv.http.post("/api/queue/items", json={"items": [wait(3)], "position": 1})
        assert r.status_code == 201, r.text
        assert order() == [1, 3, 2]
        ids = {i["spec"]["seconds"]: i["id"] for i in srv.http.get("/api/queue").json()["items"]}
        assert srv.http.post(f"/api/queue/items/{ids[1]}/move",
                             json={"position": 99}).status_code == 200
        assert order() == [3, 2, 1]
        assert srv.http.post(f"/api/queue/items/{ids[1]}/move",
                             json={"position": 0}).status_code == 200
        assert order() == [1, 3, 2]
        r = srv.http.post("/api/queue/items", json={"items": [wait(4), wait(5)]})
        assert r.status_code == 422 and _names(_fields(r), "items"), r.text
        assert order() == [1, 3, 2]  # nothing added
    finally:
        srv.http.delete("/api/queue/items", params={"which": "all"})


# -- 6. smaller ones --------------------------------------------------------------------------
def test_an_estop_from_another_origin_is_taken(srv):
    """Stopping is always safe: a page of any origin may press it (its preflight too)."""
    r = srv.anon.options("/api/estop", headers={"Origin": "http://elsewhere.example",
                                                "Access-Control-Request-Method": "POST"})
    assert r.status_code == 204 and r.headers["access-control-allow-origin"] == "*"
    assert srv.lab.runner.state != "estop"
    r = srv.anon.post("/api/estop", headers={"Origin": "http://elsewhere.example"})
    assert r.status_code == 200, r.text
    assert r.headers["access-control-allow-origin"] == "*"
    wait_for(lambda: srv.lab.runner.state == "estop", HANG_S, what="estop")
    assert srv.http.post("/api/resume", json={"clear": "estop"}).status_code == 200
    # Nothing else is taken from another origin.
    r = srv.http.post("/api/pressure", json={"pressure_kpa": [0, 0]},
                      headers={"Origin": "http://elsewhere.example"})
    assert r.status_code == 403


def test_a_method_a_path_does_not_take_is_405_not_401(srv):
    r = srv.anon.delete("/api/health")
    assert r.status_code == 405 and "GET" in r.headers["allow"], (r.status_code, r.text)
    assert srv.anon.post("/api/no-such-thing").status_code == 404
    # A method the path takes still needs the token first.
    assert srv.anon.post("/api/pressure", json={"pressure_kpa": [0, 0]}).status_code == 401


def test_a_tracking_frequency_too_slow_to_move_the_target_is_refused(srv):
    between = [{"from_pressure_kpa": [10, 0]}, {"from_pressure_kpa": [0, 10]}]
    for f, duration in ((1e-300, 4.0), (0.01, 4.0)):
        body = {"name": "slow", "target": {"trajectory": {
            "kind": "periodic", "between": between, "frequency_hz": f, "duration_s": duration}}}
        r = srv.http.post("/api/trials", json=body)
        assert r.status_code == 422, (f, r.text)
        assert _names(_fields(r), "target.trajectory.frequency_hz"), r.text
    assert srv.http.get("/api/trials").json() == [] or all(
        t["name"] != "slow" for t in srv.http.get("/api/trials").json())


def test_a_camera_slot_is_kept_for_a_client_with_the_token():
    slots = StreamSlots(per_client=8, total=8)
    for _ in range(7):
        slots.take("127.0.0.1")
    with pytest.raises(TooManyRequests, match="kept for a client with the token"):
        slots.take("127.0.0.1")
    key = slots.take("127.0.0.1", authenticated=True)
    assert slots.open == 8
    with pytest.raises(TooManyRequests):
        slots.take("127.0.0.1", authenticated=True)
    slots.give(key)
    assert slots.open == 7


# -- 4. fault messages say what was done ------------------------------------------------------
def test_the_twins_stopped_reason_claims_no_vent():
    assert "vented" not in stopped_reason(1234)


@pytest.mark.slow
def test_a_stopped_twins_fault_says_what_the_log_says_of_the_vent(tmp_path, capfd):
    """SIGSTOP: the twin's board cannot answer the vent. The fault said "The board was
    vented" while the log said "vent on fault failed". The default path: the loop process,
    whose log is its stderr (this process's, read at the descriptor). (As a thread of the
    test process it stalled in CI with that process held: issue 38's stop.)"""
    with LiveServer(tmp_path) as live:
        r = live.http.post("/api/trials", json={"name": "t", "timeout_s": 600,
                                                "target": {"from_pressure_kpa": [6, 0]}})
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        pid = live.lab.twin.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            row = live.wait_trial_end(tid, 60.0)
            snap = wait_for(lambda: (s := live.state())["state"] == "fault" and s, HANG_S)
            health = live.anon.get("/api/health").json()
        finally:
            os.kill(pid, signal.SIGCONT)
    reason = snap["fault"]["reason"]
    assert row["status"] == "aborted" and row["reason"] == reason, (row, reason)
    assert health["state"] == "fault" and health["fault"] == reason, health
    log = capfd.readouterr().err
    assert "[loop process]" in log  # the loop process's log is read here
    vent_failed = "vent on fault failed" in log
    if vent_failed:
        # Either the loop said so (the board did not confirm), or the loop stalled in the vent
        # and the web process took over and said its own vent failed too: both say "not vented".
        assert "was vented" not in reason, reason
        assert "did not confirm" in reason or "could not vent the board" in reason, reason
    else:
        assert reason.endswith("The board was vented."), reason


# -- 5. a restart on a database that cannot be written ----------------------------------------
_CRASHED = """
import os, sys
from sqlmodel import Session
from app.server.records.db import Sample, Trial, open_database
engine = open_database(sys.argv[1])
if sys.argv[2] == "create":
    engine.dispose()  # the file as a stopped server leaves it (its WAL checkpointed)
    sys.exit(0)
with Session(engine) as s:
    for i in range(20):
        t = Trial(name=f"t{i}", status="running", timeout_s=10, hold_s=0.5,
                  target_json="{}", controller_json="{}", rig_name="sim")
        s.add(t)
        s.commit()
        s.refresh(t)
        s.add_all(Sample(trial_id=t.id, k=k, t_s=k / 30, markers_found=10,
                         command_pa_json="[0.0, 0.0]" + " " * 200) for k in range(1, 101))
        s.commit()
os._exit(0)  # killed: the WAL holds these trials, not yet in the file
"""


def test_a_restart_that_cannot_write_the_database_is_one_line_and_exit_2(tmp_path):
    db = tmp_path / "lab.db"
    for phase in ("create", "fill"):
        subprocess.run([sys.executable, "-c", _CRASHED, f"sqlite:///{db}", phase], cwd=ROOT,
                       check=True, timeout=120)
    assert Path(f"{db}-wal").stat().st_size > db.stat().st_size
    # The database file cannot grow (as on a full disk): its WAL cannot be checkpointed into
    # it, so the restart's first write must grow the WAL, and cannot.
    limit = db.stat().st_size

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, SOFTARM_TWIN="false")
    proc = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--db", str(db),
                           "--port", "0", "--no-viser", "--state", "truth", "--rig-name", "sim"],
                          cwd=ROOT, env=env, preexec_fn=limited, capture_output=True,
                          text=True, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("softarm serve: error: database ") and "cannot be written" \
        in lines[0], lines[0]
    # Nothing was changed: the trials are still as the crashed server left them.
    import sqlite3

    with sqlite3.connect(db) as conn:
        statuses = {s for (s,) in conn.execute("SELECT status FROM trials")}
    assert statuses == {"running"}

