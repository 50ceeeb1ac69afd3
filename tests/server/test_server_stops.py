"""Stops that hold, and failures that are not silent (issue 23): a script never clears an
e-stop (``LabClient.rest`` raises, ``resume`` names what it clears), a dead twin is reported
and restarted by the operator's resume, a database that cannot be written faults the loop
with the reason and the server starts again on what it left."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from app.client import LabClient, LabError, RigStopped
from app.server.api.errors import Conflict
from tests.helpers.server_harness import AUTH, TOKEN, LiveServer, free_port, wait_for

ROOT = Path(__file__).resolve().parents[2]


def test_a_script_never_clears_an_estop(tmp_path):
    with LiveServer(tmp_path) as srv:
        lab = LabClient(srv.base, TOKEN)
        lab.rest(0.0)  # idle: rests as before
        assert srv.anon.post("/api/estop").status_code == 200
        wait_for(lambda: srv.state()["state"] == "estop", 10.0, what="estop")
        with pytest.raises(RigStopped) as info:
            lab.rest(0.0)
        assert info.value.state == "estop" and "will not clear" in info.value.message
        assert srv.state()["state"] == "estop"  # rest() did not resume
        # A resume that names another state clears nothing.
        with pytest.raises(LabError) as err:
            lab.resume(clear="fault")
        assert err.value.status == 409 and "estop" in err.value.message
        assert srv.state()["state"] == "estop"
        assert lab.resume(clear="estop") == {"state": "idle"}
        lab.rest(0.0)
        with pytest.raises(ValueError):
            lab.resume(clear="anything")


def test_the_campaign_stops_and_says_so_on_an_estop(tmp_path):
    with LiveServer(tmp_path) as srv:
        assert srv.anon.post("/api/estop").status_code == 200
        wait_for(lambda: srv.state()["state"] == "estop", 10.0, what="estop")
        out = subprocess.run([sys.executable, "examples/campaign.py", "--url", srv.base,
                              "--token", TOKEN, "--trials", "1", "--pressures", "5"],
                             cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert out.returncode == 3, out.stderr
        assert "estop" in out.stderr and "will not clear" in out.stderr
        assert srv.state()["state"] == "estop"
        assert srv.http.get("/api/trials").json() == []


def test_resume_naming_the_state_is_checked_on_the_loop(tmp_path):
    """The check is made where the state lives: a fault named while the loop is idle is a
    409 from the runner too (service and runner agree)."""
    with LiveServer(tmp_path) as srv:
        r = srv.http.post("/api/resume", json={"clear": "fault"})
        assert r.status_code == 409 and "idle" in r.json()["detail"]
        r = srv.http.post("/api/resume", json={"clear": "nonsense"})
        assert r.status_code == 422
        assert srv.http.post("/api/resume").json() == {"state": "idle"}  # the dashboard's


@pytest.mark.parametrize("loop_process", [True, False])
def test_a_dead_twin_is_reported_and_restarted_by_resume(tmp_path, loop_process):
    """The new twin's devices are taken by the loop, in its own process or as a thread of
    this one (LoopRunner.swap_devices either way)."""
    with LiveServer(tmp_path, twin=True, loop_process=loop_process) as srv:
        first = srv.lab.twin.pid
        wait_for(lambda: srv.state()["measured_kpa"] is not None, 20.0, what="a board reading")
        os.kill(first, signal.SIGKILL)
        wait_for(lambda: srv.state()["state"] == "fault", 20.0, what="the fault")
        health = srv.anon.get("/api/health").json()
        assert health["status"] == "degraded", health
        assert any("digital twin died" in p for p in health["problems"]), health
        r = srv.http.post("/api/resume", json={"clear": "fault"})
        assert r.status_code == 200, r.text
        assert r.json() == {"state": "idle"}
        second = srv.lab.twin.pid
        assert second != first and os.path.exists(f"/proc/{second}")
        assert srv.anon.get("/api/health").json()["status"] == "ok"
        # The new twin drives: open-loop pressure is read back from its board.
        assert srv.http.post("/api/pressure", json={"pressure_kpa": [8, 0]}).status_code == 200
        wait_for(lambda: (srv.state()["measured_kpa"] or [0])[0] > 4.0, 20.0,
                 what="pressure measured on the new twin")
        assert srv.state()["state"] == "idle"
    wait_for(lambda: not os.path.exists(f"/proc/{second}"), 10.0, what="the twin to stop")


def test_a_failed_twin_restart_is_a_409_and_stays_latched(tmp_path, monkeypatch):
    with LiveServer(tmp_path, twin=True) as srv:
        twin = srv.lab.twin
        os.kill(twin.pid, signal.SIGKILL)
        wait_for(lambda: srv.state()["state"] == "fault", 20.0, what="the fault")

        def refuse():
            raise Conflict("no twin today")
        monkeypatch.setattr(srv.lab, "restart_twin", refuse)
        r = srv.http.post("/api/resume")
        assert r.status_code == 409 and "no twin today" in r.json()["detail"]
        assert srv.state()["state"] == "fault"


# -- a database that cannot be written ---------------------------------------------------------
def _serve(db: Path, port: int) -> subprocess.Popen:
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, SOFTARM_TWIN="false", SOFTARM_FLUSH_S="0.2",
               SOFTARM_SIM_SPEED="2")
    return subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--db", str(db),
                             "--port", str(port), "--no-viser", "--state", "truth"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _up(c: httpx.Client, proc: subprocess.Popen) -> None:
    def ok():
        if proc.poll() is not None:
            raise AssertionError(f"the server exited: {proc.stderr.read()}")
        try:
            return c.get("/api/health").status_code == 200
        except httpx.HTTPError:
            return False
    wait_for(ok, 60.0, 0.1, "the server to start")


def test_a_database_that_cannot_be_written_faults_the_trial_and_survives_a_restart(tmp_path):
    """A file-size limit put on the running server (prlimit, as a full disk would): the trial
    is aborted with the reason, the loop vents into fault, starts and named targets are a JSON
    503; after SIGTERM the server starts again on the file and its WAL (it refused: "is
    truncated"), and the samples the WAL held are there."""
    db = tmp_path / "lab.db"
    port = free_port()
    proc = _serve(db, port)
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, headers=AUTH, timeout=10.0) as c:
            _up(c, proc)
            r = c.post("/api/trials", json={"name": "doomed", "timeout_s": 600,
                                            "target": {"from_pressure_kpa": [6, 0]}})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            wait_for(lambda: c.get(f"/api/trials/{tid}").json()["samples_count"] > 5, 30.0,
                     0.1, "samples written")
            # Nothing beyond the smaller file's size now: the WAL cannot grow (with the limit
            # at the database's size, a WAL smaller than it kept room for the retries, and the
            # records came back by themselves: a larger schema made this test pass or fail).
            wal = Path(f"{db}-wal")
            limit = min(os.path.getsize(db), os.path.getsize(wal) if wal.exists() else 1 << 40)
            resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (limit, limit))

            def aborted():
                t = c.get(f"/api/trials/{tid}").json()
                return t if t["status"] != "running" else None
            t = wait_for(aborted, 60.0, 0.2, "the trial aborted")
            assert t["status"] == "aborted", t
            assert t["reason"].startswith("records: cannot write the database: "), t
            state = c.get("/api/state").json()
            assert state["state"] == "fault", state
            assert state["fault"]["reason"].startswith("records: cannot write the database")
            assert state["command_kpa"] == [0.0, 0.0]
            health = c.get("/api/health").json()
            assert health["status"] == "degraded" and health["problems"], health
            # Starts are refused while the records cannot be written, as JSON.
            assert c.post("/api/resume", json={"clear": "fault"}).status_code == 200
            r = c.post("/api/trials", json={"name": "next",
                                            "target": {"from_pressure_kpa": [6, 0]}})
            assert r.status_code == 503, r.text
            assert r.json()["detail"].startswith("records: cannot write the database")
            r = c.post("/api/targets", json={"name": "t1", "from_pressure_kpa": [6, 0]})
            assert r.status_code == 503 and r.headers["content-type"] == "application/json"
            assert "database" in r.json()["detail"]
            seen = t["samples_count"]
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    # The file as the failing server left it (the WAL holds the samples): a new server starts.
    proc = _serve(db, port)
    try:
        with httpx.Client(base_url=base, headers=AUTH, timeout=10.0) as c:
            _up(c, proc)
            t = c.get(f"/api/trials/{tid}").json()
            assert t["status"] in ("aborted", "interrupted"), t
            assert t["samples_count"] >= seen
            ks = [s["k"] for s in c.get(f"/api/trials/{tid}/samples").json()["samples"]]
            assert ks == list(range(1, len(ks) + 1))  # no gap in what was kept
            assert c.post("/api/targets", json={"name": "t1", "from_pressure_kpa": [6, 0]}
                          ).status_code == 201
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
