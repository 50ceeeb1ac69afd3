"""Ctrl-C on `softarm serve` (`make run`) with the digital twin: the terminal sends SIGINT to the
whole foreground process group. The server must shut down in order, quietly: the loop vents the
board while the twin still answers, the running trial is ended with its reason, then the twin is
stopped. With the twin in the server's group it died at once and the vent failed with a
traceback ("vent on loop exit failed ... cannot vent, link down")."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.helpers.server_harness import free_port

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "ctrl-c-test-token-77"


def _request(base: str, method: str, path: str, body=None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method, headers={
        "Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as res:
        return json.loads(res.read() or b"null")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is gone for our purpose (its parent reaps it).
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.parametrize("loop_process", ["false", "true"])
def test_ctrl_c_vents_then_stops_the_twin_quietly(tmp_path, loop_process):
    """With the loop in a process of its own too (``loop_process``): that process is in a
    session of its own as well, so the server stops it in order (it vents on its way out)."""
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    db = tmp_path / "lab.db"
    env = {**os.environ, "SOFTARM_TOKEN": TOKEN, "SOFTARM_TWIN": "true",
           "SOFTARM_LOOP_PROCESS": loop_process}
    # Its own session: the process group a terminal's Ctrl-C is delivered to.
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--rig", str(ROOT / "rigs" / "sim.toml"),
         "--port", str(port), "--no-viser", "--state", "truth", "--db", str(db)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.communicate()[1]
            try:
                health = _request(base, "GET", "/api/health")
                if health["status"] == "ok":
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, "server not healthy in 90 s"
            time.sleep(0.3)
        kids = {int(p): Path(f"/proc/{p}/cmdline").read_bytes() for p in subprocess.run(
            ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()}
        twins = [pid for pid, cmd in kids.items() if b"twin" in cmd]
        loops = [pid for pid, cmd in kids.items() if b"app.loop.child" in cmd]
        assert len(twins) == 1, kids
        assert len(loops) == (1 if loop_process == "true" else 0), kids
        twin = twins[0]
        # No child is in the group the terminal signals.
        for pid in kids:
            assert os.getpgid(pid) != os.getpgid(proc.pid)
        trial = _request(base, "POST", "/api/trials", {
            "name": "pressurised", "target": {"from_pressure_kpa": [20, 0]},
            "timeout_s": 600, "controller": {"stop_error": 1e-4}})
        # Wait until the loop has sent a pressure (a vent then has something to undo).
        while not any(_request(base, "GET", "/api/state")["command_kpa"] or [0]):
            assert time.monotonic() < deadline + 60
            time.sleep(0.1)
        os.killpg(os.getpgid(proc.pid), signal.SIGINT)
        _out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    # 130: uvicorn re-raises the SIGINT it caught once it has shut down (Python's exit code for
    # an interrupt, the shell's "killed by Ctrl-C").
    assert proc.returncode in (0, 130, -signal.SIGINT), (proc.returncode, err)
    assert "Traceback" not in err and "failed" not in err, err
    # It says it stopped, and that the board was vented (Ctrl-C printed nothing, issue 36).
    assert "softarm: vented, stopped" in err, err
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in kids):
        assert time.monotonic() < deadline, "a child outlived the server"
        time.sleep(0.1)
    assert not _alive(twin)
    with sqlite3.connect(db) as con:
        status, reason = con.execute("SELECT status, reason FROM trials WHERE id = ?",
                                     (trial["id"],)).fetchone()
    assert (status, reason) == ("aborted", "server stopped")
