"""A 3D rig through the server (issue 38): rigs/sim_ring3.toml (three muscles at 120 deg
around the backbone) on the default path users run, the twin in its own process (the 3D chain,
core/plant3d.py) seen by its two rendered cameras side by side, the loop process estimating
from both (core/vision/estimator3d.py) and the paper's 3D controller (paper3d) commanding."""

from __future__ import annotations

import json

import numpy as np
import pytest

from core.devices.base import Frame
from core.rod3d import so3_exp
from tests.helpers.server_harness import LiveServer, wait_for

RING3 = "rigs/sim_ring3.toml"
# A bend toward muscle 1 (90 deg) at 1.5 kPa: both cameras see every marker of it.
BEND = {"bends": [{"direction_deg": 90.0, "magnitude_kpa": 1.5}]}


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("three_d"), rig=RING3) as s:
        yield s


def test_a_3d_trial_converges_through_both_cameras_and_is_recorded_in_3d(srv):
    health = srv.http.get("/api/health").json()
    assert health["status"] != "down" and health["n_muscles"] == 3, health
    idle = wait_for(lambda: (s := srv.state())["markers_found"] == 10 and s, 30.0,
                    what="both views' markers")
    assert len(idle["points3d_m"]) == 31 and len(idle["markers3d_m"]) == 10
    tid = srv.start_trial(target=BEND, timeout_s=30)
    live = wait_for(lambda: (s := srv.state()).get("error_axes_rad") is not None and s, 30.0,
                    what="a snapshot with the error per bending plane")
    assert len(live["error_axes_rad"]) == 3 and len(live["target_points3d_m"]) == 31
    end = srv.wait_trial_end(tid, 90.0)
    assert end["status"] == "converged", end
    assert end["final_error"] < 0.15
    assert json.loads(json.dumps(end["controller"])).get("name") == "paper3d", end["controller"]
    target = end["target"]
    assert target["source"] == "direction" and target["dimension"] == 3
    assert target["pressure_kpa"] == pytest.approx([1.5, 0.0, 0.0])
    # The tip the target was made for, and the arm's last triangulated tip near it.
    tip = np.array(target["tip_m"])
    assert tip[1] > 0.05  # muscle 1 sits at +y: the rod bends toward it
    samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
    last = [s for s in samples if s.get("points_markers_m")][-1]
    assert np.linalg.norm(np.array(last["points_markers_m"][-1]) - tip) < 0.02
    frames = so3_exp(np.array(last["rotvec_markers_rad"]))
    # The last marker's tangent (its frame's third column) points where the target's does.
    want = so3_exp(np.array(target["rotvec_markers_rad"]))[-1][:, 2]
    assert float(frames[-1][:, 2] @ want) > np.cos(np.radians(10.0))
    # Played back, an instant carries the rod and the target's in 3D (the viser view's).
    at = srv.http.get(f"/api/trials/{tid}/at", params={"t_s": end["time_to_converge_s"]}).json()
    assert len(at["points3d_m"]) == 11 and at["points3d_m"][0] == [0.0, 0.0, 0.0]
    # (Its centreline is of the target's observable grid frames, geodesic between markers 30 mm
    # apart: 0.7 mm from the statics' tip here.)
    assert np.linalg.norm(np.array(at["target_points3d_m"][-1]) - tip) < 2e-3


@pytest.mark.parametrize("body, status, field, words", [
    ({"bends": [{"direction_deg": 90, "magnitude_kpa": 1}, {"direction_deg": 0,
                                                          "magnitude_kpa": 1}]},
     422, "target.bends", "one bend per section"),
    # 120 deg lies between muscle 1 (90) and muscle 2 (210): 1.15 and 0.58 of the magnitude.
    ({"bends": [{"direction_deg": 120, "magnitude_kpa": 28}]}, 422, "target.bends[0]",
     "at most 26"),
    ({"theta_markers_rad": [0.1] * 10}, 422, "target.theta_markers_rad", "which way"),
    ({"from_pressure_kpa": [1, 2]}, 422, "target.from_pressure_kpa", "3 values"),
])
def test_a_3d_target_it_cannot_make_is_refused_naming_the_field(srv, body, status, field,
                                                                words):
    r = srv.http.post("/api/trials", json={"name": "bad", "target": body})
    if r.status_code == 201:  # not refused: stop it before the next test, then fail
        srv.http.post(f"/api/trials/{r.json()['id']}/stop")
    assert r.status_code == status, r.text
    text = json.dumps(r.json())
    assert field in text and words in text, text


