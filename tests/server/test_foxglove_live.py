"""The live loop in Foxglove (issue 39): with ``foxglove_port`` set, a client speaking the
Foxglove WebSocket protocol is advertised the trial export's channels with the same schemas
and receives /signals messages, one per loop period (consecutive k), while a trial runs;
off by default."""

from __future__ import annotations

import json

from app.server.records.export_mcap import SIGNALS_SCHEMA, TOPICS
from tests.helpers.foxglove_client import FoxgloveClient
from tests.helpers.server_harness import LiveServer, wait_for


def test_off_by_default(tmp_path):
    with LiveServer(tmp_path, twin=False) as srv:
        assert srv.settings.foxglove_port is None and "foxglove" not in srv.lab.extras


def test_a_foxglove_client_receives_the_live_signals(tmp_path, capfd):
    # The default path: the twin, the loop process.
    with LiveServer(tmp_path, state_source="vision", foxglove_port=0) as srv:
        live = srv.lab.extras["foxglove"]
        assert live.host == "127.0.0.1" and live.port > 0
        assert f"softarm: Foxglove   ws://127.0.0.1:{live.port}" in capfd.readouterr().err
        with FoxgloveClient(live.url) as fox:
            chans = fox.wait_channels(set(TOPICS))
            assert json.loads(chans["/signals"]["schema"]) == SIGNALS_SCHEMA
            assert chans["/signals"]["encoding"] == "json"
            assert chans["/arm/scene"]["schemaName"] == "foxglove.SceneUpdate"
            assert chans["/camera/image"]["schemaName"] == "foxglove.CompressedImage"
            fox.subscribe("/signals", "/arm/scene", "/camera/image")
            tid = srv.start_trial(name="live", target={"from_pressure_kpa": [8, 0]},
                                  timeout_s=1.0)
            got: dict[str, list] = {"/signals": [], "/arm/scene": [], "/camera/image": []}
            in_trial = []  # /signals with the trial's error (a loaded box may start it late)

            def enough():
                m = fox.receive(5.0)
                if m is not None:
                    got[m[0]].append(m)
                    if m[0] == "/signals" and json.loads(m[2])["error_norm"] is not None:
                        in_trial.append(m)
                return len(in_trial) >= 30 and got["/arm/scene"] and got["/camera/image"]
            wait_for(enough, 180.0, 0.0, "30 /signals messages of the trial, a scene, a frame")
            srv.wait_trial_end(tid, 180.0)
        signals = [json.loads(p) for _t, _ns, p in got["/signals"]]
        ks = [s["k"] for s in signals]
        assert ks == list(range(ks[0], ks[0] + len(ks)))  # none lost on the way
        assert set(signals[-1]) == set(SIGNALS_SCHEMA["properties"])
        assert len(signals[-1]["theta_rad"]) == 10 and len(signals[-1]["command_kpa"]) == 2
        assert len(signals) >= len(in_trial) >= 30
        times = [s["t_s"] for s in signals]
        assert times == sorted(times)
        assert got["/camera/image"][0][2].find(b"\xff\xd8\xff") >= 0  # a JPEG inside
        assert live.dropped == 0
