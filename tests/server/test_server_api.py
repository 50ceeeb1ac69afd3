"""Bad input (422 naming the field, state unchanged) and auth (401/403), against one server."""

from __future__ import annotations

import asyncio
import json

import pytest
import websockets

from tests.helpers.server_harness import TOKEN, LiveServer, raw_json


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("api")) as s:
        assert s.http.put("/api/target", json={"from_pressure_kpa": [5, 0]}).status_code == 200
        yield s


def _observable(srv) -> dict:
    lab = srv.lab
    return {
        "target": srv.http.get("/api/target").json(),
        "controller": srv.http.get("/api/controller").json(),
        "open_loop": list(lab.runner.open_loop_pa),
        "trials": srv.http.get("/api/trials").json(),
        "targets": srv.http.get("/api/targets").json(),
        "state": lab.runner.state,
    }


BAD = [
    # (method, url, raw JSON body, field named in the message)
    ("PUT", "/api/target", '{"from_pressure_kpa": [NaN, 0]}', "from_pressure_kpa[0]"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [Infinity, 0]}', "from_pressure_kpa[0]"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [1e999, 0]}', "from_pressure_kpa[0]"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [20]}', "from_pressure_kpa"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [1, 2, 3]}', "from_pressure_kpa"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [-1, 0]}', "from_pressure_kpa[0]"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [0, 31]}', "from_pressure_kpa[1]"),
    ("PUT", "/api/target", '{"theta_markers_rad": [0.1, 0.2]}', "theta_markers_rad"),
    ("PUT", "/api/target", '{"theta_markers_rad": [0,0,0,0,0,0,0,0,0,NaN]}',
     "theta_markers_rad[9]"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [1, 1], "speed": 2}', "speed"),
    ("PUT", "/api/target", '{"from_pressure_kpa": [1, 1], "capture": true}', "exactly one"),
    ("PUT", "/api/target", '{}', "exactly one"),
    ("PUT", "/api/target", '{"capture": false}', "capture"),
    ("PUT", "/api/target", '[1, 2]', "body"),
    ("PUT", "/api/target", 'not json', "body"),
    ("POST", "/api/pressure", '{"pressure_kpa": [-0.1, 0]}', "pressure_kpa[0]"),
    ("POST", "/api/pressure", '{"pressure_kpa": [0, 30.5]}', "pressure_kpa[1]"),
    ("POST", "/api/pressure", '{"pressure_kpa": [NaN, 0]}', "pressure_kpa[0]"),
    ("POST", "/api/pressure", '{"pressure_kpa": [1]}', "pressure_kpa"),
    ("POST", "/api/pressure", '{"pressure_kpa": [1, 1], "vent": true}', "vent"),
    ("POST", "/api/pressure", '{"pressure_kpa": ["a", 1]}', "pressure_kpa[0]"),
    ("PUT", "/api/controller", '{"mode": "pid"}', "mode"),
    ("PUT", "/api/controller", '{"gain_lower_bound": -1e5}', "gain_lower_bound"),
    ("PUT", "/api/controller", '{"gain_lower_bound": Infinity}', "gain_lower_bound"),
    ("PUT", "/api/controller", '{"stop_error": NaN}', "stop_error"),
    ("PUT", "/api/controller", '{"p_max_kpa": 45}', "p_max_kpa"),
    ("PUT", "/api/controller", '{"gain_upper_ratio": 1}', "gain_upper_ratio"),
    ("PUT", "/api/controller", '{"rate_hz": 10}', "rate_hz"),
    ("PUT", "/api/controller", '{"hold_s": -1}', "hold_s"),
    ("POST", "/api/trials", '{"target": {"capture": true}}', "name"),
    ("POST", "/api/trials", '{"name": "", "target": {"capture": true}}', "name"),
    ("POST", "/api/trials", '{"name": "x", "target": {"from_pressure_kpa": [50, 0]}}',
     "target.from_pressure_kpa[0]"),
    ("POST", "/api/trials", '{"name": "x", "target": {"from_pressure_kpa": [1, 1], '
     '"theta_markers_rad": [0,0,0,0,0,0,0,0,0,0]}}', "exactly one"),
    ("POST", "/api/trials", '{"name": "x", "timeout_s": -5}', "timeout_s"),
    ("POST", "/api/trials", '{"name": "x", "timeout_s": Infinity}', "timeout_s"),
    ("POST", "/api/trials", '{"name": "x", "controller": {"mode": "q"}}', "controller.mode"),
    ("POST", "/api/trials", '{"name": "x", "controller": {"p_max_kpa": 99}}',
     "controller.p_max_kpa"),
    ("POST", "/api/trials", '{"name": "x", "extra": 1}', "extra"),
    ("POST", "/api/targets", '{"name": "a/b", "capture": true}', "name"),
    ("POST", "/api/targets", '{"name": "ok", "named": "other"}', "named target"),
    ("POST", "/api/targets", '{"name": "ok", "from_pressure_kpa": [1, -1]}',
     "from_pressure_kpa[1]"),
]


