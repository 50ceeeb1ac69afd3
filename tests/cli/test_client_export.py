"""LabClient.export_mcap (issue 36): the server streams the MCAP as it writes it, and the
client's timeout is how long the stream may stay silent, not a bound on the whole download
(a 2-s trial once took 25.7 s at load 48 and hit the old 30-s total)."""

from __future__ import annotations

import http.server
import io
import threading

import pytest
from mcap.reader import make_reader

from app.client import LabClient, LabError
from tests.helpers.server_harness import TOKEN, LiveServer


def test_the_export_streams_into_a_file_and_reads_back(tmp_path):
    with LiveServer(tmp_path, twin=False, state_source="vision", sim_speed=3.0) as srv:
        tid = srv.start_trial(name="stream me", target={"from_pressure_kpa": [8, 0]},
                              timeout_s=1.0)
        srv.wait_trial_end(tid)
        srv.lab.frames.flush()
        lab = LabClient(srv.base, TOKEN)
        with srv.http.stream("GET", f"/api/trials/{tid}/export.mcap") as resp:
            # Streamed: no length known up front (the whole file was built before it left).
            assert resp.status_code == 200 and "content-length" not in resp.headers
            assert resp.headers.get("transfer-encoding") == "chunked"
            streamed = b"".join(resp.iter_bytes())
        out = lab.export_mcap(tid, dest=tmp_path / "t.mcap")
        assert out == tmp_path / "t.mcap"
        data = out.read_bytes()
        assert data == lab.export_mcap(tid)
        assert len(data) == len(streamed)
        topics = {c.topic for _s, c, _m in make_reader(io.BytesIO(data)).iter_messages()}
        assert {"/signals", "/camera/image", "/arm/scene"} <= topics
        with pytest.raises(LabError) as err:
            lab.export_mcap(999)
        assert err.value.status == 404


class _Stalls(http.server.BaseHTTPRequestHandler):
    """Sends the head and a few bytes, then nothing until the test lets it go."""

    release = threading.Event()

    def do_GET(self):  # noqa: N802 - http.server's name
        self.send_response(200)
        self.send_header("Content-Type", "application/octet-stream")
        self.end_headers()
        self.wfile.write(b"\x89MCAP0\r\n")
        self.wfile.flush()
        self.release.wait(30)

    def log_message(self, *_args):
        pass


def test_a_stream_that_goes_silent_says_so():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Stalls)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        lab = LabClient(f"http://127.0.0.1:{srv.server_address[1]}", TOKEN)
        with pytest.raises(LabError) as err:
            lab.export_mcap(1, idle_timeout_s=0.5)
        assert "no bytes for 0.5 s after 8 received" in str(err.value)
    finally:
        _Stalls.release.set()
        srv.shutdown()
        srv.server_close()
