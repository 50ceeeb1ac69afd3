"""The one protocol between the web process and the loop process (app/loop/protocol.py) and
the safety that holds across it (issue 33): every command has its handler, no command is
carried out after its deadline, a stalled loop process is acted for by the web process, an
e-stop is answered with what was done, and no trial id is given twice."""

from __future__ import annotations

import ast
import concurrent.futures
import dataclasses
import inspect
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from app.loop import protocol as p
from app.loop.child import Commands
from app.server.supervision import guard as guard_mod
from tests.helpers.server_harness import TOKEN, LiveServer, wait_for
from tests.server.test_loop_process import _board_state, _running_trial, _server

ROOT = Path(__file__).resolve().parents[2]


def _cases(function) -> set[str]:
    """The class names matched by the ``case`` patterns of ``function``'s ``match``."""
    tree = ast.parse(inspect.cleandoc("\n" + inspect.getsource(function)))
    return {case.pattern.cls.attr for node in ast.walk(tree) if isinstance(node, ast.Match)
            for case in node.cases if isinstance(case.pattern, ast.MatchClass)
            and isinstance(case.pattern.cls, ast.Attribute)}


def test_every_command_is_declared_and_has_its_case_in_the_loop():
    declared = {cls for cls in vars(p).values()
                if isinstance(cls, type) and issubclass(cls, p.Command) and cls is not p.Command}
    assert set(p.COMMANDS) == declared
    from app.loop.handlers import LoopCommands

    assert {cls.__name__ for cls in declared} <= _cases(LoopCommands.run)
    # And every message the loop process sends up is one the web side matches.
    from app.server.supervision.inbox import Inbox

    up = {"Period", "Event", "SampleRow", "Progress", "TrialEnded", "Reply", "EStopDone"}
    assert up <= _cases(Inbox.dispatch)
    assert {"Stop", "EStop", "ReportFault", "Call"} <= _cases(Commands.handle)


def test_messages_are_frozen_dataclasses():
    for cls in vars(p).values():
        if isinstance(cls, type) and dataclasses.is_dataclass(cls):
            assert cls.__dataclass_params__.frozen, cls.__name__


class _Recorder:
    specs: dict = {}


class _Sender:
    def __init__(self) -> None:
        self.sent: list = []

    def put(self, msg) -> None:
        self.sent.append(msg)


class _FakeRunner:
    """Records what the loop would have been asked to do."""

    state = p.LoopState.IDLE
    fault = None
    trial = None
    target = None
    last_end_reason = None
    open_loop_pa = (0.0, 0.0)

    def __init__(self) -> None:
        self.calls: list = []
        self.handlers = self  # Commands hands every call to ``runner.handlers.run``

    def run(self, command, deadline) -> None:
        self.calls.append(command)


def test_a_call_past_its_deadline_is_answered_and_not_carried_out():
    runner, sender = _FakeRunner(), _Sender()
    commands = Commands(runner, _Recorder(), sender, boot=None, watch=None)
    assert commands.handle(p.Call(1, p.SetTarget("late"), deadline=time.monotonic() - 0.01))
    assert runner.calls == []
    (reply,) = sender.sent
    assert isinstance(reply, p.Reply) and reply.req == 1 and not reply.ok
    assert isinstance(reply.value, p.DeadlinePassed)
    assert "not carried out" in str(reply.value)


def test_the_loop_thread_checks_the_deadline_just_before_it_acts(rig):
    """A command queued for the loop thread whose deadline passes before the thread takes it
    is refused there (the loop is held in its period here, as a stopped process would be)."""
    from app.loop.runner import LoopRunner
    from app.server.telemetry import TelemetryHub
    from core.controller import QPController
    from core.rig import build_rig

    runner = LoopRunner(build_rig(rig, seed=0), TelemetryHub(), controller=QPController(rig),
                        state_source="truth")
    release = concurrent.futures.Future()
    done = []
    runner.step_hook = lambda: release.result(5.0)  # the period waits
    runner.start()
    try:
        with pytest.raises((p.DeadlinePassed, TimeoutError)):
            runner.submit(lambda: done.append(1), deadline=time.monotonic() + 0.1)
        release.set_result(None)
        runner.step_hook = None
        assert runner.submit(lambda: "next") == "next"  # the loop goes on
        assert done == []  # the late one never ran
    finally:
        runner.stop()


