"""The whole flow through the real HTTP and websocket stack on the sim rig."""

from __future__ import annotations

import asyncio
import csv
import io
import json

import pytest
import websockets

from tests.helpers.server_harness import AUTH, LiveServer, wait_for


async def _collect(url: str, until_event: str, subscribed: asyncio.Event | None = None,
                   timeout_s: float = 40.0) -> list[dict]:
    out: list[dict] = []
    async with websockets.connect(url) as ws:
        async with asyncio.timeout(timeout_s):
            while True:
                msg = json.loads(await ws.recv())
                if subscribed is not None:
                    subscribed.set()  # a message came: this socket is the hub's subscriber
                out.append(msg)
                if msg["type"] == "event" and msg["event"] == until_event:
                    return out


def test_target_from_20_kpa_converges_through_the_vision_path(tmp_path):
    """The issue's flow: target from 20 kPa -> trial -> converged below 0.15 -> samples -> CSV,
    with the camera frames going through the real marker estimator."""
    # In-process: the vision path on the twin is tests/server/test_twin.py's (its camera
    # silence limit is wider there: a loaded box delays the twin's frames, issue 22).
    with LiveServer(tmp_path, state_source="vision", sim_speed=2.0, twin=False) as srv:
        r = srv.http.put("/api/target", json={"from_pressure_kpa": [20, 0]})
        assert r.status_code == 200, r.text
        assert len(r.json()["theta_markers_rad"]) == 10

        async def run() -> list[dict]:
            subscribed = asyncio.Event()
            task = asyncio.create_task(_collect(srv.ws_url(), "trial_converged", subscribed))
            await asyncio.wait_for(subscribed.wait(), 30.0)
            trial_id = await asyncio.to_thread(srv.start_trial, name="flow", timeout_s=30)
            msgs = await task
            return trial_id, msgs

        trial_id, msgs = asyncio.run(run())
        snaps = [m for m in msgs if m["type"] == "snapshot"]
        events = [m for m in msgs if m["type"] == "event"]
        assert [e["event"] for e in events] == ["trial_started", "trial_converged"]
        assert all(e["trial_id"] == trial_id for e in events)
        seqs = [m["seq"] for m in msgs]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        running = [s for s in snaps if s["state"] == "running"]
        assert running, "no snapshot of the running trial"
        s = running[-1]
        assert s["trial"]["id"] == trial_id and s["rig"] == "sim"
        assert s["markers_found"] == 10 and len(s["theta_markers_rad"]) == 10
        assert len(s["gain"]) == srv.lab.rig_params.grid.n_nodes
        assert len(s["points_m"]) == srv.lab.rig_params.grid.n_nodes + 1
        assert set(s["loop"]) == {"rate_hz", "nominal_hz", "step_p50_ms", "step_p99_ms",
                                  "missed", "late", "periods", "missed_last_minute", "parts"}
        assert 0 < s["loop"]["rate_hz"] and s["loop"]["nominal_hz"] == 30.0
        assert set(s["loop"]["parts"]) == {"grab", "estimate", "qp", "board", "record",
                                           "publish", "step_cpu", "step_wait",
                                           "step_blocked"}
        assert s["loop"]["parts"]["estimate"]["p50_ms"] > 0  # the vision path ran
        assert 0 <= s["loop"]["missed_last_minute"] <= s["loop"]["missed"]

        t = srv.trial(trial_id)
        assert t["status"] == "converged", t
        assert t["final_error"] < 0.15
        assert t["time_to_converge_s"] > 0
        assert t["target"]["source"] == "pressure" and t["target"]["pressure_kpa"] == [20, 0]
        assert t["controller"]["stop_error"] == 0.15
        assert t["samples_count"] > 10
        # The controller settles near the pressure that made the target (paper experiment 3).
        assert 10 < t["final_pressure_kpa"][0] < 30 and t["final_pressure_kpa"][1] < 2

        text = srv.http.get(f"/api/trials/{trial_id}/samples", params={"format": "csv"}).text
        rows = list(csv.reader(io.StringIO(
            "".join(line for line in text.splitlines(True) if not line.startswith("#")))))
        header, body = rows[0], rows[1:]
        assert header[:4] == ["k", "t_s", "error_norm", "command1_kpa"]
        # The estimate's theta, the target's, then the QP's gain at each of the 30 grid nodes.
        assert len(header) == 9 + 10 + 10 + srv.lab.rig_params.grid.n_nodes
        assert len(body) == t["samples_count"]
        assert float(body[-1][2]) < 0.15
        js = srv.http.get(f"/api/trials/{trial_id}/samples").json()
        assert len(js["samples"]) == t["samples_count"]
        assert [x["k"] for x in js["samples"]] == list(range(1, len(js["samples"]) + 1))

        listed = srv.http.get("/api/trials", params={"status": "converged"}).json()
        assert [x["id"] for x in listed] == [trial_id]
        assert listed[0]["samples_count"] == t["samples_count"]
        assert srv.http.get("/api/trials", params={"name": "nope"}).json() == []

        jpg = srv.http.get("/api/camera.jpg")
        assert jpg.status_code == 200 and jpg.content[:2] == b"\xff\xd8"