def test_health_controllers_target_and_shape_say_the_rig_is_3d(srv):
    health = srv.http.get("/api/health").json()
    assert health["dimension"] == 3
    assert [m["angle_deg"] for m in health["muscles"]] == pytest.approx([90.0, -150.0, -30.0])
    dims = {c["name"]: c["dimensions"] for c in srv.http.get("/api/controllers").json()}
    assert dims["paper3d"] == [2, 3] and dims["paper3d_pd"] == [2, 3] and dims["ilc"] == [2]
    r = srv.http.put("/api/target", json={"bends": [{"direction_deg": 210,
                                                    "magnitude_kpa": 1.2}]})
    assert r.status_code == 200, r.text
    live = srv.http.get("/api/target").json()
    assert live["bends"] == [{"direction_deg": 210.0, "magnitude_kpa": 1.2}]
    assert live["dimension"] == 3 and len(live["rotvec_markers_rad"]) == 10
    shape = srv.http.get("/api/shape", params=[("pressure_kpa", 0), ("pressure_kpa", 1.2),
                                               ("pressure_kpa", 0)]).json()
    assert len(shape["points3d_m"]) == 31
    # The rod bends toward muscle 2 (210 deg): the tip's azimuth.
    tip = shape["points3d_m"][-1]
    assert abs(np.degrees(np.arctan2(tip[1], tip[0])) % 360 - 210.0) < 2.0
    assert shape["tip_m"] == pytest.approx(tip, abs=2e-5)


def test_a_saved_3d_target_is_made_again_from_its_pressures(srv):
    r = srv.http.post("/api/targets", json={"name": "toward muscle 3", "bends": [
        {"direction_deg": 330, "magnitude_kpa": 1.0}]})
    assert r.status_code in (200, 201), r.text
    r = srv.http.put("/api/target", json={"named": "toward muscle 3"})
    assert r.status_code == 200, r.text
    live = r.json()
    assert live["source"] == "named" and live["pressure_kpa"] == pytest.approx([0, 0, 1.0])
    assert live["dimension"] == 3 and live["tip_m"][0] > 0.03  # muscle 3: -30 deg, +x side
    r = srv.http.put("/api/target", json={"named": "nowhere"})
    assert r.status_code == 404 and "target.named" in r.text


def test_planar_only_work_on_a_3d_rig_is_refused_by_name(srv):
    r = srv.http.post("/api/trials", json={"name": "x", "target": BEND,
                                           "controller": {"name": "ilc"}})
    assert r.status_code == 409 and "planar rigs only" in r.text and "paper3d" in r.text
    r = srv.http.post("/api/calibrations",
                      json={"pressures_kpa": [[0, 0, 0], [2, 0, 0], [0, 2, 0]]})
    assert r.status_code == 409 and "calibrat" in r.text, r.text
    before = srv.http.get("/api/trials").json()
    r = srv.http.post("/api/trials", json={"name": "t", "target": {"trajectory": {
        "between": [{"from_pressure_kpa": [0, 0, 0]}, {"from_pressure_kpa": [1, 0, 0]}],
        "frequency_hz": 0.1, "duration_s": 5}}})
    assert r.status_code in (409, 422), r.text
    assert srv.http.get("/api/trials").json() == before  # no record was made


def test_a_view_that_loses_its_markers_vents_and_aborts_naming_the_camera(tmp_path):
    # In-process sim (twin off): the fault is injected into its stereo camera's frames.
    with LiveServer(tmp_path, rig=RING3, twin=False, sim_speed=2.0) as srv:
        lab = srv.lab
        tid = srv.start_trial(target=BEND, timeout_s=120)
        srv.wait_samples(tid, 5)
        cam = lab.rig.camera
        real = cam.grab
        w = lab.rig_params.camera.width_px

        def camera_2_blind(timeout_s=0.0):
            f = real(timeout_s)
            if f is None:
                return None
            img = f.image.copy()
            img[:, w:] = 255  # camera 2's view: white, no markers
            return Frame(img, f.timestamp_s, f.index)

        cam.grab = camera_2_blind
        t = srv.wait_trial_end(tid)
        assert t["status"] == "aborted" and "camera 2" in t["reason"], t["reason"]
        board = lab.rig.board
        assert not board.status().armed, "board not vented"
        assert list(board.commanded_pa) == [0.0, 0.0, 0.0]
        snap = wait_for(lambda: (s := srv.state())["state"] == "fault" and s)
        assert "camera 2" in snap["fault"]["reason"]
