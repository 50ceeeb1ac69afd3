"""Tracking trials through the product (issue 26): POST /api/trials with a trajectory target on
the default path (the twin process, SerialBoard on its pty, shared memory). The record holds
the moving target per sample (samples, CSV, playback, MCAP, the client's DataFrame) and the
tracking summary; bad trajectories are 422s naming the field that change nothing; an e-stop or
a fault mid-trajectory vents and ends it like any trial; the four-muscle rig's S <-> C
transitions run as a posture sequence."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from app.client import LabClient
from app.server.records.export_csv import read_csv_header
from tests.helpers.server_harness import TOKEN, LiveServer, wait_for

PERIODIC = {"kind": "periodic", "between": [{"from_pressure_kpa": [10, 0]},
                                            {"from_pressure_kpa": [0, 10]}],
            "frequency_hz": 0.5, "duration_s": 4.0}


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("tracking")) as s:
        yield s


@pytest.fixture(scope="module")
def tracked(srv):
    """One periodic tracking trial (0.5 Hz, two cycles), run to its end."""
    r = srv.http.post("/api/trials", json={"name": "swing", "target": {"trajectory": PERIODIC},
                                           "tags": ["tracking"]})
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    trial = srv.wait_trial_end(tid, 60.0)
    return tid, trial


def _ready(srv) -> None:
    """Back to idle (a test before may have latched the rig)."""
    state = srv.state()["state"]
    if state in ("fault", "estop"):
        assert srv.http.post("/api/resume", json={"clear": state}).status_code == 200
    wait_for(lambda: srv.state()["state"] == "idle", 10.0, what="idle")


def test_a_tracking_trial_ends_completed_by_its_duration_with_its_summary(srv, tracked):
    tid, trial = tracked
    assert trial["status"] == "completed", trial
    assert trial["reason"] is None
    assert trial["timeout_s"] == pytest.approx(4.0)
    assert trial["target"]["source"] == "trajectory" and trial["target"]["kind"] == "periodic"
    assert [s["pressure_kpa"] for s in trial["target"]["between"]] == [[10, 0], [0, 10]]
    assert trial["trajectory"]["kind"] == "periodic"
    assert trial["trajectory"]["frequency_hz"] == 0.5
    tracking = trial["tracking"]
    for key in ("rms_error_after_first_cycle", "worst_error", "lag_s"):
        assert tracking[key] is not None and np.isfinite(tracking[key]), tracking
    assert 0 <= tracking["rms_error_after_first_cycle"] <= tracking["worst_error"]
    # It is found as a tracking trial, not as a calibration, and completed means it ran out.
    assert [t["id"] for t in srv.http.get("/api/trials?kind=tracking").json()] == [tid]
    assert tid in [t["id"] for t in srv.http.get("/api/trials?kind=trial").json()]
    assert tid not in [t["id"] for t in srv.http.get("/api/trials?kind=calibration").json()]
    assert tid in [t["id"] for t in srv.http.get("/api/trials?status=completed").json()]
    groups = srv.http.get("/api/trials/groups?by=target&kind=tracking").json()
    assert groups[0]["key"].startswith("periodic") and groups[0]["trial_ids"] == [tid]
    assert any(e["event"] == "trial_completed" and e["trial_id"] == tid for e in srv.events())


def test_the_record_holds_the_moving_target_per_sample(srv, tracked):
    tid, _trial = tracked
    samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
    assert len(samples) > 30
    targets = np.array([s["target_theta_markers_rad"] for s in samples], dtype=float)
    # The tip's target swings between the 10 kPa shape and its mirror (about +-2.5 rad).
    tip = targets[:, -1]
    assert tip.max() - tip.min() > 3.0, tip
    assert tip[0] > 1.0  # it starts at the first shape (muscle 1 at 10 kPa bends toward +theta)
    # Each sample's error is measured against that sample's target, not a fixed one.
    s = next(s for s in samples[len(samples) // 2:] if s["theta_markers_rad"] is not None
             and s["error_norm"] is not None)
    d = np.array(s["theta_markers_rad"]) - np.array(s["target_theta_markers_rad"])
    d = (d + np.pi) % (2 * np.pi) - np.pi
    assert s["error_norm"] == pytest.approx(float(np.linalg.norm(d)), abs=1e-3)

    # CSV: the target columns move with the samples.
    text = srv.http.get(f"/api/trials/{tid}/samples?format=csv").text
    import pandas as pd

    df = pd.read_csv(io.StringIO(text), comment="#")
    assert np.allclose(df["target_theta10_rad"].to_numpy(), tip, atol=1e-5)
    head = read_csv_header(text)
    assert head["target"]["source"] == "trajectory" and head["trajectory"]["kind"] == "periodic"
    assert head["tracking"] == srv.trial(tid)["tracking"]

    # Playback: the instant's target is the sample's.
    early = srv.http.get(f"/api/trials/{tid}/at", params={"t_s": 0.1}).json()
    late = srv.http.get(f"/api/trials/{tid}/at", params={"t_s": 1.0}).json()
    assert early["target_markers_rad"][-1] == pytest.approx(
        samples[early["k"] - 1]["target_theta_markers_rad"][-1])
    assert abs(early["target_markers_rad"][-1] - late["target_markers_rad"][-1]) > 1.0

    # The client's DataFrame: one target per row, and the summary as columns.
    lab = LabClient(srv.base, TOKEN)
    frame = lab.samples([tid])
    assert np.allclose(frame["target_theta10_rad"].to_numpy(), tip)
    assert frame["tracking.worst_error"].iloc[0] == pytest.approx(
        srv.trial(tid)["tracking"]["worst_error"])


def test_mcap_carries_the_moving_target(srv, tracked):
    from mcap.reader import make_reader

    tid, _trial = tracked
    data = srv.http.get(f"/api/trials/{tid}/export.mcap").content
    tips = []
    for _schema, _channel, message in make_reader(io.BytesIO(data)).iter_messages(
            topics=["/signals"]):
        tips.append(json.loads(message.data)["target_theta_rad"][-1])
    assert len(tips) > 30 and max(tips) - min(tips) > 3.0


def test_lab_client_track_runs_a_sequence(srv):
    _ready(srv)
    lab = LabClient(srv.base, TOKEN)
    # The PD form (the target's rate as omega*), this trial's own controller settings.
    trial = lab.track("walk", sequence=[[10, 0], [0, 10]], hold_s=0.5, transition_s=1.0,
                      controller={"mode": "pd", "gain_lower_bound": 1e4})
    assert trial["status"] == "completed", trial
    assert trial["controller"]["mode"] == "pd"
    assert trial["target"]["kind"] == "sequence"
    assert trial["timeout_s"] == pytest.approx(2.0)  # hold + transition + hold: one pass
    samples = srv.http.get(f"/api/trials/{trial['id']}/samples").json()["samples"]
    tip = [s["target_theta_markers_rad"][-1] for s in samples]
    assert tip[0] > 1.0 and tip[-1] < -1.0  # from the first posture to the second


def test_a_queued_tracking_trial_runs_and_counts_as_done(srv, tracked):
    """The queue judges a record by its status: completed (a tracking trial that ran its
    duration) is done, as converged is; the campaign tag is on the trial."""
    _ready(srv)
    item = {"kind": "trial", "trial": {"name": "queued walk", "target": {"trajectory": {
        "kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                        {"from_pressure_kpa": [0, 10]}],
        "hold_s": 0.3, "transition_s": 1.0}}}}
    r = srv.http.post("/api/queue/items", json={"items": [item], "campaign": "walks"})
    assert r.status_code == 201, r.text
    assert srv.http.post("/api/queue/start").status_code == 200
    q = wait_for(lambda: (q := srv.http.get("/api/queue").json())["state"] == "idle"
                 and q["items"][0]["status"] != "queued" and q, 90.0, 0.1, "the queue to run")
    it = q["items"][0]
    assert (it["status"], it["outcome"]) == ("done", "completed"), it
    trial = srv.trial(it["trial_id"])
    assert trial["status"] == "completed" and "campaign:walks" in trial["tags"]
    assert trial["tracking"] is not None
    srv.http.delete("/api/queue/items?which=all")


def test_the_summary_is_made_off_the_loop_thread(srv, tracked, monkeypatch):
    """A long trial's summary takes seconds (its lag search: 0.9 s for 5 min at 0.02 Hz, 6.6 s
    for 30 min on the dev box): the loop must not stop for it. The records' writer makes it,
    before the end is written and announced (so the record has it on the end's event)."""
    import threading

    from core.procedure import TrackingProcedure

    _ready(srv)
    made_on: list[str] = []
    original = TrackingProcedure.summary

    def summary(self):
        made_on.append(threading.current_thread().name)
        return original(self)

    monkeypatch.setattr(TrackingProcedure, "summary", summary)
    tid = srv.start_trial(name="short", target={"trajectory": {
        "kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                        {"from_pressure_kpa": [0, 10]}],
        "hold_s": 0.2, "transition_s": 0.5}})
    trial = srv.wait_trial_end(tid, 30.0)
    assert trial["status"] == "completed" and trial["tracking"] is not None
    assert made_on == ["softarm-recorder"], made_on


def _bad(body_target: dict) -> dict:
    return {"name": "bad", "target": {"trajectory": body_target}}


BAD = [
    ({**PERIODIC, "between": [{"from_pressure_kpa": [10, 0]}]}, "target.trajectory.between"),
    ({**PERIODIC, "frequency_hz": 0}, "target.trajectory.frequency_hz"),
    ({**PERIODIC, "frequency_hz": -0.1}, "target.trajectory.frequency_hz"),
    ({**PERIODIC, "duration_s": 0}, "target.trajectory.duration_s"),
    ({**PERIODIC, "duration_s": 0.01}, "target.trajectory.duration_s"),  # under one period
    ({**PERIODIC, "between": [{"from_pressure_kpa": [10, 0]}, {"from_pressure_kpa": [0, 10, 0]}]},
     "target.trajectory.between[1].from_pressure_kpa"),
    ({**PERIODIC, "between": [{"from_pressure_kpa": [40, 0]}, {"from_pressure_kpa": [0, 10]}]},
     "target.trajectory.between[0].from_pressure_kpa[0]"),
    # pi f |P_b - P_a| = pi * 2 Hz * 30 kPa = 188 kPa/s, above the regulators' 100 kPa/s.
    ({**PERIODIC, "between": [{"from_pressure_kpa": [30, 0]}, {"from_pressure_kpa": [0, 30]}],
      "frequency_hz": 2.0}, "target.trajectory.frequency_hz"),
    ({**PERIODIC, "between": [{"from_pressure_kpa": [10, 0]}, {"from_pressure_kpa": [10, 0]}]},
     "target.trajectory.between"),
    ({**PERIODIC, "between": [{"theta_markers_rad": [0.1] * 10}, {"from_pressure_kpa": [0, 10]}]},
     "target.trajectory.between[0]"),
    ({**PERIODIC, "between": [{"capture": True}, {"from_pressure_kpa": [0, 10]}]},
     "target.trajectory.between[0]"),
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]}], "hold_s": 1,
      "transition_s": 1}, "target.trajectory.targets"),
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [30, 0]},
                                      {"from_pressure_kpa": [0, 30]}],
      "hold_s": 1, "transition_s": 0.1}, "target.trajectory.transition_s"),
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                      {"from_pressure_kpa": [0, 10]}],
      "hold_s": [1, 1], "transition_s": 1}, "target.trajectory.hold_s"),
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                      {"from_pressure_kpa": [0, 10]},
                                      {"from_pressure_kpa": [10, 0]}],
      "hold_s": 1, "transition_s": 1}, "target.trajectory.targets"),  # twice: and_back
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                      {"from_pressure_kpa": [0, 10]}],
      "transition_s": 1}, "target.trajectory"),  # hold_s required
    ({**PERIODIC, "frequency_hz": None}, "target.trajectory.frequency_hz"),  # not nullable
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                      {"from_pressure_kpa": [0, 10]}],
      "hold_s": 0, "transition_s": 1}, "target.trajectory.hold_s"),
    ({"kind": "sequence", "targets": [{"from_pressure_kpa": [10, 0]},
                                      {"named": "no such target"}],
      "hold_s": 1, "transition_s": 1}, "target.trajectory.targets[1].named"),
    ({**PERIODIC, "targets": [{"from_pressure_kpa": [10, 0]}]}, "target.trajectory"),
]