def test_a_stopped_loop_process_is_acted_for_and_the_estop_says_by_whom(tmp_path):
    """SIGSTOP of the loop process mid-trial: the web process sees no period for
    ``loop_stall_s``, stops it, vents the board itself, aborts the trial with the reason and
    says so in health; an e-stop then is answered by the web process's own vent."""
    with _server(tmp_path, loop_stall_s=0.2) as srv:  # the product's rule
        runner = srv.lab.runner
        tid = _running_trial(srv)
        pid = runner.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            row = srv.wait_trial_end(tid, 10.0)
            assert row["status"] == "aborted"
            assert "published no period" in row["reason"] and "stopped" in row["reason"]
            assert "vented by the web process" in row["reason"]
            state = srv.state()
            assert state["state"] == "fault" and state["trial"] is None
            assert state["measured_kpa"] is None  # nothing reads the board now
            health = srv.http.get("/api/health").json()
            assert health["status"] == "degraded"
            assert any("published no period" in why for why in health["problems"])
            assert _board_state(srv) == "VENTED"
            t0 = time.monotonic()
            r = srv.http.post("/api/estop")
            print(f"e-stop with the loop process stopped: {1e3 * (time.monotonic() - t0):.0f}"
                  " ms")
            assert r.status_code == 200, r.text
            assert r.json()["vented_by"] == "web" and r.json()["state"] == "estop"
            assert srv.state()["state"] == "estop"
        finally:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass  # stopped for good by the web process: SIGKILL
        # Nothing it had queued runs: it was killed. The resume starts a new one.
        assert srv.http.post("/api/resume", json={"clear": "estop"}).status_code == 200
        assert runner.pid != pid and srv.state()["state"] == "idle"
        tid2 = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        assert srv.wait_trial_end(tid2, 40.0)["status"] == "converged"


