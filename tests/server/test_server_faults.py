"""Every fault the loop guards against, injected during a trial: the board is vented, the trial
ends ``aborted`` with the reason, the loop waits in ``fault`` until an explicit resume."""

from __future__ import annotations

import numpy as np
import pytest

from core.devices.base import Frame
from tests.helpers.server_harness import LiveServer, wait_for


def _silent_camera(lab):
    lab.rig.camera.grab = lambda timeout_s=0.0: None
    return "camera silent"


def _blank_frames(lab):
    # A white frame through the real estimator: no markers at all.
    cam = lab.rig.camera
    blank = np.full((lab.rig_params.camera.height_px, lab.rig_params.camera.width_px, 3), 255,
                    np.uint8)
    real = cam.grab
    cam.grab = lambda timeout_s=0.0: (lambda f: Frame(blank, f.timestamp_s, f.index))(
        real(timeout_s))
    return "too few markers: 0 of 10"


def _board_fault(lab):
    lab.rig.board.inject_fault("overpressure trip")
    return "board fault: overpressure trip"


def _solver_failure(lab):
    ctl = lab.runner.local.trial.spec.controller  # the loop's own (in this process)
    ctl.solve = lambda *a, **k: ctl._failed("OSQP: primal infeasible", 0.0)
    return "solver failure: OSQP: primal infeasible"


def _exception(lab):
    def boom():
        raise RuntimeError("boom in the step")
    lab.runner.local.step_hook = boom
    return "exception in step: RuntimeError: boom in the step"


FAULTS = {
    "camera_silent": (_silent_camera, "vision"),
    "too_few_markers": (_blank_frames, "vision"),
    "board_fault": (_board_fault, "truth"),
    "solver_failure": (_solver_failure, "truth"),
    "exception_in_step": (_exception, "truth"),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_fault_vents_and_aborts_with_its_reason(tmp_path, name):
    inject, source = FAULTS[name]
    # In-process sim: the faults are injected into its SimBoard and SimCamera.
    with LiveServer(tmp_path, state_source=source, sim_speed=2.0, twin=False) as srv:
        lab = srv.lab
        tid = srv.start_trial(target={"from_pressure_kpa": [30, 0]}, timeout_s=120)
        srv.wait_samples(tid, 5)
        assert lab.rig.board.status().armed
        reason = inject(lab)
        t = srv.wait_trial_end(tid)
        assert t["status"] == "aborted"
        assert reason in t["reason"], t["reason"]
        assert t["samples_count"] >= 5
        board = lab.rig.board
        assert not board.status().armed, "board not vented"
        assert list(board.commanded_pa) == [0.0, 0.0]
        snap = wait_for(lambda: (s := srv.state())["state"] == "fault" and s)
        assert reason in snap["fault"]["reason"] and snap["fault"]["at"].endswith("Z")
        assert snap["trial"] is None and snap["command_kpa"] == [0.0, 0.0]
        events = [(e["event"], e["trial_id"]) for e in srv.events()]
        assert ("trial_aborted", tid) in events and ("fault", None) in events
        # No trial and no open-loop command until an explicit resume.
        r = srv.http.post("/api/trials", json={"name": "x", "target": {"capture": True}})
        assert r.status_code == 409
        assert srv.http.post("/api/pressure", json={"pressure_kpa": [1, 0]}).status_code == 409
        # Stays faulted for a while (nothing re-arms by itself).
        lab.runner.local.submit(lambda: None)
        assert lab.runner.state == "fault" and not board.status().armed

        # Repair and resume.
        lab.runner.local.step_hook = None
        if source == "vision":
            lab.rig.camera.grab = type(lab.rig.camera).grab.__get__(lab.rig.camera)
        r = srv.http.post("/api/resume")
        assert r.status_code == 200 and r.json()["state"] == "idle", r.text
        assert board.status().armed and board.status().fault is None
        wait_for(lambda: srv.state()["state"] == "idle" and srv.state()["fault"] is None)


def test_invalid_estimates_within_the_grace_are_held(tmp_path):
    """One lost frame (or two) keeps the last command; the third in a row is the fault."""
    with LiveServer(tmp_path, state_source="vision", estimate_grace_periods=2,
                    twin=False) as srv:  # invalid estimates injected in-process
        lab = srv.lab
        tid = srv.start_trial(target={"from_pressure_kpa": [20, 0]}, timeout_s=60)
        srv.wait_samples(tid, 3)
        cam = lab.rig.camera
        real = cam.grab
        blank = np.full((720, 1280, 3), 255, np.uint8)
        left = {"n": 2}

        def flaky(timeout_s=0.0):
            f = real(timeout_s)
            if left["n"] > 0:
                left["n"] -= 1
                return Frame(blank, f.timestamp_s, f.index)
            return f

        lab.runner.local.submit(lambda: setattr(cam, "grab", flaky))
        wait_for(lambda: left["n"] == 0)
        lab.runner.local.submit(lambda: None)
        assert lab.runner.local.state == "running"
        srv.http.post(f"/api/trials/{tid}/stop")


# -- real faults of the twin process (issue 22): still caught once faults are judged in the
# rig's terms. Each reports how long the fault took to be seen (bench/README.md has figures;
# no timing is asserted here).

GENTLE = {"gain_lower_bound": 3e4, "stop_error": 1e-3}  # a trial that is still running


def _twin_trial(srv):
    tid = srv.start_trial(target={"from_pressure_kpa": [5.0, 0.0]}, timeout_s=60.0,
                          controller=GENTLE)
    srv.wait_samples(tid, 5)
    return tid


@pytest.mark.slow
def test_a_twin_stopped_with_sigstop_is_a_fault_naming_it(tmp_path):
    """A twin stopped outright (not slowed) stops its own clock, so rig-time silence cannot see
    it: its supervisor does (the process's state), with the heartbeat behind it. Without them
    the fault came only from the board link, a second later, and blamed the cable."""
    import os
    import signal
    import time

    with LiveServer(tmp_path, twin=True, state_source="vision",
                    loop_process=False) as srv:  # reaches into its board
        lab = srv.lab
        tid = _twin_trial(srv)
        pid = lab.twin.pid
        os.kill(pid, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            row = srv.wait_trial_end(tid, 30.0)
            seen_s = time.monotonic() - stopped
        finally:
            os.kill(pid, signal.SIGCONT)
        print(f"SIGSTOP of the twin seen after {seen_s:.2f} s")
        assert row["status"] == "aborted"
        assert "digital twin stopped responding" in row["reason"], row["reason"]
        snap = wait_for(lambda: (s := srv.state())["state"] == "fault" and s)
        assert snap["command_kpa"] == [0.0, 0.0] and not lab.rig.board.status().armed


@pytest.mark.slow
def test_the_twins_serial_line_closed_is_a_board_fault(tmp_path):
    """The pty gone under the host (the USB cable pulled, on the arm): the next write fails,
    the link is down, and the reason says what to check."""
    import time

    with LiveServer(tmp_path, twin=True, state_source="vision",
                    loop_process=False) as srv:  # reaches into its board
        lab = srv.lab
        tid = _twin_trial(srv)
        closed = {}

        def pull():
            lab.rig.board._transport.close()
            closed["at"] = time.monotonic()
        lab.runner.local.submit(pull)
        row = srv.wait_trial_end(tid, 30.0)
        print(f"closed pty seen after {time.monotonic() - closed['at']:.2f} s")
        assert row["status"] == "aborted"
        assert "board fault: link" in row["reason"] and "USB cable" in row["reason"], row
        assert not lab.rig.board.status().connected and not lab.rig.board.status().armed
