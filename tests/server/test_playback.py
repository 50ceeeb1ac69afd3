"""Playback of a recorded trial over the API: its frames (raw and with detections redrawn), the
trial at an instant, and the viser scene switched to that instant and back to live."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.helpers.server_harness import LiveServer, wait_for


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    # In-process (lock-step): every period has its frame and estimate, so the instants
    # asserted below exist (on the real-time twin a period may pass without a frame).
    with LiveServer(tmp_path_factory.mktemp("playback"), state_source="vision", sim_speed=2.0,
                    twin=False,
                    viser=True, viser_port=0, viser_rate_hz=20) as s:
        s.tid = s.start_trial(target={"from_pressure_kpa": [8, 0]}, timeout_s=1.5)
        s.wait_trial_end(s.tid)
        s.lab.frames.flush()
        yield s


def _jpeg(resp):
    assert resp.status_code == 200 and resp.headers["content-type"] == "image/jpeg"
    return cv2.imdecode(np.frombuffer(resp.content, np.uint8), cv2.IMREAD_COLOR)


def test_frames_raw_and_with_overlay(srv):
    listed = srv.http.get(f"/api/trials/{srv.tid}/frames").json()
    frames = listed["frames"]
    assert len(frames) > 10 and [f["n"] for f in frames] == list(range(len(frames)))
    assert listed["duration_s"] == pytest.approx(frames[-1]["t_s"], abs=0.1)
    raw = _jpeg(srv.http.get(f"/api/trials/{srv.tid}/frames/3.jpg", params={"overlay": False}))
    drawn = _jpeg(srv.http.get(f"/api/trials/{srv.tid}/frames/3.jpg"))
    assert raw.shape == drawn.shape == (720, 1280, 3)
    # The red circles and the status text: many pixels differ, most do not.
    diff = np.any(np.abs(raw.astype(int) - drawn.astype(int)) > 40, axis=2).mean()
    assert 0.001 < diff < 0.2
    assert srv.http.get(f"/api/trials/{srv.tid}/frames/{len(frames)}.jpg").status_code == 404
    assert srv.http.get("/api/trials/999/frames").status_code == 404


def test_instant_moves_with_time(srv):
    a = srv.http.get(f"/api/trials/{srv.tid}/at", params={"t_s": 0.1}).json()
    b = srv.http.get(f"/api/trials/{srv.tid}/at", params={"t_s": 1.0}).json()
    end = srv.http.get(f"/api/trials/{srv.tid}/at", params={"t_s": 1e5}).json()
    assert a["k"] < b["k"] < end["k"] == srv.trial(srv.tid)["samples_count"]
    assert a["frame"] < b["frame"] and a["sample_t_s"] <= 0.1 + 1e-9
    assert a["points_m"] != b["points_m"] and len(a["points_m"]) > 2
    assert a["target_markers_rad"] == srv.trial(srv.tid)["target"]["theta_markers_rad"]
    assert srv.http.get(f"/api/trials/{srv.tid}/at", params={"t_s": -1}).status_code == 422


def test_viser_shows_the_instant_then_live(srv):
    shown = srv.http.put("/api/viz/playback", json={"trial_id": srv.tid, "t_s": 0.5}).json()
    assert shown["mode"] == "playback" and shown["t_s"] == 0.5
    assert srv.http.get("/api/viz/playback").json()["k"] == shown["k"]
    view = srv.lab.viz
    wait_for(lambda: view._playback is not None and view.playback_drawn == view._playback[0],
             5.0)
    srv.http.put("/api/viz/playback", json={"trial_id": srv.tid, "t_s": 1.2})
    wait_for(lambda: view.playback_drawn == view._playback[0], 5.0,
             what="viser to draw the new instant")
    seg = np.asarray(view.backbone.points)
    expected = srv.http.get(f"/api/trials/{srv.tid}/at", params={"t_s": 1.2}).json()["points_m"]
    tip = expected[-1]
    assert seg[-1, 1, 0] == pytest.approx(tip[0], abs=1e-4)  # world x = rod y
    assert srv.http.put("/api/viz/playback", json={"trial_id": 999, "t_s": 0}).status_code == 404
    assert srv.http.put("/api/viz/playback", json={"trial_id": srv.tid, "t_s": 0,
                                                   "x": 1}).status_code == 422
    assert srv.http.delete("/api/viz/playback").json()["mode"] == "live"
    assert srv.http.get("/api/viz/playback").json()["mode"] == "live"
    assert view._playback is None