def test_a_bad_trajectory_is_a_422_naming_the_field_and_changes_nothing(srv, tracked):
    _ready(srv)
    before = (srv.http.get("/api/trials").json(), srv.http.get("/api/target").json(),
              list(srv.lab.runner.open_loop_pa))
    for target, field in BAD:
        r = srv.http.post("/api/trials", json=_bad(target))
        if field.endswith(".named"):  # an unknown name is a 404, as for any target
            assert r.status_code == 404, r.text
            assert field in r.json()["detail"]
            continue
        assert r.status_code == 422, (field, r.text)
        fields = [e["field"] for e in r.json()["errors"]]
        assert any(f == field or f.startswith(field + ".") or f.startswith(field + "[")
                   for f in fields), (field, r.json())
        if field.endswith("transition_s"):  # the one time, and the step it cannot make
            assert "the step from shape 0 to shape 1" in r.json()["detail"], r.json()
    # A tracking trial ends at its duration: a timeout is refused, not ignored.
    r = srv.http.post("/api/trials", json={**_bad(PERIODIC), "timeout_s": 10})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "timeout_s"
    # A moving target is a trial's: not the live target, not a saved one.
    r = srv.http.put("/api/target", json={"trajectory": PERIODIC})
    assert r.status_code == 422
    r = srv.http.post("/api/targets", json={"name": "moving", "trajectory": PERIODIC})
    assert r.status_code == 422
    # The queue checks a tracking item as its start would, naming the item's field.
    r = srv.http.post("/api/queue/items", json={"items": [
        {"kind": "trial", "trial": _bad({**PERIODIC, "frequency_hz": 2.0,
                                         "between": [{"from_pressure_kpa": [30, 0]},
                                                     {"from_pressure_kpa": [0, 30]}]})}]})
    assert r.status_code == 422
    assert r.json()["errors"][0]["field"] == "items[0].trial.target.trajectory.frequency_hz"
    after = (srv.http.get("/api/trials").json(), srv.http.get("/api/target").json(),
             list(srv.lab.runner.open_loop_pa))
    assert after == before
    assert srv.state()["state"] == "idle"
    assert srv.http.get("/api/queue").json()["items"] == []


