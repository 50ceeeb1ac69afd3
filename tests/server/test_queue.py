"""The experiment queue (app/server/services/queue.py, /api/queue; issue 25) on the default path
(the
twin process): order through edits, validation as a trial start, rest between items, pause
after the current item or now, a fault or e-stop pausing it, a restart leaving it paused with
the interrupted item marked. Every wait is on a state or a record, never on a sleep."""

from __future__ import annotations

import numpy as np
import pytest

from app.client import trial_item
from tests.helpers.server_harness import LiveServer, wait_for


def _wait_item(n: float = 0.05) -> dict:
    return {"kind": "wait", "seconds": n}


def _trial(name: str, kpa, **kw) -> dict:
    return trial_item(name, target={"from_pressure_kpa": list(kpa)}, **kw)


def _queue(srv) -> dict:
    r = srv.http.get("/api/queue")
    assert r.status_code == 200, r.text
    return r.json()


def _add(srv, items, **kw) -> dict:
    r = srv.http.post("/api/queue/items", json={"items": items, **kw})
    assert r.status_code == 201, r.text
    return r.json()


def _wait_state(srv, *states: str, timeout_s: float = 90.0) -> dict:
    return wait_for(lambda: (q := _queue(srv))["state"] in states and q, timeout_s, 0.1,
                    f"the queue to be {' or '.join(states)}")


def _wait_running_trial(srv, timeout_s: float = 60.0) -> dict:
    def running():
        q = _queue(srv)
        items = [i for i in q["items"] if i["status"] == "running" and i["trial_id"]]
        if items and srv.lab.runner.running_trial_id == items[0]["trial_id"]:
            return items[0]
        return None
    return wait_for(running, timeout_s, 0.05, "a queued trial to run")


def test_order_is_kept_through_edits_and_bad_items_add_nothing(tmp_path):
    with LiveServer(tmp_path) as srv:
        q = _add(srv, [_wait_item(), _wait_item(), _wait_item()], campaign="edits")
        a, b, c = (i["id"] for i in q["items"])
        assert q["state"] == "idle" and [i["status"] for i in q["items"]] == ["queued"] * 3
        # Insert at the front, move the last to the middle, remove one.
        d = _add(srv, [_trial("first", (10, 0))], position=0)["items"][0]["id"]
        assert [i["id"] for i in _queue(srv)["items"]] == [d, a, b, c]
        assert srv.http.post(f"/api/queue/items/{c}/move", json={"position": 1}
                             ).status_code == 200
        assert [i["id"] for i in _queue(srv)["items"]] == [d, c, a, b]
        assert srv.http.delete(f"/api/queue/items/{a}").status_code == 204
        q = _queue(srv)
        assert [i["id"] for i in q["items"]] == [d, c, b]
        assert [i["position"] for i in q["items"]] == [0, 1, 2]
        assert q["items"][0]["spec"]["target"] == {"from_pressure_kpa": [10, 0]}
        # Validated as a trial start, naming the field; nothing of the batch is added.
        r = srv.http.post("/api/queue/items", json={"items": [
            _wait_item(), _trial("too high", (99, 0))]})
        assert r.status_code == 422, r.text
        assert r.json()["errors"][0]["field"].startswith("items[1].trial.target")
        r = srv.http.post("/api/queue/items", json={"items": [
            {"kind": "trial", "trial": {"name": "no target"}}]})
        assert r.status_code == 422 and "target" in r.text
        r = srv.http.post("/api/queue/items", json={"items": [
            {"kind": "wait", "seconds": 1, "trial": {"name": "x"}}]})
        assert r.status_code == 422
        r = srv.http.post("/api/queue/items", json={"items": [
            _trial("too short", (10, 0), timeout_s=0.001)]})
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == \
            "items[0].trial.timeout_s", r.text
        assert [i["id"] for i in _queue(srv)["items"]] == [d, c, b]
        assert srv.http.delete("/api/queue/items/999").status_code == 404
        assert srv.http.post("/api/queue/items/999/move", json={"position": 0}
                             ).status_code == 404
        assert srv.anon.post("/api/queue/start").status_code == 401
        assert srv.http.delete("/api/queue/items", params={"which": "queued"}
                               ).json() == {"removed": 3}
        assert _queue(srv)["items"] == []