def test_named_targets_capture_and_one_trial_at_a_time(tmp_path):
    with LiveServer(tmp_path) as srv:
        r = srv.http.post("/api/targets", json={"name": "bend10", "from_pressure_kpa": [10, 0]})
        assert r.status_code == 201, r.text
        assert srv.http.post("/api/targets", json={"name": "bend10", "capture": True}
                             ).status_code == 409
        r = srv.http.post("/api/targets", json={"name": "rest", "capture": True})
        assert r.status_code == 201 and r.json()["source"] == "capture"
        names = [t["name"] for t in srv.http.get("/api/targets").json()]
        assert names == ["bend10", "rest"]

        shape = srv.http.get("/api/shape", params={"p1_kpa": 10, "p2_kpa": 0}).json()
        assert len(shape["points_m"]) == srv.lab.rig_params.grid.n_nodes + 1
        assert len(shape["theta_markers_rad"]) == 10 and len(shape["tip_m"]) == 2

        # Held for 60 s before it may converge: it is still running for the calls below however
        # slow the machine (a 10 kPa trial converges in ~1 s, faster than a loaded box answers).
        first = srv.start_trial(name="a", target={"named": "bend10"}, timeout_s=90,
                                controller={"hold_s": 60})
        r = srv.http.post("/api/trials", json={"name": "b", "target": {"capture": True}})
        assert r.status_code == 409 and "running" in r.json()["detail"]
        assert srv.http.put("/api/controller", json={"mode": "pd"}).status_code == 409
        assert srv.http.post("/api/pressure", json={"pressure_kpa": [1, 1]}).status_code == 409
        srv.wait_samples(first, 3)
        r = srv.http.post(f"/api/trials/{first}/stop")
        assert r.status_code == 200 and r.json()["status"] == "stopped", r.text
        assert srv.http.post(f"/api/trials/{first}/stop").status_code == 409
        assert srv.http.post("/api/trials/999/stop").status_code == 404
        t = srv.trial(first)
        assert t["target"] == {"source": "named", "name": "bend10",
                               "pressure_kpa": [10, 0],
                               "theta_markers_rad": t["target"]["theta_markers_rad"]}

        # A trial without a target uses the live one; a per-trial controller override.
        assert srv.http.put("/api/target", json={"named": "bend10"}).status_code == 200
        second = srv.start_trial(name="k2", controller={"stop_error": 0.2}, timeout_s=30)
        t = srv.wait_trial_end(second)
        assert t["status"] == "converged", t
        assert t["controller"]["stop_error"] == 0.2 and t["final_error"] < 0.2
        assert srv.http.get("/api/controller").json()["stop_error"] == 0.15
        assert [e["event"] for e in srv.events()].count("trial_converged") == 1


def test_timeout_and_controller_update(tmp_path):
    with LiveServer(tmp_path) as srv:
        r = srv.http.put("/api/controller", json={"stop_error": 0.01, "hold_s": 1.0,
                                                  "p_max_kpa": 25})
        assert r.status_code == 200, r.text
        assert r.json()["p_max_kpa"] == 25 and r.json()["hold_s"] == 1.0
        tid = srv.start_trial(target={"from_pressure_kpa": [20, 0]}, timeout_s=1.0)
        t = srv.wait_trial_end(tid)
        assert t["status"] == "timeout" and "1 s" in t["reason"]
        assert max(t["final_pressure_kpa"]) <= 25 + 1e-9
        assert srv.state()["state"] == "idle"


def test_estop_vents_at_once_and_resume_rearms(tmp_path):
    with LiveServer(tmp_path, twin=False) as srv:  # reads SimBoard's commanded pressures
        tid = srv.start_trial(target={"from_pressure_kpa": [20, 0]}, timeout_s=60)
        srv.wait_samples(tid, 3)
        r = srv.http.post("/api/estop")
        assert r.status_code == 200
        board = srv.lab.rig.board
        assert not board.status().armed and list(board.commanded_pa) == [0.0, 0.0]
        t = srv.wait_trial_end(tid)
        assert t["status"] == "aborted" and t["reason"] == "e-stop"
        wait_for(lambda: srv.state()["state"] == "estop", what="estop state")
        assert srv.http.post("/api/trials", json={"name": "x", "target": {"capture": True}}
                             ).status_code == 409
        assert srv.http.post("/api/estop").status_code == 200  # from any state
        assert srv.http.post("/api/resume").json()["state"] == "idle"
        assert board.status().armed
        events = [e["event"] for e in srv.events()]
        # The trial's end is announced once its record is written (app/server/records/recorder.py),
        # so it
        # may come after the e-stop's own announcement; everything else is in order.
        assert events[0] == "trial_started" and events[-1] == "resumed"
        assert sorted(events[1:-1]) == ["estop", "estop", "trial_aborted"]


@pytest.mark.parametrize("viser_on", [True])
def test_viser_view_and_replay(tmp_path, viser_on):
    with LiveServer(tmp_path, viser=viser_on, viser_port=0, viser_rate_hz=20) as srv:
        assert srv.lab.viz is not None and srv.lab.viz.port > 0
        assert srv.http.get(f"/api/trials/{1}/replay").status_code == 404
        tid = srv.start_trial(target={"from_pressure_kpa": [10, 0]}, timeout_s=30)
        assert srv.wait_trial_end(tid)["status"] == "converged"
        path = srv.lab.replay_path(tid)
        wait_for(path.is_file, 5.0, what="replay file")
        r = srv.http.get(f"/api/trials/{tid}/replay")
        assert r.status_code == 200 and len(r.content) > 1000
        assert srv.trial(tid)["replay"] is True
        assert srv.lab.viz.updates > 5
        assert srv.anon.get("/api/health").json()["viser_url"].startswith("http://127.0.0.1:")


def test_index_and_static(tmp_path):
    with LiveServer(tmp_path) as srv:
        r = srv.anon.get("/")
        assert r.status_code == 200 and "html" in r.headers["content-type"]
        assert srv.anon.get("/openapi.json").status_code == 200
        assert AUTH  # the dashboard's first load carries ?token=
        assert srv.anon.get("/", params={"token": "wrong-token-xx"}).status_code == 403
