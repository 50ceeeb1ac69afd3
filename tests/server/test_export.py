"""Leaving the server: a trial as MCAP (read back with the mcap reader, every channel and its
message count) and the CSV with the trial's record in its leading lines."""

from __future__ import annotations

import io
import json

import pandas as pd
import pytest
from mcap.reader import make_reader

from app.server.records.export_csv import read_csv_header
from app.server.records.export_mcap import TOPICS
from app.server.records.frames import read_index
from tests.helpers.server_harness import LiveServer


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("export")
    with LiveServer(tmp, state_source="vision", sim_speed=2.0) as srv:
        tid = srv.start_trial(name="export me", target={"from_pressure_kpa": [8, 0]},
                              controller={"gain_lower_bound": 5e4}, timeout_s=1.0)
        trial = srv.wait_trial_end(tid)
        srv.lab.frames.flush()
        mcap_resp = srv.http.get(f"/api/trials/{tid}/export.mcap")
        csv_text = srv.http.get(f"/api/trials/{tid}/samples", params={"format": "csv"}).text
        samples = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
        frames = read_index(srv.lab.frames.directory(tid))
        missing = srv.http.get("/api/trials/999/export.mcap")
    return trial, mcap_resp, csv_text, samples, frames, missing


def test_mcap_has_every_channel_with_its_messages(recorded):
    trial, resp, _csv, samples, frames, missing = recorded
    assert resp.status_code == 200 and missing.status_code == 404
    assert resp.headers["content-type"] == "application/octet-stream"
    reader = make_reader(io.BytesIO(resp.content))
    summary = reader.get_summary()
    channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(channels) == set(TOPICS)
    assert channels["/camera/image"].name == "foxglove.CompressedImage"
    assert channels["/camera/detections"].name == "foxglove.ImageAnnotations"
    assert channels["/arm/scene"].name == "foxglove.SceneUpdate"
    assert channels["/signals"].encoding == "jsonschema"
    counts: dict[str, int] = {}
    signals, images, times = [], [], []
    for _schema, channel, message in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        times.append(message.log_time)
        if channel.topic == "/signals":
            signals.append(json.loads(message.data))
        elif channel.topic == "/camera/image":
            images.append(message.data)
    n = trial["samples_count"]
    assert n == len(samples) > 10 and len(frames) > 10
    with_theta = sum(s["theta_markers_rad"] is not None for s in samples)
    assert counts == {"/signals": n, "/arm/scene": n if with_theta else 0,
                      "/camera/image": len(frames), "/camera/detections": len(frames)}
    assert [s["error_norm"] for s in signals] == [s["error_norm"] for s in samples]
    assert signals[0]["target_theta_rad"] == trial["target"]["theta_markers_rad"]
    assert all(b"\xff\xd8\xff" in d for d in images)  # JPEG start inside the protobuf
    assert min(times) >= 1.7e18  # epoch nanoseconds, from the trial's start
    meta = list(reader.iter_metadata())
    assert meta[0].name == "trial" and json.loads(meta[0].metadata["controller"])[
        "gain_lower_bound"] == 5e4
    assert [a.name for a in reader.iter_attachments()] == ["trial.json"]


def test_csv_carries_target_and_controller(recorded):
    trial, _resp, text, samples, _frames, _missing = recorded
    head = read_csv_header(text)
    assert head["target"]["theta_markers_rad"] == trial["target"]["theta_markers_rad"]
    assert head["controller"]["gain_lower_bound"] == 5e4
    assert head["name"] == "export me" and head["tags"] == []
    # The rig's parameters, as stored for the trial (the README says the header carries them).
    assert head["rig"]["name"] == head["rig_name"] == "sim"
    assert head["rig"]["grid"]["n_nodes"] == 30 and len(head["rig"]["muscles"]) == 2
    df = pd.read_csv(io.StringIO(text), comment="#")
    assert len(df) == len(samples)
    assert list(df.columns[:4]) == ["k", "t_s", "error_norm", "command1_kpa"]
    assert df["target_theta10_rad"].iloc[0] == pytest.approx(
        trial["target"]["theta_markers_rad"][9])
    # A period with no new frame has no error (null in JSON, empty in the CSV: NaN).
    assert df["error_norm"].tolist() == pytest.approx(
        [float("nan") if s["error_norm"] is None else s["error_norm"] for s in samples],
        nan_ok=True)
    # The QP's gain per grid node, after the theta columns (the columns before stay put).
    solved = [s["gain"] for s in samples if s["gain"] is not None]
    assert solved and len(solved[0]) == 30
    assert list(df.columns[-31:]) == ["target_theta10_rad"] + [f"gain{k}" for k in range(1, 31)]
    gains = df[[f"gain{k}" for k in range(1, 31)]].to_numpy()
    assert all(g.tolist() == pytest.approx(s["gain"]) for g, s in zip(gains, samples, strict=True)
               if s["gain"] is not None)
    assert min(min(g) for g in solved) >= 5e4  # the trial's own gain lower bound, recorded
