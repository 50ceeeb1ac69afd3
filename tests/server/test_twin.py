"""The digital twin as its own process (issue 11): the server reaches it like hardware, through
SerialBoard on the twin's pty and the shared-memory camera, and a twin that dies is a device
fault. One twin-backed server serves the tests in order (a twin costs seconds to start)."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from core.devices.shm_camera import ShmCamera, ShmFrameWriter, ShmTruthReader
from tests.helpers.server_harness import LiveServer, wait_for

pytestmark = pytest.mark.slow
GENTLE = {"gain_lower_bound": 3e4}


def test_shm_camera_gives_the_newest_frame_once_and_faults_when_it_stops(tmp_path):
    name = f"softarm-test-{os.getpid()}"
    writer = ShmFrameWriter(name, 8, 6)
    try:
        cam = ShmCamera(name, dead_after_s=0.2)
        try:
            assert cam.grab(0.0) is None  # nothing written yet
            for k in range(3):
                writer.write(np.full((8, 6, 3), k, np.uint8), 10.0 + k)
            f = cam.grab(0.0)
            assert f.index == 2 and f.timestamp_s == 12.0 and np.all(f.image == 2)
            assert cam.grab(0.01) is None  # the same frame is not returned twice
            writer.write(np.full((8, 6, 3), 7, np.uint8), 13.0)
            assert np.all(cam.grab(0.0).image == 7)
            with pytest.raises(Exception, match="delivered no frame"):
                cam.grab(0.5)
        finally:
            cam.close()
    finally:
        writer.close()
    assert not os.path.exists(f"/dev/shm/{name}")


@pytest.fixture(scope="module")
def twin_server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("twin")
    # A real-time twin on a shared 2-core box: its camera thread can stall for longer than the
    # 0.5 s the loop allows by default, which would end these tests with "camera silent".
    # The default path (`make run`): the loop in a process of its own. (As a thread of the test
    # process it stalled in CI with this process held: issue 38's stop, app/server/supervision/
    # watchdog.py WatchHolds.) The tests read the twin through its endpoints, as a bench does.
    with LiveServer(tmp, twin=True, state_source="vision", camera_silence_s=1.5) as srv:
        yield srv


def _truth(srv) -> ShmTruthReader:
    return ShmTruthReader(srv.lab.twin.endpoints.truth)


def test_a_trial_converges_through_the_twin_process(twin_server):
    srv = twin_server
    lab = srv.lab
    assert lab.runner.local is None and lab.runner.link.pid not in (os.getpid(), lab.twin.pid)
    assert lab.twin.pid != os.getpid()
    assert lab.twin.endpoints.board_port.startswith("/dev/pts/")
    truth = _truth(srv)
    try:
        before = truth.read()[3]
        # A gentler gain bound than the rig's 1e5: with the real-time loop's delay the
        # default's first swing overshoots until the tip leaves the camera's view at times (a
        # fault, as it would be on the arm).
        tid = srv.start_trial(target={"from_pressure_kpa": [5.0, 0.0]}, timeout_s=25.0,
                              controller=GENTLE)
        row = srv.wait_trial_end(tid, 40.0)
        assert row["status"] == "converged", row
        _theta, plant_t, rtf, after, _stamp = truth.read()
    finally:
        truth.close()
    # Every period's command (one SETR: protocol 3 answers a setpoint with the reading)
    # crossed the pty into the twin's emulator.
    assert after - before >= row["samples_count"] * 0.9, (before, after, row)
    assert 0.5 < rtf < 1.5 and plant_t > 1.0
    assert srv.state()["measured_kpa"][0] > 0.5  # the twin's regulator, read over the pty


def test_killing_the_twin_mid_trial_vents_aborts_and_faults(twin_server):
    srv = twin_server
    lab = srv.lab
    # A stopping error it cannot reach: the trial is still running when the twin dies.
    tid = srv.start_trial(target={"from_pressure_kpa": [5.0, 0.0]}, timeout_s=25.0,
                          controller={**GENTLE, "stop_error": 1e-3})
    srv.wait_samples(tid, 10)  # the trial running, its samples recorded
    pid = lab.twin.pid
    os.kill(pid, signal.SIGKILL)
    row = srv.wait_trial_end(tid, 10.0)
    assert row["status"] == "aborted" and "digital twin died" in row["reason"], row
    assert f"pid {pid}" in row["reason"]
    state = srv.state()
    assert state["state"] == "fault" and "digital twin died" in state["fault"]["reason"]
    # No command held (the board died with the twin; the loop process's handle is closed).
    assert state["command_kpa"] == [0.0, 0.0], state


def test_restarting_the_server_restarts_the_twin(tmp_path):
    with LiveServer(tmp_path, twin=True) as srv:
        first = srv.lab.twin.pid
        wait_for(lambda: srv.state()["measured_kpa"] is not None, 10.0, what="a board reading")
        os.kill(first, signal.SIGKILL)
        wait_for(lambda: srv.state()["state"] == "fault", 10.0, what="the fault")
    assert not os.path.exists(f"/proc/{first}")
    with LiveServer(tmp_path, twin=True) as srv:
        assert srv.lab.twin.pid != first
        wait_for(lambda: srv.state()["state"] == "idle"
                 and srv.state()["measured_kpa"] is not None, 10.0, what="idle on a new twin")
    twin_pid = srv.lab.twin.pid
    wait_for(lambda: not os.path.exists(f"/proc/{twin_pid}"), 5.0, what="the twin to stop")


def test_a_twin_in_another_process_over_tcp(tmp_path):
    """docker-compose.yml's layout: the twin started on its own (board on TCP, fixed names),
    the server given its endpoints; a trial converges through it."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from tests.helpers.server_harness import free_port

    name = f"softarm-ext-{os.getpid()}"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "twin", "--name", name,
                             "--board-tcp", f"127.0.0.1:{port}"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True,
                            cwd=Path(__file__).resolve().parents[2])
    try:
        endpoints = json.loads(proc.stdout.readline())
        assert endpoints["board_port"] == f"socket://127.0.0.1:{port}"
        with LiveServer(tmp_path, twin=True, twin_endpoints=json.dumps(endpoints)) as srv:
            assert srv.lab.twin.pid == proc.pid
            tid = srv.start_trial(target={"from_pressure_kpa": [5.0, 0.0]}, timeout_s=25.0,
                                  controller=GENTLE)
            row = srv.wait_trial_end(tid, 40.0)
            assert row["status"] == "converged", row
        assert proc.poll() is None  # the server stops no twin it did not start
    finally:
        proc.terminate()
        proc.wait(10)
