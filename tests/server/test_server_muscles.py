"""Pressure vectors of the rig's length (issue 16): every pressure vector the API takes has one
entry per muscle; a wrong length is a 422 naming the field and the rig's muscle count, and
/api/health lists the muscles in channel order. On the paper's two-muscle arm (rigs/sim.toml)
and on the four-muscle two-section arm (rigs/sim_2section.toml)."""

from __future__ import annotations

import pytest

from app.server.api.errors import Unprocessable
from app.server.api.schemas import TargetSpec
from app.server.lab import Lab
from app.server.services.service import shape_pressures_kpa
from app.server.settings import Settings
from core.params import PlantParams, load_rig
from tests.helpers.server_harness import LiveServer, raw_json

TWO_SECTION = "rigs/sim_2section.toml"


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("muscles")) as s:
        yield s


def _wrong_length(n: int) -> list[tuple[str, str, str, str]]:
    """(method, url, body, field) with a pressure vector of length n."""
    v = ", ".join(["1"] * n)
    return [
        ("POST", "/api/pressure", f'{{"pressure_kpa": [{v}]}}', "pressure_kpa"),
        # The live target's errors are named under target., as its range errors always were.
        ("PUT", "/api/target", f'{{"from_pressure_kpa": [{v}]}}', "target.from_pressure_kpa"),
        ("POST", "/api/trials", f'{{"name": "x", "target": {{"from_pressure_kpa": [{v}]}}}}',
         "target.from_pressure_kpa"),
        ("POST", "/api/targets", f'{{"name": "wrong", "from_pressure_kpa": [{v}]}}',
         "target.from_pressure_kpa"),
        ("POST", "/api/calibrations",
         f'{{"pressures_kpa": [[0, 0], [{v}], [0, 2]]}}', "pressures_kpa[1]"),
    ]


@pytest.mark.parametrize("n", [1, 3, 8])
def test_a_pressure_vector_of_the_wrong_length_is_refused_naming_the_count(srv, n):
    for method, url, body, field in _wrong_length(n):
        before = (srv.http.get("/api/target").json(), list(srv.lab.runner.open_loop_pa),
                  srv.http.get("/api/trials").json(), srv.http.get("/api/targets").json())
        r = raw_json(srv.http, method, url, body)
        assert r.status_code == 422, (url, r.text)
        err = r.json()["errors"][0]
        assert err["field"] == field, (url, err)
        assert "the rig has 2 muscles" in err["message"] and f"got {n}" in err["message"]
        after = (srv.http.get("/api/target").json(), list(srv.lab.runner.open_loop_pa),
                 srv.http.get("/api/trials").json(), srv.http.get("/api/targets").json())
        assert after == before


def test_more_than_eight_pressures_are_refused_by_the_schema(srv):
    r = srv.http.post("/api/pressure", json={"pressure_kpa": [0] * 9})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "pressure_kpa"


def test_health_lists_the_two_muscles_in_channel_order(srv):
    h = srv.http.get("/api/health").json()
    assert h["n_muscles"] == 2
    assert h["muscles"] == [
        {"name": "muscle1", "side": 1, "span_start_m": 0.0, "span_end_m": 0.3,
         "offset_m": 0.018, "max_pressure_kpa": 30.0, "angle_deg": 90.0},
        {"name": "muscle2", "side": -1, "span_start_m": 0.0, "span_end_m": 0.3,
         "offset_m": 0.018, "max_pressure_kpa": 30.0, "angle_deg": -90.0}]
    assert h["max_pressure_kpa"] == 30.0  # as before: the lowest channel's


def test_the_schema_states_the_rigs_length_for_every_pressure_vector(srv):
    schemas = srv.http.get("/openapi.json").json()["components"]["schemas"]
    vectors = [schemas["PressureCommand"]["properties"]["pressure_kpa"],
               schemas["TargetSpec"]["properties"]["from_pressure_kpa"]]
    calib = schemas["CalibrationCreate"]["properties"]["pressures_kpa"]
    vectors.append(next(a for a in calib["anyOf"] if a.get("type") == "array")["items"])
    for v in vectors:
        assert (v["minItems"], v["maxItems"]) == (2, 2), v
        assert v["items"]["maximum"] == 30.0