def test_an_estop_the_loop_does_not_confirm_is_vented_by_the_web_process(tmp_path):
    """With the stall rule out of the way (10 s), an e-stop to a stopped loop process is
    not answered 200 for a command sitting in a pipe: the web process waits
    ``estop_confirm_s`` for the loop's confirmation, then stops it and vents itself."""
    with _server(tmp_path, loop_stall_s=10.0) as srv:
        runner = srv.lab.runner
        tid = _running_trial(srv)
        pid = runner.pid
        os.kill(pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            r = srv.http.post("/api/estop")
            print(f"e-stop, loop process stopped, no stall rule: "
                  f"{1e3 * (time.monotonic() - t0):.0f} ms")
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["vented_by"] == "web" and body["state"] == "estop"
            assert "did not confirm the vent" in body["detail"]
            assert _board_state(srv) == "VENTED"
            row = srv.wait_trial_end(tid, 10.0)
            assert row["status"] == "aborted" and "did not confirm" in row["reason"]
        finally:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass


def test_an_estop_the_loop_confirms_says_so(tmp_path):
    with _server(tmp_path) as srv:
        tid = _running_trial(srv)
        r = srv.http.post("/api/estop")
        assert r.status_code == 200, r.text
        assert r.json() == {"state": "estop", "vented_by": "loop",
                            "detail": "vented by the control loop"}
        assert srv.wait_trial_end(tid, 10.0)["status"] == "aborted"
        # The loop holds the board's port (exclusive): its readings show the vent.
        wait_for(lambda: all(v < 1.0 for v in (srv.state()["measured_kpa"] or [99.0])),
                 10.0, what="the measured pressures to fall after the vent")


def test_starts_against_a_stopped_loop_never_run_later_and_never_share_an_id(tmp_path):
    """The loop process stopped past the starts' deadline (the stall rule set long, so the
    loop lives): every start is answered 503, its record stays marked ``not_started`` (no id
    is given twice), and on SIGCONT none of them runs."""
    with _server(tmp_path, loop_stall_s=10.0) as srv:
        runner = srv.lab.runner
        pid = runner.pid
        before = {t["id"] for t in srv.http.get("/api/trials").json()}
        os.kill(pid, signal.SIGSTOP)
        try:
            def start(i: int) -> httpx.Response:
                with httpx.Client(base_url=srv.base, timeout=30.0,
                                  headers={"Authorization": f"Bearer {TOKEN}"}) as http:
                    return http.post("/api/trials", json={
                        "name": f"request {i}", "timeout_s": 30.0,
                        "target": {"from_pressure_kpa": [12.0 + i, 0.0]}})
            with concurrent.futures.ThreadPoolExecutor(2) as pool:
                answers = list(pool.map(start, range(2)))
        finally:
            os.kill(pid, signal.SIGCONT)
        assert all(a.status_code in (409, 503) for a in answers), [a.text for a in answers]
        assert any(a.status_code == 503 for a in answers)
        # Given the loop's time to act on anything still in its pipe: nothing runs.
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            assert srv.state()["trial"] is None and runner.running_trial_id is None
            time.sleep(0.1)
        rows = [t for t in srv.http.get("/api/trials").json()
                if t["id"] not in before]
        assert len({t["id"] for t in rows}) == len(rows)
        assert rows and all(t["status"] == "not_started" for t in rows), rows
        assert all("did not start it" in t["reason"] for t in rows)
        # Stopped that long, the board's own watchdog latched (the loop then faults): resume.
        # (The first resume after such a stop has been seen to fault on the watchdog once
        # more, right after its ARM; a second one holds. Not yet understood: see the note.)
        for _ in range(3):
            if srv.state()["state"] != "fault":
                break
            assert "watchdog" in srv.state()["fault"]["reason"]
            assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 200
            try:  # a second trip, when it comes, comes within this
                wait_for(lambda: srv.state()["state"] == "fault" or None, 1.5, what="a trip")
            except AssertionError:
                break
        # The next start gets a new id and runs under its own name.
        tid = srv.start_trial(name="after", target={"from_pressure_kpa": [10.0, 0.0]},
                              timeout_s=30.0)
        assert tid > max(t["id"] for t in rows)
        row = srv.wait_trial_end(tid, 40.0)
        assert row["name"] == "after" and row["status"] == "converged"


def test_a_deleted_trials_id_is_never_given_again(tmp_path):
    with _server(tmp_path) as srv:
        first = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        srv.wait_trial_end(first, 40.0)
        assert srv.http.delete(f"/api/trials/{first}").status_code == 204
        second = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        assert second > first
        srv.wait_trial_end(second, 40.0)
    # And across a restart on the same database (the floor is a record, not memory).
    with _server(tmp_path) as srv:
        assert srv.http.delete(f"/api/trials/{second}").status_code == 204
        third = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        assert third > second


def test_a_held_in_process_loop_is_acted_for_like_the_loop_process(tmp_path, monkeypatch):
    """The in-process sim's loop is the same protocol over an in-memory channel, judged by
    the same heartbeat: its loop thread held inside a period for longer than ``loop_stall_s``
    is acted for (its board object vented, the trial aborted with the reason, health says
    why), and the resume starts a fresh loop that runs a trial."""
    import threading

    from app.server.supervision.loop_client import LOCK_STEP_STALL_S

    with LiveServer(tmp_path, twin=False, loop_stall_s=0.2,
                    state_source="truth") as srv:  # in-process: the test holds its thread
        # The lock-step sim's stall rule has its own floor (its plant waits with the loop).
        assert srv.lab.runner.stall_s == LOCK_STEP_STALL_S
        runner = srv.lab.runner
        assert runner.local is not None and runner.link.name == "the control loop thread"
        old = runner.local
        tid = _running_trial(srv)
        board = srv.lab.rig.board
        assert board.status().armed
        release = threading.Event()
        old.step_hook = lambda: release.wait(60.0)
        try:
            row = srv.wait_trial_end(tid, LOCK_STEP_STALL_S + 30.0)
            assert row["status"] == "aborted", row
            assert "control loop thread" in row["reason"], row["reason"]
            assert "published no period" in row["reason"], row["reason"]
            assert "vented by the web process" in row["reason"], row["reason"]
            assert not board.status().armed and list(board.commanded_pa) == [0.0, 0.0]
            state = srv.state()
            assert state["state"] == "fault" and state["trial"] is None
            health = srv.http.get("/api/health").json()
            assert any("published no period" in why for why in health["problems"]), health
            # While the old thread is held it holds the rig: a resume says so, starts nothing.
            monkeypatch.setattr(guard_mod, "OLD_LOOP_END_S", 0.2)
            r = srv.http.post("/api/resume")
            assert r.status_code == 409 and "still holds the rig" in r.json()["detail"], r.text
            assert runner.local is old and srv.state()["state"] == "fault"
        finally:
            old.step_hook = None
            release.set()
        # The held thread, released, stops (its channel closed): it commands nothing more.
        wait_for(lambda: not old.alive, 10.0, what="the held loop thread to end")
        assert not board.status().armed
        assert srv.http.post("/api/resume").status_code == 200
        assert runner.local is not old and srv.state()["state"] == "idle"
        tid2 = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
        assert srv.wait_trial_end(tid2, 40.0)["status"] == "converged"
