"""Bring your own controller on the server (issue 37): a controller from an installed package
runs a trial end to end on the twin in the loop process, its name, version and parameters in
the record; a controller that returns 45 kPa, NaN or the wrong length, raises, or sleeps past
its budget faults: the board vented, the trial aborted with the reason."""

from __future__ import annotations

import csv as csvmod
import io
import json

import pytest
from mcap.reader import make_reader

from tests.helpers.plugins import install
from tests.helpers.server_harness import LiveServer, wait_for

# The default path: the twin in its own process, the loop in its own (where the controller is
# built from its name); the in-process sim (twin=False) runs the same tests in one process.
SERVER = {"loop_process": True}


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    """One server (twin, loop process) for the module: each test leaves it idle."""
    tmp = tmp_path_factory.mktemp("custom_controllers")
    with pytest.MonkeyPatch.context() as mp:
        install(mp, tmp / "site")
        with LiveServer(tmp, **SERVER) as server:
            yield server


def test_a_controller_from_an_installed_package_runs_a_trial_and_is_recorded(srv):
    params = {"gain_pa_per_rad": 30000.0, "feedforward": True}
    tid = srv.start_trial(target={"from_pressure_kpa": [15.0, 0.0]}, timeout_s=3.0,
                          controller={"name": "tip-p", "params": params})
    row = srv.wait_trial_end(tid, 30.0)
    assert row["status"] in ("converged", "timeout"), row
    ctl = row["controller"]
    assert ctl["name"] == "tip-p" and ctl["version"] == "0.1.0"
    assert ctl["params"] == params
    assert ctl["stop_error"] > 0  # the QP settings it ran under are kept beside it
    samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
    assert len(samples) == row["samples_count"] > 5
    # It commanded: the feedforward's 15 kPa on muscle 1 reached the board.
    assert max(s["command_kpa"][0] for s in samples) > 10.0, samples[-1]
    # Each period keeps the controller's own record (migration 0008): tip-p's tip error,
    # which shrinks as the arm bends toward the target.
    # (A period without a new frame asked it nothing: null there.)
    errs = [s["controller"]["tip_error_rad"] for s in samples if s["controller"] is not None]
    assert len(errs) >= 2 and all(isinstance(e, float) for e in errs), samples[:3]
    assert abs(errs[-1]) < abs(errs[0]), (errs[0], errs[-1])
    # The CSV's header carries the record (and so its controller) too.
    csv = srv.http.get(f"/api/trials/{tid}/samples", params={"format": "csv"}).text
    head = [line for line in csv.splitlines() if line.startswith("# controller")]
    assert head and '"name":"tip-p"' in head[0] and "gain_pa_per_rad" in head[0], head
    # ...and each period's own record, the last column (empty where it was not asked).
    table = list(csvmod.DictReader(line for line in csv.splitlines()
                                   if not line.startswith("#")))
    assert len(table) == len(samples)
    kept = [json.loads(r["controller"]) for r in table if r["controller"]]
    assert [k["tip_error_rad"] for k in kept] == pytest.approx(errs), table[:2]
    # MCAP's /signals carry it too.
    mcap = srv.http.get(f"/api/trials/{tid}/export.mcap").content
    signals = [json.loads(m.data) for _s, c, m in make_reader(io.BytesIO(mcap)).iter_messages()
               if c.topic == "/signals"]
    assert [s["controller"]["tip_error_rad"] for s in signals
            if s["controller"] is not None] == pytest.approx(errs)
    # The default is still the paper's QP, with the record it always had.
    tid2 = srv.start_trial(target={"from_pressure_kpa": [10.0, 0.0]}, timeout_s=30.0)
    row2 = srv.wait_trial_end(tid2, 40.0)
    assert row2["status"] == "converged" and "name" not in row2["controller"]
    qp_samples = srv.http.get(f"/api/trials/{tid2}/samples").json()["samples"]
    assert qp_samples and all(s["controller"] is None for s in qp_samples)
    qp_csv = srv.http.get(f"/api/trials/{tid2}/samples", params={"format": "csv"}).text
    columns = next(line for line in qp_csv.splitlines() if not line.startswith("#"))
    assert not columns.endswith(",controller"), columns  # the paper's columns, unchanged


@pytest.mark.parametrize("how, words", [
    ("45kpa", "muscle 1: 45000 Pa outside [0, 30000] Pa"),
    ("nan", "muscle 2: nan is not finite"),
    ("length", "need 2 pressures (one per channel), got 3"),
    ("raise", "raised RuntimeError: deliberate failure"),
    # 40 ms, 2.4x its budget: past a period in one call, short of the stall rule's 0.2 s.
    ("sleep", "more than 1 period in one call"),
])
def test_a_misbehaving_controller_faults_vents_and_aborts_with_the_reason(srv, how, words):
    if srv.state()["state"] == "fault":  # a case before this one failed before its resume
        srv.http.post("/api/resume", json={"clear": "fault"})
    tid = srv.start_trial(target={"from_pressure_kpa": [15.0, 0.0]}, timeout_s=30.0,
                          controller={"name": "test-misbehave",
                                      "params": {"how": how, "after": 8,
                                                 "sleep_periods": 1.2}})
    row = srv.wait_trial_end(tid, 30.0)
    assert row["status"] == "aborted", row
    assert words in row["reason"] and "controller test-misbehave" in row["reason"], row
    assert "did not confirm" not in row["reason"], row  # the vent was confirmed
    state = wait_for(lambda: (s := srv.state())["state"] == "fault" and s, 10.0, what="fault")
    assert words in state["fault"]["reason"]
    # Its 8 good periods at 8 kPa reached the board; the vent takes the pressure away, as
    # the board reads it back (the loop reads it in every state).
    samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
    peak = max((v for s in samples for v in (s["measured_kpa"] or []) if v is not None),
               default=0.0)
    assert peak > 2.0, samples
    wait_for(lambda: (snap := srv.lab.hub.latest) is not None and snap["state"] == "fault"
             and snap["measured_kpa"] is not None and max(snap["measured_kpa"]) < 0.5,
             20.0, what="the vented board's pressures to fall")
    if srv.lab.twin is None:  # the in-process SimBoard: zero setpoints, disarmed
        board = srv.lab.rig.board
        assert not board.status().armed and not any(board._setpoints)
    assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 200


def test_bad_choices_are_refused_naming_them(srv):
    # 404 (no such controller) and 409 (its parameters refuse): the bodies are schema-valid.
    def post(controller):
        return srv.http.post("/api/trials", json={
            "name": "x", "target": {"from_pressure_kpa": [10, 0]}, "controller": controller})

    r = post({"name": "nope"})
    assert r.status_code == 404 and "controller.name" in r.text and "tip-p" in r.text, r.text
    r = post({"name": "tip-p", "params": {"gain_pa_per_rad": -1}})
    assert r.status_code == 409 and "gain_pa_per_rad: must be > 0" in r.text, r.text
    r = post({"name": "tip-p", "params": {"gian": 1}})
    assert r.status_code == 409 and "controller.params.gian" in r.text, r.text
    r = post({"params": {"gain_pa_per_rad": 1}})
    assert r.status_code == 409 and "need a controller.name" in r.text, r.text
    # The live controller's schema has no name: a named controller is a trial's choice.
    r = srv.http.put("/api/controller", json={"name": "tip-p"})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "name", r.text