def test_the_shape_preview_takes_the_list_form_and_the_pair_form_alike(srv):
    pair = srv.http.get("/api/shape", params={"p1_kpa": 12, "p2_kpa": 3})
    listed = srv.http.get("/api/shape?pressure_kpa=12&pressure_kpa=3")
    assert pair.status_code == listed.status_code == 200
    assert pair.json() == listed.json() and listed.json()["pressure_kpa"] == [12, 3]
    for query, field in (("pressure_kpa=1", "pressure_kpa"),
                         ("pressure_kpa=1&pressure_kpa=2&pressure_kpa=3", "pressure_kpa"),
                         ("pressure_kpa=1&pressure_kpa=31", "pressure_kpa[1]"),
                         ("pressure_kpa=1&pressure_kpa=2&p1_kpa=1", "pressure_kpa"),
                         ("", "p1_kpa")):
        r = srv.http.get(f"/api/shape?{query}")
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == field, (query, r.text)


def test_open_loop_pressures_reach_the_loop_in_channel_order(srv):
    assert srv.http.post("/api/pressure", json={"pressure_kpa": [7, 2]}).status_code == 200
    assert list(srv.lab.runner.open_loop_pa) == [7e3, 2e3]
    srv.http.post("/api/pressure", json={"pressure_kpa": [0, 0]})


# -- the four-muscle rig, at the lab (the service's one length check) ------------------------
@pytest.fixture(scope="module")
def lab4(tmp_path_factory):
    d = tmp_path_factory.mktemp("lab4")
    return Lab(Settings(db=d / "lab.db", token="t" * 20, viser=False, rig=TWO_SECTION))


def test_the_four_muscle_lab_takes_four_pressures_and_refuses_two(lab4):
    assert lab4.n_muscles == 4
    assert lab4.check_pressures_kpa("pressure_kpa", [0, 15, 15, 0]) == (0.0, 15e3, 15e3, 0.0)
    with pytest.raises(Unprocessable) as exc:
        lab4.check_pressures_kpa("target.from_pressure_kpa", [10, 0])
    assert exc.value.field == "target.from_pressure_kpa"
    assert "the rig has 4 muscles" in exc.value.field_message
    with pytest.raises(Unprocessable) as exc:
        lab4.check_pressures_kpa("pressure_kpa", [0, 0, 31, 0])
    assert exc.value.field == "pressure_kpa[2]"
    assert [m["name"] for m in lab4.muscles_public()] == [
        "base_plus", "base_minus", "tip_plus", "tip_minus"]
    assert [(m["span_start_m"], m["span_end_m"], m["side"]) for m in lab4.muscles_public()] \
        == [(0.0, 0.15, 1), (0.0, 0.15, -1), (0.15, 0.3, 1), (0.15, 0.3, -1)]


def test_targets_are_the_shape_the_arm_settles_at_not_the_slack_laws(lab4):
    """The S at 0/15/15/0 kPa: the controller's slack muscle law folds the joint between the
    sections (no force past eps_max), the arm (and core.experiments.plant_target) does not."""
    import numpy as np

    from core.experiments import plant_target
    from core.statics import StaticsSolver

    pa = (0.0, 15e3, 15e3, 0.0)
    target, _ = lab4.resolve_target(TargetSpec(from_pressure_kpa=[0, 15, 15, 0]))
    arm = plant_target(lab4.rig_params.replace(plant=PlantParams()), pa)
    np.testing.assert_allclose(target.theta_markers_rad, arm.theta_markers_rad, atol=1e-9)
    slack = StaticsSolver(lab4.rig_params, slack_muscles=True).solve(pa).theta_markers_rad
    assert np.max(np.abs(slack - target.theta_markers_rad)) > 0.3


