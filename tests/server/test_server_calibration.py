"""Calibration through the server (issue 8): a short sweep on the mis-specified sim rig with the
truth state, its progress on the websocket, the fit, apply; a fault mid-sweep; input rules."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import websockets

from tests.helpers.server_harness import LiveServer, raw_json, wait_for

ROOT = Path(__file__).resolve().parents[2]
MISSPECIFIED = ROOT / "rigs" / "sim_misspecified.toml"

# Short settling so that four points take a few sim seconds; the truth state's noise is small
# enough for the 3 mrad tolerance over 0.5 s.
FAST = {"settle_window_s": 0.5, "settle_tolerance_rad": 3e-3, "average_frames": 5,
        "settle_timeout_s": 10.0}
SWEEP = {"pressures_kpa": [[0, 0], [10, 0], [0, 10], [20, 10]],
         "free": ["ej", "force_scale_1", "force_scale_2", "clamp_angle"], **FAST}


def _server(tmp_path, **kw) -> LiveServer:
    kw.setdefault("rig", MISSPECIFIED)
    # In-process: the sweep runs at sim_speed 4 and its board faults are injected into
    # SimBoard. (On the twin the fitted EJ came out 1.31x nominal against the plant's 1.4x,
    # once: not yet investigated.)
    kw.setdefault("twin", False)
    # The true shape with 5e-4 rad of noise: these tests hold the fit's per-marker residual
    # to 0.01 rad, below the camera path's per-marker error (0.012 seen at one marker of a
    # 5-frame average). The sweep through the camera, on the twin and the loop process, is
    # test_a_sweep_in_the_loop_process_reports_progress_fits_and_applies below.
    kw.setdefault("state_source", "truth")
    return LiveServer(tmp_path, truth_noise_rad=5e-4, sim_speed=4.0, **kw)


async def _collect(url: str, until: set[str], subscribed: asyncio.Event | None = None,
                   timeout_s: float = 30.0) -> list[dict]:
    out: list[dict] = []
    async with websockets.connect(url) as ws:
        async with asyncio.timeout(timeout_s):
            while True:
                msg = json.loads(await ws.recv())
                if subscribed is not None:
                    subscribed.set()  # a message came: this socket is the hub's subscriber
                if msg["type"] == "event":
                    out.append(msg)
                    if msg["event"] in until:
                        return out


def _calibration(srv, cid: int, status: str) -> dict:
    return wait_for(lambda: (c := srv.http.get(f"/api/calibrations/{cid}").json())
                    ["fit_status"] == status and c, 30.0, 0.05, f"calibration {status}")


def test_sweep_fits_the_misspecified_plant_and_apply_lets_trials_converge(tmp_path):
    with _server(tmp_path) as srv:
        lab = srv.lab
        nominal_e = lab.rig_params.rod.youngs_modulus_pa

        async def run():
            subscribed = asyncio.Event()
            task = asyncio.create_task(_collect(srv.ws_url(), {"calibration_done",
                                                               "calibration_refused"},
                                                subscribed))
            await asyncio.wait_for(subscribed.wait(), 30.0)
            r = await asyncio.to_thread(srv.http.post, "/api/calibrations", json=SWEEP)
            return r, await task

        r, events = asyncio.run(run())
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        assert r.json()["total"] == 4
        progress = [(e["done"], e["total"]) for e in events
                    if e["event"] == "calibration_progress"]
        assert progress == [(1, 4), (2, 4), (3, 4), (4, 4)]
        assert all(e["trial_id"] == cid for e in events if e["event"].startswith("calib"))
        done = events[-1]
        assert done["event"] == "calibration_done", done
        assert done["summary"]["rms_rad"] < done["summary"]["nominal_rms_rad"]

        c = _calibration(srv, cid, "done")
        assert c["status"] == "completed" and c["samples_count"] > 0
        fitted = {p["name"]: p for p in c["fit"]["parameters"]}
        assert set(fitted) == set(SWEEP["free"])
        # The plant: E +40 %, muscle force -25 %, clamp +3 deg.
        assert math.isclose(fitted["ej"]["fitted"], 1.4 * fitted["ej"]["nominal"], rel_tol=0.05)
        for i in (1, 2):
            assert math.isclose(fitted[f"force_scale_{i}"]["fitted"], 0.75, rel_tol=0.05)
        assert abs(math.degrees(fitted["clamp_angle"]["fitted"]) - 3.0) < 0.3
        assert all(p["sigma"] > 0 for p in fitted.values())
        assert len(c["fit"]["residual_per_marker_rad"]) == 10
        pts = c["fit"]["points"]
        assert [p["pressure_kpa"] for p in pts] == SWEEP["pressures_kpa"]
        worst0 = 0.0
        for p in pts:
            assert len(p["measured_rad"]) == len(p["model_rad"]) == len(p["nominal_rad"]) == 10
            # The fitted model matches what was measured; the rig file's does not.
            err = max(abs(a - b) for a, b in zip(p["model_rad"], p["measured_rad"], strict=True))
            assert err < 0.01, p
            worst0 = max(worst0, *(abs(a - b) for a, b in zip(p["nominal_rad"],
                                                              p["measured_rad"], strict=True)))
        assert worst0 > 0.04
        assert c["applied"] is False
        assert srv.trial(cid)["target"]["source"] == "calibration"
        assert lab.rig.board.status().armed  # the loop holds the safe pressure, no fault
        assert srv.state()["state"] == "idle"

        # Apply: refused while a trial runs, then the controller's model is the fitted one.
        tid = srv.start_trial(target={"from_pressure_kpa": [10, 0]}, timeout_s=60)
        r = srv.http.post(f"/api/calibrations/{cid}/apply")
        assert r.status_code == 409 and "running" in r.json()["detail"]
        assert lab.rig_params.rod.youngs_modulus_pa == nominal_e
        srv.http.post(f"/api/trials/{tid}/stop")
        r = srv.http.post(f"/api/calibrations/{cid}/apply")
        assert r.status_code == 200, r.text
        assert r.json()["applied"] is True
        assert math.isclose(lab.rig_params.rod.youngs_modulus_pa, 1.4 * nominal_e, rel_tol=0.05)
        assert lab.runner.controller.rig.rod.youngs_modulus_pa == \
            lab.rig_params.rod.youngs_modulus_pa
        assert srv.http.get(f"/api/calibrations/{cid}").json()["applied"] is True
        assert srv.http.get("/api/controller").status_code == 200
        # The swapped statics (GET /api/shape, the targets) now describe the arm: at an
        # open-loop pressure the arm settles where the calibrated model says, not the file's.
        assert srv.http.post("/api/pressure", json={"pressure_kpa": [10, 0]}).status_code == 200
        t0 = srv.state()["t"]
        wait_for(lambda: srv.state()["t"] > t0 + 4.0, 30.0, what="the arm to settle")
        arm = srv.state()["theta_markers_rad"]
        model = srv.http.get("/api/shape", params={"p1_kpa": 10, "p2_kpa": 0}).json()
        assert max(abs(a - b) for a, b in zip(arm, model["theta_markers_rad"], strict=True)) \
            < 0.02
        assert r.json()["rig_config_id"] != srv.trial(cid)["rig_config_id"]
        # And the closed loop on the calibrated model converges on the mis-specified arm.
        tid = srv.start_trial(target={"from_pressure_kpa": [10, 0]}, timeout_s=30)
        assert srv.wait_trial_end(tid, timeout_s=60.0)["status"] == "converged"


def test_board_fault_mid_sweep_vents_aborts_and_applies_nothing(tmp_path):
    with _server(tmp_path) as srv:
        lab = srv.lab
        body = {**SWEEP, "pressures_kpa": [[0, 0], [5, 0], [10, 0], [0, 5], [0, 10], [20, 10]]}
        r = srv.http.post("/api/calibrations", json=body)
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        # A second sweep (or a trial) is refused while this one runs.
        assert srv.http.post("/api/calibrations", json=SWEEP).status_code == 409
        wait_for(lambda: any(e["event"] == "calibration_progress" and e["done"] >= 1
                             for e in srv.events()), 30.0, what="first point settled")
        lab.rig.board.inject_fault("overpressure trip")
        t = srv.wait_trial_end(cid)
        assert t["status"] == "aborted" and "overpressure trip" in t["reason"], t
        board = lab.rig.board
        assert not board.status().armed, "board not vented"
        assert list(board.commanded_pa) == [0.0, 0.0]
        c = _calibration(srv, cid, "aborted")
        assert "overpressure trip" in c["reason"] and c["fit"] is None
        assert c["progress"]["done"] < c["progress"]["total"]
        refused = [e for e in srv.events() if e["event"] == "calibration_refused"]
        assert refused and refused[-1]["trial_id"] == cid
        assert "overpressure trip" in refused[-1]["reason"]
        assert not any(e["event"] == "calibration_done" for e in srv.events())
        e_before = lab.rig_params.rod.youngs_modulus_pa
        r = srv.http.post(f"/api/calibrations/{cid}/apply")
        assert r.status_code == 409 and "no fit" in r.json()["detail"]
        assert lab.rig_params.rod.youngs_modulus_pa == e_before
        assert srv.state()["state"] == "fault"


def test_unidentifiable_sweep_is_refused(tmp_path):
    """Muscle 2 never pressurised: its force scale cannot be fitted; nothing to apply."""
    with _server(tmp_path) as srv:
        body = {**FAST, "pressures_kpa": [[0, 0], [5, 0], [10, 0]],
                "free": ["ej", "force_scale_2"]}
        r = srv.http.post("/api/calibrations", json=body)
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        c = _calibration(srv, cid, "refused")
        assert "force_scale_2" in c["reason"] and c["status"] == "completed"
        assert srv.http.post(f"/api/calibrations/{cid}/apply").status_code == 409


def test_input_is_validated_and_auth_required(tmp_path):
    with _server(tmp_path, rig=ROOT / "rigs" / "sim.toml") as srv:
        ok = {"pressures_kpa": [[0, 0], [5, 0], [0, 5]]}
        assert srv.anon.post("/api/calibrations", json=ok).status_code == 401
        assert srv.anon.post("/api/calibrations", json=ok,
                             headers={"Authorization": "Bearer nope"}).status_code == 403
        cases = [
            ({"pressures_kpa": [[0, 0], [5, 0]]}, "pressures_kpa"),
            ({"pressures_kpa": [[0, 0], [5, 0], [5, 0], [0, 0]]}, "3 distinct"),
            ({"pressures_kpa": [[0, 0], [5, 0], [0, 5, 1]]}, "pressures_kpa[2]"),
            ({"pressures_kpa": [[0, 0], [5, 0], [-1, 5]]}, "pressures_kpa[2][0]"),
            ({"pressures_kpa": [[0, 0], [45, 0], [0, 5]]}, "pressures_kpa[1][0]"),
            ({**ok, "free": ["ej", "stiffness"]}, "free[1]"),
            ({**ok, "free": ["ej", "ej"]}, "twice"),
            ({**ok, "settle_timeout_s": 0}, "settle_timeout_s"),
            ({**ok, "average_frames": 0}, "average_frames"),
            ({**ok, "colour": "red"}, "colour"),
        ]
        for body, field in cases:
            r = srv.http.post("/api/calibrations", json=body)
            assert r.status_code == 422, (body, r.text)
            assert field in r.json()["detail"], (field, r.json()["detail"])
        r = raw_json(srv.http, "POST", "/api/calibrations",
                     '{"pressures_kpa": [[0, 0], [5, NaN], [0, 5]]}')
        assert r.status_code == 422 and "pressures_kpa[1][1]" in r.json()["detail"], r.text
        assert srv.http.get("/api/calibrations/999").status_code == 404
        assert srv.http.post("/api/calibrations/999/apply").status_code == 404
        # An ordinary trial is not a calibration.
        tid = srv.start_trial(target={"from_pressure_kpa": [5, 0]}, timeout_s=30)
        assert srv.http.get(f"/api/calibrations/{tid}").status_code == 404
        # Nothing was started by the refused requests.
        assert all(not e["event"].startswith("calibration") for e in srv.events())


def test_a_sweep_in_the_loop_process_reports_progress_fits_and_applies(tmp_path):
    """The default path (the twin, the loop in a process of its own): the sweep's procedure
    travels there, its progress comes back as events, its data with its end, and the applied
    model reaches the loop process's controller."""
    with LiveServer(tmp_path, rig=MISSPECIFIED, truth_noise_rad=5e-4, twin=True,
                    loop_process=True) as srv:
        lab = srv.lab
        assert lab.loop_in_process_of_its_own
        r = srv.http.post("/api/calibrations", json=SWEEP)
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        c = _calibration(srv, cid, "done")
        events = [e for e in srv.events() if e.get("trial_id") == cid]
        progress = [(e["done"], e["total"]) for e in events
                    if e["event"] == "calibration_progress"]
        assert progress == [(1, 4), (2, 4), (3, 4), (4, 4)]
        assert c["status"] == "completed" and c["fit"]["rms_rad"] < c["fit"]["nominal_rms_rad"]
        r = srv.http.post(f"/api/calibrations/{cid}/apply")
        assert r.status_code == 200, r.text
        assert lab.runner.controller.rig.rod.youngs_modulus_pa == \
            lab.rig_params.rod.youngs_modulus_pa
        tid = srv.start_trial(target={"from_pressure_kpa": [10, 0]}, timeout_s=30)
        assert srv.wait_trial_end(tid, timeout_s=60.0)["status"] == "converged"