def test_trials_run_in_order_each_from_the_resting_hanging_arm(tmp_path):
    with LiveServer(tmp_path) as srv:
        hang = srv.lab.shape((0.0, 0.0)).theta_markers_rad
        stop_error = srv.lab.rig_params.controller.stop_error
        _add(srv, [_trial("a", (10, 0), timeout_s=30), _trial("b", (0, 10), timeout_s=30)],
             campaign="fig6")
        assert srv.http.post("/api/queue/start").json()["state"] == "running"
        q = _wait_state(srv, "idle")
        assert [i["status"] for i in q["items"]] == ["done", "done"], q
        assert [i["outcome"] for i in q["items"]] == ["converged", "converged"]
        ids = [i["trial_id"] for i in q["items"]]
        assert ids[0] < ids[1]
        for tid in ids:
            samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
            # The first period may have had no frame yet (the twin's camera runs on its own
            # clock; CI once recorded a null estimate there): the first estimate, within the
            # periods the loop waits for one before it faults.
            first = next(s for s in samples if s["theta_markers_rad"] is not None)
            assert first["k"] - samples[0]["k"] <= srv.lab.settings.estimate_grace_periods
            start = np.asarray(first["theta_markers_rad"], dtype=float)
            # The second trial would start at the first's 10 kPa bend (~2.5 rad at the tip)
            # without the rest between them.
            assert np.linalg.norm(start - hang) < stop_error, (tid, start)
        assert q["rest_error_rad"] is not None and q["rest_error_rad"] < stop_error
        assert all(i["rest_s"] > 0 and i["start_error_rad"] < stop_error for i in q["items"])
        events = [e for e in srv.events() if e["event"] == "queue_item"]
        assert [e["status"] for e in events if e["status"] != "running"] == ["done", "done"]
        # One campaign's trials together in the history.
        tagged = srv.http.get("/api/trials", params={"tag": "campaign:fig6"}).json()
        assert sorted(t["id"] for t in tagged) == sorted(ids)


def test_pause_after_the_current_item_then_now(tmp_path):
    with LiveServer(tmp_path) as srv:
        # Held 60 s before it may converge: it is still running when we pause.
        long = _trial("long", (10, 0), controller={"hold_s": 60.0}, timeout_s=120)
        _add(srv, [long, _trial("next", (0, 10), timeout_s=30)])
        srv.http.post("/api/queue/start")
        item = _wait_running_trial(srv)
        q = srv.http.post("/api/queue/pause", json={"now": False}).json()
        assert q["state"] == "pausing"
        assert srv.lab.runner.running_trial_id == item["trial_id"]  # not stopped
        q = srv.http.post("/api/queue/pause", json={"now": True}).json()
        q = _wait_state(srv, "paused")
        first, second = q["items"]
        first = wait_for(lambda: (i := _queue(srv)["items"][0])["status"] != "running" and i,
                         30.0, 0.05, "the paused item to end")
        assert first["status"] == "interrupted" and first["outcome"] == "stopped", first
        assert srv.trial(item["trial_id"])["status"] == "stopped"
        assert second["status"] == "queued"
        assert srv.state()["state"] == "idle" and srv.lab.runner.running_trial_id is None
        # Re-queued in its place; the queue does not run by itself.
        q = srv.http.post(f"/api/queue/items/{first['id']}/requeue").json()
        assert [i["status"] for i in q["items"]] == ["queued", "queued"]
        assert q["state"] == "paused"


def test_pause_after_current_lets_the_item_finish(tmp_path):
    with LiveServer(tmp_path) as srv:
        _add(srv, [_trial("a", (10, 0), timeout_s=30), _trial("b", (0, 10), timeout_s=30)])
        srv.http.post("/api/queue/start")
        _wait_running_trial(srv)
        assert srv.http.post("/api/queue/pause", json={}).json()["state"] == "pausing"
        q = _wait_state(srv, "paused")
        q = wait_for(lambda: (x := _queue(srv))["items"][0]["status"] == "done" and x, 30.0)
        assert [i["status"] for i in q["items"]] == ["done", "queued"]
        assert q["items"][0]["outcome"] == "converged"