def test_the_four_muscle_shape_query_needs_the_list_form(lab4):
    kpa, pa = shape_pressures_kpa(lab4, [0, 15, 15, 0], None, None)
    assert kpa == [0, 15, 15, 0] and pa == (0.0, 15e3, 15e3, 0.0)
    with pytest.raises(Unprocessable) as exc:
        shape_pressures_kpa(lab4, None, 10.0, 0.0)
    assert exc.value.field == "p1_kpa" and "the rig has 4 muscles" in exc.value.field_message
    # The model's S-shape at opposite-side pressures on the two sections: the base bends one
    # way, the tip the other.
    shape = lab4.shape(pa)
    theta = shape.theta_markers_rad
    assert theta[4] < -0.05 and theta[-1] > theta[4] + 0.05


def test_the_channel_limits_are_each_muscles_own(tmp_path):
    rig = load_rig(TWO_SECTION)
    low = rig.muscles[3].__class__(**{**rig.muscles[3].__dict__, "max_pressure_pa": 20e3})
    controller = rig.controller.__class__(**{**rig.controller.__dict__,
                                             "max_pressure_pa": 20e3})
    rig = rig.replace(muscles=(*rig.muscles[:3], low), controller=controller)
    lab = Lab(Settings(db=tmp_path / "lab.db", token="t" * 20, viser=False), rig)
    assert lab.channel_max_pressures_kpa == (30.0, 30.0, 30.0, 20.0)
    assert lab.max_pressure_kpa == 20.0
    assert lab.check_pressures_kpa("p", [25, 25, 25, 20])[0] == 25e3
    with pytest.raises(Unprocessable, match=r"p\[3\]: 21 kPa lies outside \[0, 20\] kPa"):
        lab.check_pressures_kpa("p", [0, 0, 0, 21])


def test_the_four_muscle_schema_asks_for_four_pressures_and_its_own_parameters(tmp_path):
    from app.server.api.main import create_app

    app = create_app(Settings(db=tmp_path / "lab.db", token="t" * 20, viser=False,
                              rig=TWO_SECTION))
    schema = app.openapi()
    params = schema["paths"]["/api/shape"]["get"]["parameters"]
    assert [(p["name"], p["required"]) for p in params] == [("pressure_kpa", True)]
    assert (params[0]["schema"]["minItems"], params[0]["schema"]["maxItems"]) == (4, 4)
    command = schema["components"]["schemas"]["PressureCommand"]["properties"]["pressure_kpa"]
    assert (command["minItems"], command["maxItems"]) == (4, 4)
    free = schema["components"]["schemas"]["CalibrationCreate"]["properties"]["free"]
    enum = next(a for a in free["anyOf"] if a.get("type") == "array")["items"]["enum"]
    assert "force_scale_4" in enum and "force_scale_5" not in enum and "dead_zone_4" in enum


def test_a_calibration_parameter_of_a_muscle_the_rig_lacks_is_refused(srv):
    r = srv.http.post("/api/calibrations", json={"free": ["ej", "force_scale_3"]})
    assert r.status_code == 422
    assert r.json()["errors"][0] == {"field": "free[1]", "type": "value_error",
                                     "message": "force_scale_3 names muscle 3; the rig has 2 "
                                                "muscles"}
    schema = srv.http.get("/openapi.json").json()["components"]["schemas"]
    params = srv.http.get("/openapi.json").json()["paths"]["/api/shape"]["get"]["parameters"]
    assert [(p["name"], p["required"]) for p in params] == [("p1_kpa", True),
                                                            ("p2_kpa", True)]
    free = schema["CalibrationCreate"]["properties"]["free"]
    assert next(a for a in free["anyOf"] if a.get("type") == "array")["items"]["enum"] == [
        "ej", "force_scale_1", "force_scale_2", "dead_zone_1", "dead_zone_2", "clamp_angle",
        "camera_roll"]


