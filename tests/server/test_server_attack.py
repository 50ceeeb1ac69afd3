"""The server under attack (issue 23): the token and the body's size checked before a body is
read, strict paths, queries, Host and Origin, every method in ``Allow``, concurrent partial
controller changes that both stand, a binary websocket frame closed with 1003, camera streams
that do not read dropped, request heads that never end timed out, the lock beside the real
database file, private data folders."""

from __future__ import annotations

import asyncio
import os
import socket
import stat
import threading

import pytest
import websockets

from app.server.settings import Settings, stored_token
from app.server.supervision.instance import InstanceLock, StartupError
from tests.helpers.server_harness import TOKEN, LiveServer, wait_for

# A hang detector only (these answers come in milliseconds on a quiet box).
HANG_S = 10.0


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("attack")) as live:
        yield live


def _head_only(port: int, head: str) -> tuple[socket.socket, int]:
    """Send a request head and no body; return the socket and the status the server answers
    with (a server that waits for the body first never answers: the recv times out)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=HANG_S)
    s.sendall(head.encode())
    data = b""
    while b"\r\n" not in data:
        chunk = s.recv(4096)
        if not chunk:
            break
        data += chunk
    return s, int(data.split(b" ", 2)[1])


def _post_head(port: int, path: str, length: int, token: str | None) -> str:
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    return (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n{auth}"
            f"Content-Type: application/json\r\nContent-Length: {length}\r\n\r\n")


def test_a_body_over_the_cap_is_413_before_it_is_sent(srv):
    """25 MB announced: refused on the head alone (the body is never read nor parsed)."""
    s, code = _head_only(srv.port, _post_head(srv.port, "/api/pressure", 25 << 20, TOKEN))
    s.close()
    assert code == 413
    # Announced small but streamed past the cap (chunked): 413 once the cap is passed.
    chunk = b"[" * 65536
    body = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk)
                    for _ in range(srv.settings.max_body_bytes // len(chunk) + 2)) + b"0\r\n\r\n"
    with socket.create_connection(("127.0.0.1", srv.port), timeout=HANG_S) as s:
        s.sendall((f"POST /api/pressure HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n"
                   f"Authorization: Bearer {TOKEN}\r\nContent-Type: application/json\r\n"
                   "Transfer-Encoding: chunked\r\n\r\n").encode())
        try:
            s.sendall(body)
        except OSError:
            pass  # answered and closed while we were still sending
        assert s.recv(4096).split(b" ", 2)[1] == b"413"
    # Under the cap it is parsed as before.
    assert srv.http.post("/api/pressure", json={"pressure_kpa": [0, 0]}).status_code == 200


def test_a_write_without_the_token_is_refused_before_its_body(srv):
    s, code = _head_only(srv.port, _post_head(srv.port, "/api/pressure", 1000, None))
    s.close()
    assert code == 401
    s, code = _head_only(srv.port, _post_head(srv.port, "/api/pressure", 1000, "wrong-token-x"))
    s.close()
    assert code == 403
    # The e-stop needs no token (its body, if any, is capped all the same).
    s, code = _head_only(srv.port, _post_head(srv.port, "/api/estop", 25 << 20, None))
    s.close()
    assert code == 413
    assert srv.lab.runner.state != "estop"


def test_405_names_every_method_the_path_takes(srv):
    r = srv.http.put("/api/trials/1")
    assert r.status_code == 405
    assert set(r.headers["allow"].split(", ")) >= {"GET", "PATCH", "DELETE"}
    r = srv.http.patch("/api/trials/diff", json={})
    assert r.status_code == 405 and "PATCH" not in r.headers["allow"]
    assert "GET" in r.headers["allow"]


def test_a_trial_id_is_digits_only(srv):
    tid = srv.start_trial(target={"from_pressure_kpa": [5, 0]}, timeout_s=30)
    srv.http.post(f"/api/trials/{tid}/stop")
    assert srv.http.get(f"/api/trials/{tid}").status_code == 200
    for path in (f"/api/trials/{tid}.0", f"/api/trials/%20{tid}", f"/api/trials/+{tid}",
                 f"/api/trials/{tid}_0"):
        r = srv.http.get(path)
        assert r.status_code in (404, 422), (path, r.text)


@pytest.mark.parametrize("url,params,field", [
    ("/api/shape", {"p1_kpa": "1_0", "p2_kpa": "0"}, "p1_kpa"),
    ("/api/shape", {"p1_kpa": " 1", "p2_kpa": "0"}, "p1_kpa"),
    ("/api/shape", {"pressure_kpa": ["1_0", "0"]}, "pressure_kpa"),
    ("/api/trials", {"since": "0.5"}, "since"),
    ("/api/trials", {"limit": "1_0"}, "limit"),
    ("/api/trials/diff", {"a": "1_0", "b": "1"}, "a"),
])
def test_query_numbers_are_written_as_numbers(srv, url, params, field):
    r = srv.http.get(url, params=params)
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"]


def test_plain_query_numbers_and_times_still_work(srv):
    assert srv.http.get("/api/shape", params={"p1_kpa": "10", "p2_kpa": "0.5"}).status_code \
        == 200
    assert srv.http.get("/api/shape", params={"p1_kpa": "1e1", "p2_kpa": "0"}).status_code \
        == 200
    for since in ("2020-01-01T00:00:00Z", "2020-01-01T00:00:00.5+00:00", "2020-01-01"):
        assert srv.http.get("/api/trials", params={"since": since}).status_code == 200, since


def test_a_host_with_more_than_a_port_is_refused(srv):
    for host in (f"127.0.0.1:{srv.port}@evil.com", "127.0.0.1:1@evil.com",
                 "127.0.0.1/evil", "127.0.0.1:80:81"):
        r = srv.anon.get("/api/health", headers={"Host": host})
        assert r.status_code in (400, 421), (host, r.status_code)
    assert srv.anon.get("/api/health").status_code == 200


def test_an_https_origin_is_not_this_plain_http_page(srv):
    r = srv.anon.get("/api/health", headers={"Origin": f"https://127.0.0.1:{srv.port}"})
    assert r.status_code == 403
    # Not the e-stop's: stopping is taken from any origin (issue 35,
    # tests/server/test_safety_round4.py).
    r = srv.anon.post("/api/pressure", headers={"Origin": f"https://127.0.0.1:{srv.port}"})
    assert r.status_code == 403
    assert srv.anon.get("/api/health", headers={"Origin": srv.base}).status_code == 200


def test_concurrent_partial_controller_changes_both_stand(srv):
    """Two partial PUTs of different fields at once: the result has both (19 of 20 rounds lost
    one before the merge was locked)."""
    lost = 0
    for k in range(10):
        k_theta, stop = 2.0 + k, 0.2 + 0.001 * k
        barrier = threading.Barrier(2)
        codes = []

        def put(body, barrier=barrier, codes=codes):
            barrier.wait()
            codes.append(srv.http.put("/api/controller", json=body).status_code)

        threads = [threading.Thread(target=put, args=({"k_theta": k_theta},)),
                   threading.Thread(target=put, args=({"stop_error": stop},))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(HANG_S)
        assert codes == [200, 200]
        now = srv.http.get("/api/controller").json()
        lost += not (now["k_theta"] == k_theta and now["stop_error"] == stop)
    assert lost == 0


def test_a_binary_websocket_frame_is_closed_with_1003(srv):
    async def go():
        async with websockets.connect(srv.ws_url(TOKEN)) as ws:
            await asyncio.wait_for(ws.recv(), HANG_S)  # the first snapshot
            await ws.send(b"\x00\x01binary")
            with pytest.raises(websockets.ConnectionClosed) as info:
                while True:
                    await asyncio.wait_for(ws.recv(), HANG_S)
            return info.value.rcvd

    rcvd = asyncio.run(go())
    assert rcvd is not None and rcvd.code == 1003, rcvd


def test_a_request_head_that_never_ends_is_timed_out(tmp_path):
    """Slow-loris: a connection that sends half a head is closed after header_timeout_s;
    one that sent its request is not timed by it."""
    with LiveServer(tmp_path, header_timeout_s=0.5) as live:
        with socket.create_connection(("127.0.0.1", live.port), timeout=HANG_S) as s:
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            assert s.recv(4096) == b""  # closed by the server, no answer
        with socket.create_connection(("127.0.0.1", live.port), timeout=HANG_S) as s:
            s.sendall(f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{live.port}\r\n\r\n"
                      .encode())
            assert s.recv(4096).startswith(b"HTTP/1.1 200")


def test_camera_streams_that_do_not_read_are_dropped(tmp_path):
    """Eight streams that never read held every slot for ever (429 for everyone else); a
    stream whose client takes no frame for stream_send_timeout_s is dropped."""
    with LiveServer(tmp_path, state_source="vision", sim_speed=1.0, camera_streams_max=8,
                    camera_streams_per_client=8, stream_send_timeout_s=1.0) as live:
        wait_for(lambda: live.lab.runner.latest_view is not None, 20.0, what="a camera frame")
        silent = []
        try:
            for _ in range(8):
                s = socket.socket()
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                s.settimeout(HANG_S)
                s.connect(("127.0.0.1", live.port))
                s.sendall(f"GET /api/camera.mjpeg?fps=30 HTTP/1.1\r\nHost: 127.0.0.1:"
                          f"{live.port}\r\nAuthorization: Bearer {TOKEN}\r\n\r\n".encode())
                silent.append(s)  # never read again
            extras = live.lab.extras
            wait_for(lambda: "camera_http" in extras and extras["camera_http"][1].open == 8,
                     HANG_S, what="8 streams open")
            slots = extras["camera_http"][1]
            # Each is dropped once its buffers are full and a frame has waited 1 s.
            wait_for(lambda: slots.open == 0, 120.0, 0.1, what="the silent streams dropped")
            with live.http.stream("GET", "/api/camera.mjpeg") as r:
                assert r.status_code == 200
        finally:
            for s in silent:
                s.close()


def test_the_lock_follows_the_real_database_file(tmp_path):
    """The same database through a symlink meets the first server's lock."""
    real = tmp_path / "real"
    with LiveServer(real) as live:
        link = tmp_path / "link.db"
        link.symlink_to(live.settings.db)
        with pytest.raises(StartupError, match="another softarm server"):
            InstanceLock.acquire(Settings(db=link, token="another-token-1"), live.lab.rig_name)
        (tmp_path / "linkdir").symlink_to(real)
        with pytest.raises(StartupError, match="another softarm server"):
            InstanceLock.acquire(Settings(db=tmp_path / "linkdir" / "lab.db",
                                          token="another-token-1"), live.lab.rig_name)


def test_data_folders_are_private_whatever_the_umask(tmp_path):
    old = os.umask(0)
    try:
        data = tmp_path / "a" / "b"
        stored_token(data)
        with LiveServer(tmp_path, db=tmp_path / "c" / "d" / "lab.db"):
            pass
    finally:
        os.umask(old)
    for d in (tmp_path / "a", data, tmp_path / "c", tmp_path / "c" / "d"):
        mode = stat.S_IMODE(d.stat().st_mode)
        assert mode & 0o027 == 0, (d, oct(mode))