@pytest.mark.parametrize("method,url,body,field", BAD, ids=[f"{m} {u} {b}" for m, u, b, _ in BAD])
def test_bad_input_is_422_naming_the_field_and_changes_nothing(srv, method, url, body, field):
    before = _observable(srv)
    r = raw_json(srv.http, method, url, body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert isinstance(detail, str) and field in detail, detail
    assert _observable(srv) == before


@pytest.mark.parametrize("query,field", [
    ({"p1_kpa": "nan", "p2_kpa": 0}, "p1_kpa"),
    ({"p1_kpa": "inf", "p2_kpa": 0}, "p1_kpa"),
    ({"p1_kpa": -1, "p2_kpa": 0}, "p1_kpa"),
    ({"p1_kpa": 0, "p2_kpa": 31}, "p2_kpa"),
    ({"p1_kpa": 1}, "p2_kpa"),
])
def test_bad_shape_queries(srv, query, field):
    r = srv.http.get("/api/shape", params=query)
    assert r.status_code == 422 and field in r.json()["detail"], r.text


@pytest.mark.parametrize("query", [{"limit": 0}, {"limit": 5000}, {"offset": -1},
                                   {"status": "bogus"}, {"since": "yesterday"}])
def test_bad_list_queries(srv, query):
    assert srv.http.get("/api/trials", params=query).status_code == 422


def test_unknown_trial_is_404(srv):
    for path in ("/api/trials/999", "/api/trials/999/samples", "/api/trials/999/replay"):
        assert srv.http.get(path).status_code == 404


MUTATING = [("PUT", "/api/target", {"from_pressure_kpa": [1, 0]}),
            ("POST", "/api/targets", {"name": "n", "capture": True}),
            ("PUT", "/api/controller", {"mode": "p"}),
            ("POST", "/api/trials", {"name": "x"}),
            ("POST", "/api/trials/1/stop", None),
            ("POST", "/api/resume", None),
            ("POST", "/api/pressure", {"pressure_kpa": [0, 0]})]


@pytest.mark.parametrize("method,url,body", MUTATING)
def test_mutating_endpoints_need_the_token(srv, method, url, body):
    before = _observable(srv)
    r = srv.anon.request(method, url, json=body)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = srv.anon.request(method, url, json=body, headers={"Authorization": "Bearer nope-nope"})
    assert r.status_code == 403
    r = srv.anon.request(method, url, json=body, headers={"Authorization": "Basic abc"})
    assert r.status_code == 401
    # ?token= is for reads only.
    r = srv.anon.request(method, url, json=body, params={"token": TOKEN})
    assert r.status_code == 401
    assert _observable(srv) == before


def test_reads_on_loopback_need_no_token_but_refuse_a_wrong_one(srv):
    assert srv.anon.get("/api/health").status_code == 200
    assert srv.anon.get("/api/state").status_code == 200
    assert srv.anon.get("/api/state", params={"token": "wrong-wrong"}).status_code == 403

    async def ws_close_code(url):
        async with websockets.connect(url) as ws:
            try:
                msg = await asyncio.wait_for(ws.recv(), 5)
                return json.loads(msg)["type"]
            except websockets.ConnectionClosed as exc:
                return exc.rcvd.code

    assert asyncio.run(ws_close_code(srv.ws_url(None))) == "snapshot"
    assert asyncio.run(ws_close_code(srv.ws_url("wrong-wrong"))) == 4403


def test_reads_beyond_loopback_need_the_token(tmp_path):
    # Settings say 0.0.0.0 (reads then need the token); the harness still listens on loopback.
    with LiveServer(tmp_path, host="0.0.0.0") as s:
        assert s.anon.get("/api/health").status_code == 200
        for path in ("/api/state", "/api/trials", "/api/controller", "/", "/api/targets"):
            assert s.anon.get(path).status_code == 401, path
            assert s.anon.get(path, params={"token": TOKEN}).status_code == 200, path
            assert s.anon.get(path, params={"token": "bad-token-x"}).status_code == 403, path
        assert s.http.get("/api/state").status_code == 200

        async def ws_close_code(url):
            async with websockets.connect(url) as ws:
                try:
                    return json.loads(await asyncio.wait_for(ws.recv(), 5))["type"]
                except websockets.ConnectionClosed as exc:
                    return exc.rcvd.code

        assert asyncio.run(ws_close_code(s.ws_url(None))) == 4401
        assert asyncio.run(ws_close_code(s.ws_url(TOKEN))) == "snapshot"