def test_an_estop_mid_trajectory_vents_and_ends_it(srv, tracked):
    _ready(srv)
    long = {**PERIODIC, "duration_s": 60.0}
    tid = srv.start_trial(name="estop", target={"trajectory": long})
    srv.wait_samples(tid, 15)
    snap = srv.state()
    assert snap["trial"]["kind"] == "tracking"  # the socket says this target moves
    assert srv.http.post("/api/estop").status_code == 200
    trial = srv.wait_trial_end(tid, 10.0)
    assert trial["status"] == "aborted" and trial["reason"] == "e-stop"
    assert srv.state()["state"] == "estop"
    assert trial["tracking"] is not None  # what it followed so far is summarised
    # Vented: the board's reading falls to zero (it is read in every state).
    wait_for(lambda: max(srv.state()["measured_kpa"] or [1.0]) < 0.5, 10.0,
             what="the vented pressure")
    assert srv.http.post("/api/resume", json={"clear": "estop"}).status_code == 200


def test_a_fault_mid_trajectory_vents_and_ends_it(srv, tracked):
    _ready(srv)
    long = {**PERIODIC, "duration_s": 60.0}
    tid = srv.start_trial(name="fault", target={"trajectory": long})
    srv.wait_samples(tid, 15)

    # A fault as the loop enters it (vent, abort, latch), in either loop mode.
    srv.lab.runner.report_fault("injected fault")
    trial = srv.wait_trial_end(tid, 10.0)
    assert trial["status"] == "aborted" and "injected fault" in trial["reason"]
    assert srv.state()["state"] == "fault"
    wait_for(lambda: max(srv.state()["measured_kpa"] or [1.0]) < 0.5, 10.0,
             what="the vented pressure")
    assert srv.http.post("/api/resume", json={"clear": "fault"}).status_code == 200