# -- the four-muscle rig, end to end: a trial recorded and exported with four pressures ------
@pytest.fixture(scope="module")
def srv4(tmp_path_factory):
    # In-process (lock-step): the last period's commands are asserted below, and on the
    # real-time twin under a loaded CI box the trial once converged mid-transit (commands
    # 0/13.7/2.0/0 kPa), which says nothing about the four-pressure records this checks.
    with LiveServer(tmp_path_factory.mktemp("four"), rig=TWO_SECTION, sim_speed=4.0,
                    twin=False) as s:
        # The S-shape: base bent one way, tip the other (opposite sides on the two sections).
        # Converges in 1.07 s of loop time (measured; the experiments' 0.97 s).
        r = s.http.post("/api/trials", json={"name": "S", "timeout_s": 4.0,
                                             "target": {"from_pressure_kpa": [0, 15, 15, 0]}})
        assert r.status_code == 201, r.text
        s.created = r.json()
        s.tid = s.created["id"]
        s.trial4 = s.wait_trial_end(s.tid, 60.0)
        yield s


def test_the_four_muscle_server_refuses_two_pressures(srv4):
    h = srv4.http.get("/api/health").json()
    assert h["n_muscles"] == 4 and [m["name"] for m in h["muscles"]] == [
        "base_plus", "base_minus", "tip_plus", "tip_minus"]
    for method, url, body, field in _wrong_length(2):
        body = body.replace("[[0, 0], [1, 1], [0, 2]]", "[[0, 0, 0, 0], [1, 1], [0, 2, 0, 0]]")
        r = raw_json(srv4.http, method, url, body)
        assert r.status_code == 422, (url, r.text)
        err = r.json()["errors"][0]
        assert err["field"] == field and "the rig has 4 muscles" in err["message"], (url, err)
    r = srv4.http.get("/api/shape", params={"p1_kpa": 1, "p2_kpa": 2})
    assert r.status_code == 422 and "give pressure_kpa 4 times" in r.json()["detail"]
    shape = srv4.http.get("/api/shape?" + "&".join(f"pressure_kpa={p}" for p in (0, 15, 15, 0)))
    assert shape.status_code == 200 and shape.json()["pressure_kpa"] == [0, 15, 15, 0]


def test_a_four_muscle_trial_is_recorded_with_four_pressures_per_sample(srv4):
    t = srv4.trial4
    assert t["status"] == "converged" and t["samples_count"] > 5, t
    # Reachable by construction (the arm's shape at those pressures): no "unreachable"
    # warning, though the controller's slack law puts its residual far above the threshold.
    assert srv4.created["warnings"] == [] and srv4.created["target_residual"] > 1
    assert srv4.created["reach"] == "reachable" and not t["reach"]["searched"]
    assert len(t["final_pressure_kpa"]) == 4
    assert t["target"]["pressure_kpa"] == [0, 15, 15, 0]
    samples = srv4.http.get(f"/api/trials/{t['id']}/samples").json()["samples"]
    assert all(len(s["command_kpa"]) == 4 and len(s["measured_kpa"]) == 4 for s in samples)
    assert samples[-1]["command_kpa"] == t["final_pressure_kpa"]
    # The QP works the S: both sections' pressures move, the opposite pair of each stays low.
    # On some runs the error rule holds while the tip section's pressure is still rising: 2.0
    # and 2.7 kPa were seen at the end on a loaded CI box (what makes those runs differ is
    # not isolated), 15 at rest; so "moved" is more than 1 kPa, not more than 3.
    last = samples[-1]["command_kpa"]
    assert last[1] > 3 and last[2] > 1 and last[0] < last[1] and last[3] < last[2], last
    from sqlmodel import Session, select

    from app.server.records.db import Sample

    with Session(srv4.lab.engine) as session:
        gains = session.exec(select(Sample.gain_json).where(Sample.trial_id == t["id"])).all()
    assert sum(g is not None for g in gains) > len(gains) // 2  # the QP's gain, recorded
    assert sum(s["gain"] is not None for s in samples) == sum(g is not None for g in gains)


