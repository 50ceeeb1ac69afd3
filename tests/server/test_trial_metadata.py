"""Run metadata over the API: tags and a note at start and changed later, search by substring,
filters, groups by target and tag, a diff of two trials' settings, deletion, the unreachable-
target warning, and the stored rig configuration."""

from __future__ import annotations

import pytest

from app.server.services.service import UNREACHABLE_RESIDUAL
from tests.helpers.server_harness import LiveServer


def _run(srv, **body) -> dict:
    r = srv.http.post("/api/trials", json={"timeout_s": 0.4, **body})
    assert r.status_code == 201, r.text
    srv.wait_trial_end(r.json()["id"])
    return r.json()


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("meta"), sim_speed=4.0) as s:
        s.a = _run(s, name="Fig6 run", target={"from_pressure_kpa": [10, 0]},
                   tags=["fig6", "10kPa"], note="first of the 100% campaign")
        s.b = _run(s, name="other", target={"from_pressure_kpa": [10, 0]}, tags=["fig6"],
                   controller={"gain_lower_bound": 3e4})
        s.c = _run(s, name="third", target={"from_pressure_kpa": [20, 0]})
        yield s


def _ids(srv, **params) -> list[int]:
    r = srv.http.get("/api/trials", params=params)
    assert r.status_code == 200, r.text
    return [t["id"] for t in r.json()]


def test_tags_note_shown_and_searched(srv):
    a, b, c = srv.a["id"], srv.b["id"], srv.c["id"]
    t = srv.trial(a)
    assert t["tags"] == ["fig6", "10kPa"] and t["note"] == "first of the 100% campaign"
    assert _ids(srv, q="FIG6") == [b, a]             # a tag, any case
    assert _ids(srv, q="campaign") == [a]            # the note
    assert _ids(srv, q="thir") == [c]                # the name
    assert _ids(srv, q="100%") == [a] and _ids(srv, q="%") == [a]  # % is literal
    assert _ids(srv, q="_") == []
    assert _ids(srv, tag="fig6") == [b, a] and _ids(srv, tag="fig") == []
    assert _ids(srv, kind="trial") == [c, b, a] and _ids(srv, kind="calibration") == []
    assert _ids(srv, status="completed") == []
    assert srv.http.get("/api/trials", params={"kind": "x"}).status_code == 422


def test_patch_changes_metadata_later(srv):
    c = srv.c["id"]
    r = srv.http.patch(f"/api/trials/{c}", json={"tags": ["late"], "note": "added after"})
    assert r.status_code == 200 and r.json()["tags"] == ["late"]
    assert _ids(srv, q="after") == [c] and srv.trial(c)["name"] == "third"
    assert srv.http.patch(f"/api/trials/{c}", json={"note": ""}).json()["note"] is None
    for bad in ({}, {"tags": ["x", "x"]}, {"tags": ["bad,comma"]}, {"extra": 1}):
        assert srv.http.patch(f"/api/trials/{c}", json=bad).status_code == 422, bad
    assert srv.http.patch("/api/trials/9999", json={"note": "x"}).status_code == 404
    srv.http.patch(f"/api/trials/{c}", json={"tags": []})


def test_groups_by_target_and_tag(srv):
    by_target = srv.http.get("/api/trials/groups", params={"by": "target"}).json()
    assert [(g["key"], g["count"]) for g in by_target] == [("from 10.0 / 0.0 kPa", 2),
                                                           ("from 20.0 / 0.0 kPa", 1)]
    assert by_target[0]["trial_ids"] == [srv.b["id"], srv.a["id"]]
    by_tag = {g["key"]: g["trial_ids"] for g in
              srv.http.get("/api/trials/groups", params={"by": "tag"}).json()}
    assert by_tag["fig6"] == [srv.b["id"], srv.a["id"]] and by_tag["10kPa"] == [srv.a["id"]]
    assert by_tag[""] == [srv.c["id"]]
    assert srv.http.get("/api/trials/groups", params={"by": "name"}).status_code == 422


def test_diff_of_two_trials(srv):
    d = srv.http.get("/api/trials/diff", params={"a": srv.a["id"], "b": srv.c["id"]}).json()
    changed = {r["key"]: (r["a"], r["b"]) for part in ("target", "controller", "rig")
               for r in d[part] if not r["same"]}
    assert changed["pressure_kpa"] == ([10, 0], [20, 0])
    assert all(r["same"] for r in d["controller"]) and all(r["same"] for r in d["rig"])
    assert d["rig"] and d["differing"] == len(changed)
    # What differs comes first in its part (issue 36).
    assert [r["same"] for r in d["target"]] == sorted(r["same"] for r in d["target"])
    assert d["target"][0]["key"] == "pressure_kpa" or not d["target"][0]["same"]
    d = srv.http.get("/api/trials/diff", params={"a": srv.a["id"], "b": srv.b["id"]}).json()
    assert [(r["key"], r["a"], r["b"]) for r in d["controller"] if not r["same"]] == [
        ("gain_lower_bound", 1e5, 3e4)]
    assert srv.http.get("/api/trials/diff", params={"a": 1, "b": 999}).status_code == 404