def test_the_four_muscle_arm_walks_s_to_c_and_back(tmp_path):
    s_shape, c_shape = [0, 15, 15, 0], [15, 0, 15, 0]
    with LiveServer(tmp_path, rig="rigs/sim_2section.toml") as srv4:
        body = {"name": "S-C-S", "target": {"trajectory": {
            "kind": "sequence", "targets": [{"from_pressure_kpa": s_shape},
                                            {"from_pressure_kpa": c_shape}],
            "and_back": True, "hold_s": 0.5, "transition_s": 1.0}}}
        r = srv4.http.post("/api/trials", json=body)
        assert r.status_code == 201, r.text
        trial = srv4.wait_trial_end(r.json()["id"], 60.0)
        assert trial["status"] == "completed", trial
        assert trial["timeout_s"] == pytest.approx(3.5)
        shapes = {tuple(p): srv4.http.get("/api/shape?" + "&".join(
            f"pressure_kpa={v}" for v in p)).json()["theta_markers_rad"]
                  for p in (s_shape, c_shape)}
        samples = srv4.http.get(f"/api/trials/{trial['id']}/samples").json()["samples"]
        targets = np.array([s["target_theta_markers_rad"] for s in samples])
        t = np.array([s["t_s"] for s in samples])
        s_ref, c_ref = np.array(shapes[tuple(s_shape)]), np.array(shapes[tuple(c_shape)])
        # Held at S, then C in the middle, then S again.
        assert np.abs(targets[t < 0.4] - s_ref).max() < 1e-3
        mid = (t > 1.55) & (t < 1.95)
        assert mid.any() and np.abs(targets[mid] - c_ref).max() < 1e-3
        assert np.abs(targets[t > 3.05] - s_ref).max() < 1e-3
        assert np.abs(s_ref - c_ref).max() > 0.5  # the two shapes do differ
        assert len(trial["trajectory"]["waypoints_pa"]) == 3