def test_a_four_muscle_trial_exports_four_pressure_columns(srv4):
    import io
    import json

    import pandas as pd
    from mcap.reader import make_reader

    from app.client import LabClient
    from app.server.records.export_csv import read_csv_header
    from tests.helpers.server_harness import TOKEN

    tid = srv4.tid
    text = srv4.http.get(f"/api/trials/{tid}/samples", params={"format": "csv"}).text
    assert read_csv_header(text)["muscles"] == ["base_plus", "base_minus", "tip_plus",
                                                "tip_minus"]
    df = pd.read_csv(io.StringIO(text), comment="#")
    cols = [f"command{i}_kpa" for i in range(1, 5)] + [f"measured{i}_kpa" for i in range(1, 5)]
    assert list(df.columns[3:11]) == cols and "command5_kpa" not in df
    samples = srv4.http.get(f"/api/trials/{tid}/samples").json()["samples"]
    assert df[cols[:4]].values.tolist() == [s["command_kpa"] for s in samples]
    mcap = srv4.http.get(f"/api/trials/{tid}/export.mcap")
    signals = [json.loads(m.data) for _s, c, m in make_reader(io.BytesIO(mcap.content))
               .iter_messages() if c.topic == "/signals"]
    assert [s["command_kpa"] for s in signals] == [s["command_kpa"] for s in samples]
    assert all(len(s["measured_kpa"]) == 4 for s in signals)
    assert sum(s["gain"] is not None for s in signals) > len(signals) // 2
    at = srv4.http.get(f"/api/trials/{tid}/at", params={"t_s": 1e5}).json()
    assert at["command_kpa"] == samples[-1]["command_kpa"] and len(at["measured_kpa"]) == 4
    lab = LabClient(srv4.base, TOKEN)
    frame = lab.samples(tid)
    assert frame[cols].shape == (len(samples), 8) and "command5_kpa" not in frame
    assert lab.n_muscles == 4
    lab.set_pressure(1, 2, 3, 4)
    assert list(srv4.lab.runner.open_loop_pa) == [1e3, 2e3, 3e3, 4e3]
    state = srv4.http.get("/api/state").json()
    assert len(state["command_kpa"]) == 4
    lab.rest(0.0)


def test_a_four_muscle_calibration_takes_points_of_four_pressures(srv4):
    points = [[0, 0, 0, 0], [5, 0, 0, 0], [0, 0, 5, 5]]
    r = srv4.http.post("/api/calibrations", json={"pressures_kpa": points,
                                                   "free": ["ej", "force_scale_4"]})
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    assert r.json()["total"] == 3
    assert srv4.trial(cid)["target"]["pressure_kpa"] == points
    assert srv4.http.post(f"/api/trials/{cid}/stop").status_code == 200
    r = srv4.http.post("/api/calibrations", json={"free": ["force_scale_5"]})
    assert r.status_code == 422 and "the rig has 4 muscles" in r.json()["detail"]


def test_the_four_muscle_e_stop_vents_every_channel(srv4):
    from tests.helpers.server_harness import wait_for

    wait_for(lambda: srv4.http.get("/api/state").json()["state"] == "idle", 10.0, what="idle")
    assert srv4.http.post("/api/pressure", json={"pressure_kpa": [10, 10, 10, 10]}) \
        .status_code == 200
    wait_for(lambda: min(srv4.http.get("/api/state").json()["measured_kpa"] or [0]) > 5,
             10.0, what="four channels pressurised")
    assert srv4.anon.post("/api/estop").status_code == 200
    state = wait_for(lambda: (s := srv4.http.get("/api/state").json())["state"] == "estop"
                     and s, 5.0, what="estop")
    assert state["command_kpa"] == [0.0, 0.0, 0.0, 0.0]
    # Every regulator falls, not only the first two channels.
    wait_for(lambda: max(srv4.http.get("/api/state").json()["measured_kpa"]) < 2.0, 10.0,
             what="four channels vented")
    assert srv4.http.post("/api/resume").json()["state"] == "idle"
    assert list(srv4.lab.runner.open_loop_pa) == [0.0] * 4