@pytest.mark.parametrize("how", ["estop", "fault"])
def test_a_fault_or_estop_pauses_the_queue_until_an_operator_resumes(tmp_path, how):
    with LiveServer(tmp_path) as srv:
        _add(srv, [_trial("held", (10, 0), controller={"hold_s": 60.0}, timeout_s=120),
                   _trial("next", (0, 10), timeout_s=30)])
        srv.http.post("/api/queue/start")
        item = _wait_running_trial(srv)
        if how == "estop":
            assert srv.anon.post("/api/estop").status_code == 200
        else:
            # A fault as the loop enters it (vent, abort, latch), in either loop mode.
            srv.lab.runner.report_fault("injected fault in the period")
        q = _wait_state(srv, "paused")
        assert how in q["reason"], q["reason"]
        q = wait_for(lambda: (x := _queue(srv))["items"][0]["status"] == "failed" and x, 30.0)
        assert q["items"][0]["outcome"] == "aborted" and q["items"][1]["status"] == "queued"
        assert srv.trial(item["trial_id"])["status"] == "aborted"
        # The queue refuses to run while the rig is latched; the rig is cleared first.
        r = srv.http.post("/api/queue/resume")
        assert r.status_code == 409 and "POST /api/resume" in r.json()["detail"]
        assert _queue(srv)["state"] == "paused"
        assert srv.http.post("/api/resume").status_code == 200
        assert srv.http.post("/api/queue/resume").json()["state"] == "running"
        q = _wait_state(srv, "idle")
        assert [i["status"] for i in q["items"]] == ["failed", "done"]


def test_a_restart_leaves_the_queue_paused_at_the_interrupted_item(tmp_path):
    with LiveServer(tmp_path) as srv:
        # Held 10 s: still running when this server stops, done soon after the resume.
        _add(srv, [_trial("held", (10, 0), controller={"hold_s": 10.0}, timeout_s=120),
                   _trial("after", (0, 10), timeout_s=30)])
        srv.http.post("/api/queue/start")
        item = _wait_running_trial(srv)
    with LiveServer(tmp_path) as srv:
        q = _queue(srv)
        assert q["state"] == "paused" and "restart" in q["reason"], q
        first, second = q["items"]
        assert first["id"] == item["id"] and first["status"] == "interrupted"
        # The server's orderly stop ended the trial itself (a kill -9 would leave it running,
        # to be marked interrupted at this start); the queue item is interrupted either way.
        t = srv.trial(item["trial_id"])
        assert t["status"] == "aborted" and t["reason"] == "server stopped", t
        assert second["status"] == "queued"
        assert srv.lab.runner.running_trial_id is None  # nothing ran by itself
        # One operator action picks the campaign up where it stopped.
        q = srv.http.post("/api/queue/resume", json={"requeue_interrupted": True}).json()
        assert q["state"] == "running"
        assert q["items"][0]["status"] in ("queued", "running")
        q = _wait_state(srv, "idle", timeout_s=200)
        assert [i["status"] for i in q["items"]] == ["done", "done"], q
        assert q["items"][0]["trial_id"] != item["trial_id"]


def test_loop_mode_queues_the_done_items_again(tmp_path):
    with LiveServer(tmp_path) as srv:
        _add(srv, [_wait_item(0.05), _wait_item(0.05)])
        assert srv.http.put("/api/queue/loop", json={"loop": True}).json()["loop"] is True
        srv.http.post("/api/queue/start")
        # Two rounds seen: the done events reach 4 while the queue keeps running.
        wait_for(lambda: sum(e["event"] == "queue_item" and e["status"] == "done"
                             for e in srv.events()) >= 4, 30.0, 0.05, "two rounds")
        assert _queue(srv)["state"] == "running"
        srv.http.put("/api/queue/loop", json={"loop": False})
        q = _wait_state(srv, "idle")
        assert [i["status"] for i in q["items"]] == ["done", "done"]