def test_unreachable_target_is_warned_before_it_runs(srv):
    ok = srv.a
    assert ok["warnings"] == [] and ok["target_residual"] < 0.1 * UNREACHABLE_RESIDUAL
    bad = _run(srv, name="S", target={"theta_markers_rad": [0.5, 1, 1.2, 1, 0.5, 0, -0.5, -1,
                                                             -1.2, -1]})
    assert bad["target_residual"] > 10 * UNREACHABLE_RESIDUAL
    # The search runs after the answer: the answer says so, the record and an event tell.
    assert bad["reach"] == "searching" and bad["warnings"] == []
    reach = srv.wait_reach(bad["id"])
    assert reach["searched"] and len(reach["warnings"]) == 1, reach
    assert "unreachable" in reach["warnings"][0]
    assert reach["nearest_reachable"]["error_rad"] > srv.trial(bad["id"])["controller"][
        "stop_error"]
    ev = [e for e in srv.events() if e["event"] == "target_reach" and e["trial_id"] == bad["id"]]
    assert len(ev) == 1 and ev[0]["warnings"] == reach["warnings"]
    assert ok["reach"] == "reachable"
    ok_reach = srv.trial(ok["id"])["reach"]
    assert ok_reach["target_residual"] == ok["target_residual"]
    assert not ok_reach["searched"] and ok_reach["warnings"] == []
    assert srv.http.delete(f"/api/trials/{bad['id']}").status_code == 204


S_SHAPE = [0.5, 1, 1.2, 1, 0.5, 0, -0.5, -1, -1.2, -1]


def test_set_target_answers_with_its_reach(srv):
    """The operator learns at "Set target" that a target is out of reach, not at the start."""
    ok = srv.http.put("/api/target", json={"from_pressure_kpa": [10, 0]})
    assert ok.status_code == 200, ok.text
    reach = ok.json()["reach"]
    assert not reach["searched"] and reach["warnings"] == []
    assert reach["target_residual"] < 0.1 * UNREACHABLE_RESIDUAL
    # The live target's record (what a trial naming none stores) carries no reach.
    assert srv.http.get("/api/target").json().get("reach") is None
    bad = srv.http.put("/api/target", json={"theta_markers_rad": S_SHAPE})
    assert bad.status_code == 200, bad.text
    reach = bad.json()["reach"]
    assert reach["searched"] and len(reach["warnings"]) == 1, reach
    assert reach["warnings"][0].startswith("target unreachable")
    assert reach["nearest_reachable"]["error_rad"] > srv.http.get(
        "/api/controller").json()["stop_error"]
    assert len(reach["nearest_reachable"]["pressure_kpa"]) == 2
    # Set all the same: the reach is advice.
    assert srv.http.get("/api/target").json()["source"] == "markers"


def test_controller_defaults_are_the_rig_files_whatever_was_set(srv):
    before = srv.http.get("/api/controller/defaults")
    assert before.status_code == 200, before.text
    rig = srv.lab.rig_params.controller
    assert before.json()["gain_lower_bound"] == rig.gain_lower_bound
    assert before.json()["stop_error"] == rig.stop_error
    assert before.json()["p_max_kpa"] == rig.max_pressure_pa * 1e-3
    changed = srv.http.put("/api/controller", json={"gain_lower_bound": 1e4, "hold_s": 0.5})
    assert changed.status_code == 200, changed.text
    try:
        assert srv.http.get("/api/controller").json()["gain_lower_bound"] == 1e4
        assert srv.http.get("/api/controller/defaults").json() == before.json()
        # What a trial sends (every settable field) is accepted as it is.
        body = {k: v for k, v in before.json().items() if k != "rate_hz"}
        t = _run(srv, name="defaults", target={"from_pressure_kpa": [5, 0]}, controller=body)
        ran = srv.trial(t["id"])["controller"]
        assert ran == before.json(), ran
    finally:
        srv.http.put("/api/controller", json={"gain_lower_bound": rig.gain_lower_bound,
                                              "hold_s": before.json()["hold_s"]})


def test_delete_and_rig_config(srv):
    tid = _run(srv, name="to delete", target={"from_pressure_kpa": [3, 0]})["id"]
    rig_id = srv.trial(tid)["rig_config_id"]
    assert srv.http.delete(f"/api/trials/{tid}").status_code == 204
    assert srv.http.get(f"/api/trials/{tid}").status_code == 404
    assert srv.http.get(f"/api/trials/{tid}/samples").status_code == 404
    assert srv.http.delete(f"/api/trials/{tid}").status_code == 404
    running = srv.http.post("/api/trials", json={"name": "r", "timeout_s": 30,
                                                 "target": {"from_pressure_kpa": [5, 0]}})
    rid = running.json()["id"]
    assert srv.http.delete(f"/api/trials/{rid}").status_code == 409
    srv.http.post(f"/api/trials/{rid}/stop")
    rig = srv.http.get(f"/api/rig-configs/{rig_id}").json()
    assert rig["name"] == "sim" and "grid" in rig["params"]
    assert srv.http.get("/api/rig-configs/999").status_code == 404