def test_a_one_muscle_rig_takes_one_pressure(tmp_path):
    rig = load_rig()
    rig = rig.replace(muscles=rig.muscles[:1])
    lab = Lab(Settings(db=tmp_path / "lab.db", token="t" * 20, viser=False), rig)
    assert lab.check_pressures_kpa("pressure_kpa", [12]) == (12e3,)
    with pytest.raises(Unprocessable) as exc:
        lab.check_pressures_kpa("pressure_kpa", [12, 0])
    assert exc.value.field_message == ("needs 1 value (one per muscle: the rig has 1 muscle), "
                                       "got 2")
    assert lab.schema_limits()["free_parameters"] == (
        "ej", "force_scale_1", "dead_zone_1", "clamp_angle", "camera_roll")


def test_a_four_muscle_default_sweep_presses_each_sections_antagonists_together(srv4):
    from core.calibration import antagonist_pairs, default_sweep_pressures

    r = srv4.http.post("/api/calibrations", json={"free": ["ej"]})
    assert r.status_code == 201, r.text
    cid = r.json()["id"]
    try:
        points = srv4.trial(cid)["target"]["pressure_kpa"]
        assert all(len(p) == 4 for p in points)
        # The tip section's pair (muscles 3 and 4) together, not only the base's (1 and 2).
        assert any(p[2] > 0 and p[3] > 0 for p in points)
        assert any(p[0] > 0 and p[1] > 0 for p in points)
        rig = srv4.lab.rig_params
        expected = default_sweep_pressures(rig.max_pressures_pa, antagonist_pairs(rig))
        assert r.json()["total"] == len(expected)
    finally:
        assert srv4.http.post(f"/api/trials/{cid}/stop").status_code == 200


def test_an_s_given_as_marker_angles_is_not_called_unreachable(lab4):
    """The S made at 0/15/15/0 kPa, given as its marker angles: the QP's residual is far above
    the threshold (the slack law), the nearest static shape is at those pressures, so no
    warning; a target no section layout can bend into is still found out of reach."""
    import numpy as np

    from app.server.services.service import UNREACHABLE_RESIDUAL, target_reach

    s_shape, _ = lab4.resolve_target(TargetSpec(from_pressure_kpa=[0, 15, 15, 0]))
    by_markers, _ = lab4.resolve_target(TargetSpec(
        theta_markers_rad=[float(v) for v in s_shape.theta_markers_rad]))
    config = lab4.rig_params.controller
    reach = target_reach(lab4, by_markers, config, "markers")
    assert reach["target_residual"] > UNREACHABLE_RESIDUAL
    assert reach["nearest"].error_rad < config.stop_error
    np.testing.assert_allclose(np.array(reach["nearest"].pressures_pa) / 1e3, [0, 15, 15, 0],
                               atol=0.5)
    # From pressures: reachable by construction, not searched.
    assert "nearest" not in target_reach(lab4, s_shape, config, "pressure")
    # Three sign changes along the arm: two sections cannot bend that way.
    m = np.asarray(lab4.rig_params.grid.marker_s_m)
    wiggle, _ = lab4.resolve_target(TargetSpec(
        theta_markers_rad=[float(v) for v in 1.2 * np.sin(3 * np.pi * m / m[-1])]))
    far = target_reach(lab4, wiggle, config, "markers")
    assert far["nearest"].error_rad > config.stop_error


def test_a_failed_reach_search_still_starts_the_trial_with_a_warning(srv, monkeypatch):
    """The search is advice: if it raises, the trial starts all the same and the warning says
    the target may be unreachable (from the residual alone)."""
    import app.server.services.service as service

    def broken(*_args, **_kw):
        raise RuntimeError("statics blew up")

    monkeypatch.setattr(service, "nearest_static_shape", broken)
    r = srv.http.post("/api/trials", json={
        "name": "search fails", "timeout_s": 0.5,
        "target": {"theta_markers_rad": [0.5, 1, 1.2, 1, 0.5, 0, -0.5, -1, -1.2, -1]}})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["target_residual"] > 1 and body["reach"] == "searching"
    reach = srv.wait_reach(body["id"])
    assert reach.get("nearest_reachable") is None
    assert len(reach["warnings"]) == 1 and "may be unreachable" in reach["warnings"][0]
    srv.wait_trial_end(body["id"], 30.0)
