"""The loop in a process of its own (``loop_process``, issue 22): the server's API and the
single-owner rule kept, every fault still vented and recorded, the loop process's own death
included (app/server/supervision/loop_client.py, app/loop/child.py)."""

from __future__ import annotations

import os
import pickle
import signal
import time

import numpy as np
import pytest

from tests.helpers.server_harness import LiveServer, wait_for

GENTLE = {"gain_lower_bound": 3e4, "stop_error": 1e-3}  # a trial that is still running


def _server(tmp_path, **kw) -> LiveServer:
    kw.setdefault("loop_process", True)
    return LiveServer(tmp_path, **kw)


def _running_trial(srv) -> int:
    tid = srv.start_trial(target={"from_pressure_kpa": [15.0, 0.0]}, timeout_s=60.0,
                          controller=GENTLE)
    srv.wait_samples(tid, 5)
    return tid


def _board_state(srv) -> str:
    """The twin's board as a second client sees it on its pty (READ's state word)."""
    from core.devices.serial_board import SerialBoard
    from core.rig import twin_board_params

    lab = srv.lab
    params = lab.rig_params
    board = SerialBoard.open(lab.twin.endpoints.board_port, twin_board_params(params),
                             params.max_pressures_pa)
    try:
        board.read()
        return board.last_board_state
    finally:
        board._close_transport()  # not close(): that would vent, which is what is tested


def test_the_controller_travels_as_a_fresh_equal_one(rig):
    """What a trial's spec carries to the loop process: the controller pickles as its
    construction (an OSQP object cannot travel) and solves the same problem alike."""
    from core.controller import QPController
    from core.statics import StaticsSolver

    ctl = QPController(rig)
    back = pickle.loads(pickle.dumps(ctl))
    assert back is not ctl and back.config == ctl.config
    target = StaticsSolver(rig).solve((15e3, 0.0)).theta
    theta = np.zeros_like(target)
    a, b = ctl.solve(theta, target), back.solve(theta, target)
    assert a.status == b.status
    np.testing.assert_allclose(a.pressures_pa, b.pressures_pa, atol=1.0)


def test_a_trial_runs_in_the_loop_process_with_the_same_api(tmp_path):
    with _server(tmp_path) as srv:
        lab = srv.lab
        runner = lab.runner
        assert runner.pid is not None and runner.pid != os.getpid()
        # The single owner: this process holds no device of the rig.
        assert lab.rig.board is None and lab.rig.camera is None
        tid = srv.start_trial(target={"from_pressure_kpa": [20.0, 5.0]}, timeout_s=30.0)
        assert runner.running_trial_id == tid  # mirrored by the time start_trial returned
        trial = srv.wait_trial_end(tid, 40.0)
        assert trial["status"] == "converged", trial
        assert trial["samples_count"] > 0
        samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
        assert len(samples) == trial["samples_count"]
        events = [e["event"] for e in srv.events() if e.get("trial_id") == tid]
        assert events.index("trial_started") < events.index("trial_converged")
        state = srv.state()
        assert state["state"] == "idle" and state["loop"]["periods"] > 0
        # Open-loop pressures and a bad request go through it too.
        r = srv.http.post("/api/pressure", json={"pressure_kpa": [3.0, 0.0]})
        assert r.status_code in (200, 204), r.text
        assert srv.http.post("/api/pressure", json={"pressure_kpa": [3.0]}).status_code == 422


def test_the_camera_view_and_the_frames_come_from_the_loop_process(tmp_path):
    with _server(tmp_path, state_source="vision") as srv:
        wait_for(lambda: srv.http.get("/api/camera.jpg").status_code == 200, 20.0,
                 what="a camera frame")
        r = srv.http.get("/api/camera.jpg")
        assert r.headers["content-type"] == "image/jpeg" and r.content[:2] == b"\xff\xd8"
        tid = srv.start_trial(target={"from_pressure_kpa": [5, 0]}, timeout_s=1.0)
        srv.wait_trial_end(tid)
        srv.lab.frames.flush()
        frames = srv.http.get(f"/api/trials/{tid}/frames").json()
        assert len(frames["frames"]) >= 1, frames


def test_the_loop_process_killed_mid_trial_vents_aborts_and_resume_starts_it_again(tmp_path):
    with _server(tmp_path) as srv:
        runner = srv.lab.runner
        tid = _running_trial(srv)
        old = runner.pid
        os.kill(old, signal.SIGKILL)
        killed = time.monotonic()
        row = srv.wait_trial_end(tid, 20.0)
        print(f"loop process kill -9 recorded after {time.monotonic() - killed:.2f} s")
        assert row["status"] == "aborted"
        assert "control loop process died" in row["reason"], row["reason"]
        state = wait_for(lambda: (s := srv.http.get("/api/state").json())["state"] == "fault"
                         and s, 10.0, what="fault")
        assert "control loop process died" in state["fault"]["reason"]
        health = srv.anon.get("/api/health").json()
        assert health["status"] == "degraded", health
        assert any("control loop process died" in p for p in health["problems"]), health
        # Vented by the web process (the twin's watchdog would have said FAULT instead).
        assert _board_state(srv) == "VENTED"
        assert srv.http.post("/api/trials", json={"name": "x", "target": {
            "from_pressure_kpa": [5, 0]}}).status_code == 409
        r = srv.http.post("/api/resume", json={"clear": "fault"})
        assert r.status_code == 200, r.text
        assert runner.pid != old and srv.state()["state"] == "idle"
        tid2 = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        assert srv.wait_trial_end(tid2, 40.0)["status"] == "converged"