def test_a_learning_controller_tracks_and_keeps_what_it_learned(srv):
    """The ilc (issue 37) on a periodic trajectory through the product: its per-period
    record (cycle, per-cycle RMS so far) in the samples, the per-cycle RMS and what it
    learned in the trial's tracking summary, and that correction seeding a next trial."""
    _ready(srv)
    body = {"name": "learn", "target": {"trajectory": {**PERIODIC, "duration_s": 8.0}},
            "controller": {"name": "ilc", "params": {"warmup_s": 0.0}}}
    r = srv.http.post("/api/trials", json=body)
    assert r.status_code == 201, r.text
    # Live: the snapshots carry its record (the dashboard's per-cycle RMS).
    live = wait_for(lambda: ((srv.lab.hub.latest or {}).get("trial") or {}).get("controller"),
                    30.0, what="the controller's record in a snapshot")
    assert {"cycle", "cycle_rms"} <= set(live), live
    trial = srv.wait_trial_end(r.json()["id"], 60.0)
    assert trial["status"] == "completed", trial
    assert trial["controller"]["name"] == "ilc"
    tracking = trial["tracking"]
    assert len(tracking["cycle_rms"]) >= 3, tracking
    end = tracking["controller_end"]
    assert end["fallback"] is None and end["learned"]["cycle_s"] == pytest.approx(2.0), end
    samples = srv.http.get(f"/api/trials/{trial['id']}/samples").json()["samples"]
    # A period without a new frame asked the controller nothing: its record is null.
    cycles = [s["controller"]["cycle"] for s in samples if s["controller"] is not None]
    assert cycles, samples[:3]
    assert cycles == sorted(cycles) and cycles[-1] >= 2, cycles[-5:]
    # What it learned seeds the next trial of the same trajectory (the operator's choice).
    seeded = {**body, "controller": {"name": "ilc", "params": {
        "learned": json.dumps(end["learned"])}}}
    r = srv.http.post("/api/trials", json=seeded)
    assert r.status_code == 201, r.text
    again = srv.wait_trial_end(r.json()["id"], 60.0)
    assert again["status"] == "completed", again
    assert again["tracking"]["controller_end"]["seed"], again["tracking"]