def test_an_estop_vents_through_the_loop_process(tmp_path):
    with _server(tmp_path) as srv:
        tid = _running_trial(srv)
        assert srv.http.post("/api/estop").status_code in (200, 202)
        row = srv.wait_trial_end(tid, 10.0)
        assert row["status"] == "aborted" and "e-stop" in row["reason"]
        snap = wait_for(lambda: (s := srv.state())["state"] == "estop" and s, 5.0)
        assert snap["command_kpa"] == [0.0, 0.0]
        assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 409
        assert srv.http.post("/api/resume", json={"clear": "estop"}).status_code == 200
        assert srv.state()["state"] == "idle"


def test_a_twin_killed_under_the_loop_process_is_a_fault_naming_it(tmp_path):
    with _server(tmp_path) as srv:
        lab = srv.lab
        tid = _running_trial(srv)
        pid = lab.twin.pid
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        row = srv.wait_trial_end(tid, 20.0)
        print(f"twin kill -9 seen after {time.monotonic() - killed:.2f} s (loop process)")
        assert row["status"] == "aborted" and "digital twin died" in row["reason"], row
        wait_for(lambda: srv.state()["state"] == "fault", 10.0)
        # Resume starts the twin again and the loop process takes its new devices.
        assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 200
        assert lab.twin.pid != pid
        tid2 = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        assert srv.wait_trial_end(tid2, 40.0)["status"] == "converged"


@pytest.mark.slow
def test_a_twin_stopped_under_the_loop_process_is_a_fault_naming_it(tmp_path):
    with _server(tmp_path, state_source="vision") as srv:
        tid = _running_trial(srv)
        pid = srv.lab.twin.pid
        os.kill(pid, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            row = srv.wait_trial_end(tid, 30.0)
            print(f"twin SIGSTOP seen after {time.monotonic() - stopped:.2f} s (loop process)")
        finally:
            os.kill(pid, signal.SIGCONT)
        assert row["status"] == "aborted"
        assert "digital twin stopped responding" in row["reason"], row["reason"]


def test_a_tracking_trial_keeps_its_summary(tmp_path):
    """The procedure comes back with the trial's end: the summary is made here from it."""
    periodic = {"kind": "periodic", "between": [{"from_pressure_kpa": [10, 0]},
                                                {"from_pressure_kpa": [0, 10]}],
                "frequency_hz": 0.5, "duration_s": 3.0}
    with _server(tmp_path) as srv:
        r = srv.http.post("/api/trials", json={"name": "swing",
                                               "target": {"trajectory": periodic}})
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        srv.wait_trial_end(tid, 40.0)
        trial = wait_for(lambda: (t := srv.trial(tid))["tracking"] is not None and t, 20.0,
                         what="the tracking summary")
        assert trial["status"] == "completed"
        assert np.isfinite(trial["tracking"]["rms_error_after_first_cycle"])


def test_the_loop_process_vents_and_exits_when_the_web_process_is_gone(tmp_path):
    with _server(tmp_path) as srv:
        runner = srv.lab.runner
        _running_trial(srv)
        proc = runner.link.proc
        runner.stopping = True  # this test is the web process's death: no handling here
        runner._conn_out.close()  # what the kernel does to a dead web process's pipe end
        proc.wait(10.0)
        assert proc.returncode == 0
        assert _board_state(srv) == "VENTED"


def test_a_loop_process_that_cannot_start_says_why(tmp_path):
    from app.server.lab import Lab
    from app.server.settings import Settings
    from app.server.supervision.instance import StartupError

    rig = tmp_path / "hw.toml"
    text = open("rigs/hardware.toml").read()
    import re

    text = re.sub(r'port\s*=\s*"[^"]*"', 'port = "/dev/does-not-exist"', text)
    rig.write_text(text)
    lab = Lab(Settings(db=tmp_path / "lab.db", rig=rig, loop_process=True, viser=False))
    with pytest.raises(StartupError, match="control loop process did not start"):
        try:
            lab.start(None)
        finally:
            lab.stop()


def test_an_exception_in_the_loop_process_period_is_a_fault_and_a_dead_loop_thread_exits(
        tmp_path):
    with _server(tmp_path) as srv:
        runner = srv.lab.runner
        tid = _running_trial(srv)
        runner.raise_in_step(RuntimeError("injected bug"))
        row = srv.wait_trial_end(tid, 10.0)
        runner.raise_in_step(None)
        assert row["status"] == "aborted"
        assert "exception in step: RuntimeError: injected bug" in row["reason"], row
        wait_for(lambda: srv.state()["state"] == "fault", 10.0, what="fault")
        assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 200
        # Beyond the period's guard: the loop thread ends, so does its process (exit 3), and
        # the web process treats it as dead (vent, fault), never as a silent loop.
        tid = _running_trial(srv)
        old = runner.pid
        runner.raise_in_step(SystemExit("loop thread ends"))
        row = srv.wait_trial_end(tid, 20.0)
        assert row["status"] == "aborted"
        assert "control loop thread ended (SystemExit: loop thread ends)" in row["reason"], row
        state = wait_for(lambda: (s := srv.state())["state"] == "fault" and s, 10.0)
        assert "control loop process died" in state["fault"]["reason"]
        assert "exit code 3" in state["fault"]["reason"]
        assert _board_state(srv) == "VENTED"
        assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 200
        assert runner.pid != old and srv.state()["state"] == "idle"
