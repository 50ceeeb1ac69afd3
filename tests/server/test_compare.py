"""Trials side by side (issue 39): the alignment core on known shifts, and GET /api/compare
(JSON, CSV, one MCAP with every trial's channels, LabClient.compare) on real trials of a
live server, with its refusals naming what was wrong."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from sqlmodel import Session, select

from app.client import LabClient
from app.client import LabError as ClientError
from app.server.records.compare import (
    AlignmentError,
    TrialSeries,
    align,
    events_of,
    series_from_samples,
)
from app.server.records.db import Sample, Trial
from app.server.records.export_compare_mcap import prefixed_topics
from app.server.records.export_mcap import TOPICS
from tests.helpers.server_harness import TOKEN, LiveServer, wait_for

PERIOD = 1 / 30


def _series(tid: int, delay_s: float, phase_s: float = 0.0, seed: int = 0, T: float = 6.0,
            status: str = "timeout") -> TrialSeries:
    """A step response of ten marker angles (with an overshoot and noise), sampled at 30 Hz
    from ``phase_s``, whose motion starts ``delay_s`` after the trial's start."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, T, PERIOD) + phase_s
    tt = np.clip(t - delay_s, 0.0, None)
    final = np.linspace(0.2, 1.6, 10)
    shape = (1 - np.exp(-tt / 0.4)) * (1 + 0.15 * np.sin(6 * tt) * np.exp(-tt))
    theta = final[None, :] * shape[:, None] + rng.normal(0, 0.005, (len(t), 10))
    n = len(t)
    return TrialSeries(id=tid, t_s=t, error_norm=np.linalg.norm(theta - final, axis=1),
                       command_kpa=np.zeros((n, 2)), measured_kpa=np.zeros((n, 2)),
                       theta_rad=theta, target_theta_rad=np.tile(final, (n, 1)),
                       period_s=PERIOD, status=status)


@pytest.mark.parametrize("late_s", [0.7, -0.45])
def test_auto_recovers_a_known_shift_within_one_period(late_s):
    ref = _series(1, 0.0)
    late = _series(2, late_s, phase_s=0.013, seed=1)  # off the reference's sample grid too
    a = align([ref, late], "auto")
    shift = a.shift_of(2)
    assert abs(shift - late_s) < PERIOD, a.public()
    s = a.shifts[1]
    assert s.source == "auto" and s.rms_rad < s.rms_at_zero_rad  # stated with its value
    assert a.shift_of(1) == 0.0 and a.reference == 1


def test_overrides_replace_the_computed_shift_and_events_name_the_missing():
    ref, other = _series(1, 0.0, status="converged"), _series(2, 0.5)
    ref.time_to_converge_s = 1.25
    a = align([ref, other], "auto", overrides={2: 0.3})
    assert a.shift_of(2) == 0.3 and a.shifts[1].source == "override"
    with pytest.raises(AlignmentError, match="trial 2 did not converge"):
        align([ref, other], "convergence")
    # The instant given by hand stands in for the one the trial lacks.
    assert align([ref, other], "convergence", overrides={2: 0.9}).shift_of(2) == 0.9
    with pytest.raises(AlignmentError, match="trial 1 has no event 'bogus'"):
        align([ref, other], "event", "bogus")
    with pytest.raises(AlignmentError, match="trial 7 is not among"):
        align([ref, other], "start", overrides={7: 1.0})
    ev = events_of(other)
    assert ev["start"] == 0.0 and ev["end"] == pytest.approx(other.t_s[-1])
    assert "converged" not in ev and events_of(ref)["converged"] == 1.25
    b = align([ref, other], "event", "end")
    assert b.shift_of(2) == pytest.approx(other.t_s[-1] - ref.t_s[-1])


# -- on a live server ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def lab3(tmp_path_factory):
    """Three real trials (vision, so frames are recorded): two toward 8 kPa with different
    gain bounds, one toward 12 kPa that cannot converge (a stop error no estimate reaches);
    and a copy of the second whose record starts 0.713 s before its arm moved."""
    tmp = tmp_path_factory.mktemp("compare")
    with LiveServer(tmp, state_source="vision", twin=False, sim_speed=3.0) as srv:
        ids = []
        for name, p1, ctrl in (("a", 8, {"gain_lower_bound": 1e5}),
                               ("b", 8, {"gain_lower_bound": 5e4}),
                               ("c", 12, {"stop_error": 1e-6})):
            tid = srv.start_trial(name=name, target={"from_pressure_kpa": [p1, 0]},
                                  controller=ctrl, timeout_s=1.5)
            srv.wait_trial_end(tid, 180.0)  # lock-step: a starved box only makes it later
            ids.append(tid)
            _rest(srv)
        srv.lab.recorder.flush()
        srv.lab.frames.flush()
        srv.late = _late_copy(srv, ids[1], 0.713)
        srv.ids = ids
        # A comparison reads and aligns up to six trials: on a starved box that outlasts the
        # harness client's 10 s (a slow answer is not a wrong one; speed is bench_compare's).
        srv.http.timeout = httpx.Timeout(180.0)
        yield srv


def _rest(srv) -> None:
    """Vent and wait for the hanging arm, so that the next trial starts from it (the loop
    holds a trial's last command after it)."""
    srv.http.post("/api/pressure", json={"pressure_kpa": [0, 0]}).raise_for_status()

    def still():
        st = srv.state()
        theta, measured = st["theta_markers_rad"], st["measured_kpa"] or [1.0]
        return theta is not None and max(map(abs, theta)) < 0.05 and max(measured) < 0.2
    wait_for(still, 180.0, 0.05, "the hanging arm")


def _late_copy(srv, tid: int, late_s: float) -> int:
    """A copy of trial ``tid`` whose clock started ``late_s`` before the arm moved: its
    samples delayed by that (off the period grid), the hanging arm before them."""
    with Session(srv.lab.engine) as session:
        row = session.get(Trial, tid)
        copy = Trial(**{k: v for k, v in row.model_dump().items() if k not in ("id",)})
        copy.name, copy.frames_dir, copy.status = "late copy", None, "timeout"
        session.add(copy)
        session.commit()
        session.refresh(copy)
        samples = session.exec(select(Sample).where(Sample.trial_id == tid)
                               .order_by(Sample.k)).all()
        first = samples[0]
        n_pre = int(late_s / PERIOD)
        for k in range(n_pre):
            session.add(Sample(**{**first.model_dump(), "id": None, "trial_id": copy.id,
                                  "k": k, "t_s": k * PERIOD}))
        for s in samples:
            session.add(Sample(**{**s.model_dump(), "id": None, "trial_id": copy.id,
                                  "k": s.k + n_pre, "t_s": s.t_s + late_s}))
        session.commit()
        return int(copy.id)


def _get(srv, **params):
    return srv.http.get("/api/compare", params=params)


def test_compare_puts_the_trials_on_one_axis_with_what_differs(lab3):
    a, b, c = lab3.ids
    r = _get(lab3, ids=f"{a},{b},{c}")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["ids"] == [a, b, c] and body["align"]["mode"] == "start"
    for t in body["trials"]:
        assert t["t_aligned_s"] == t["t_s"] and t["shift_s"] == 0.0
        samples = lab3.http.get(f"/api/trials/{t['id']}/samples").json()["samples"]
        assert t["error_norm"] == pytest.approx([s["error_norm"] for s in samples],
                                                nan_ok=True, abs=1e-6)
        assert len(t["command_kpa"][0]) == 2 and len(t["theta_rad"][0]) == 10
        assert t["frames"] and t["muscles"] == ["muscle1", "muscle2"]
    rows = {r["key"]: r for r in body["settings"]["controller"]}
    assert rows["gain_lower_bound"]["values"] == [1e5, 5e4, 1e5]
    assert not rows["gain_lower_bound"]["same"] and rows["mode"]["same"]
    record = {r["key"]: r for r in body["settings"]["record"]}
    assert record["rig_name"]["same"] and record["name"]["values"] == ["a", "b", "c"]
    assert body["differing"] == sum(not r["same"] for rows in body["settings"].values()
                                    for r in rows)


def test_auto_alignment_recovers_the_late_start_within_one_period(lab3):
    """Trial b against trial a (two real runs, other gains), then b's copy that started
    0.713 s late against a: the shifts differ by 0.713 s within one control period."""
    a, b, late = lab3.ids[0], lab3.ids[1], lab3.late
    r0 = _get(lab3, ids=f"{a},{b}", align="auto")
    r = _get(lab3, ids=f"{a},{late}", align="auto")
    assert r0.status_code == r.status_code == 200, r.text
    base, shift = r0.json()["align"]["shifts"][1], r.json()["align"]["shifts"][1]
    print(f"auto shift b vs a: {base}; b started 0.713 s late vs a: {shift}")
    assert abs(shift["shift_s"] - base["shift_s"] - 0.713) < PERIOD
    assert shift["rms_rad"] < shift["rms_at_zero_rad"]
    t = r.json()["trials"][1]
    assert t["t_aligned_s"][0] == pytest.approx(t["t_s"][0] - shift["shift_s"], abs=1e-6)
    # An override replaces it, and says so.
    r2 = _get(lab3, ids=f"{a},{late}", align="auto", shifts=f"{late}:0.5")
    assert r2.json()["align"]["shifts"][1] == {"id": late, "shift_s": 0.5, "source": "override",
                                               "rms_rad": None, "rms_at_zero_rad": None}


@pytest.mark.parametrize("params, status, words", [
    ({"ids": "1"}, 422, "at least 2 trials"),
    ({"ids": "1,2,3,4,5,6,7"}, 422, "at most 6 trials"),
    ({"ids": "1,1"}, 409, "trial 1 is listed twice"),
    ({"ids": "1,999"}, 404, "trial 999 not found"),
    ({"ids": "1,2", "align": "sideways"}, 422, "align: unknown alignment 'sideways'"),
    ({"ids": "1,2", "align": "event:bogus"}, 409, "has no event 'bogus'"),
    ({"ids": "1,3", "align": "convergence"}, 409, "trial 3 did not converge"),
    ({"ids": "1,2", "shifts": "5:0.1"}, 404, "trial 5 is not among the compared ids"),
    ({"ids": "1,2", "shifts": "2:1e3"}, 422, "shifts: each entry is"),
    ({"ids": "1,2", "shifts": "2:0.1,2:0.2"}, 409, "trial 2 is given two shifts"),
    ({"ids": "1,2", "rig": "arm-2"}, 409, "trial 1 belongs to rig 'sim', not 'arm-2'"),
    ({"ids": "1,x"}, 422, "ids: a comma-separated list"),
])
def test_bad_comparisons_are_refused_naming_what(lab3, params, status, words):
    assert lab3.ids == [1, 2, 3]
    r = _get(lab3, **params)
    assert r.status_code == status, r.text
    assert words in r.json()["detail"]


def test_incompatible_rigs_are_refused_naming_the_counts(lab3):
    a, b = lab3.ids[:2]
    with Session(lab3.lab.engine) as session:
        for s in session.exec(select(Sample).where(Sample.trial_id == b)).all():
            s.command_pa_json = json.dumps(json.loads(s.command_pa_json) + [0.0, 0.0])
            session.add(s)
        session.commit()
    try:
        r = _get(lab3, ids=f"{a},{b}")
        assert r.status_code == 409
        assert "muscle counts differ" in r.json()["detail"] and f"trial {b}" in r.json()["detail"]
    finally:
        with Session(lab3.lab.engine) as session:
            for s in session.exec(select(Sample).where(Sample.trial_id == b)).all():
                s.command_pa_json = json.dumps(json.loads(s.command_pa_json)[:2])
                session.add(s)
            session.commit()


def test_trials_of_two_rigs_are_compared_and_said(lab3):
    """Rigs of one arm (same muscles and markers) but other names: compared, the warning and
    the differing rig_name row say so."""
    a, b = lab3.ids[:2]
    with Session(lab3.lab.engine) as session:
        row = session.get(Trial, b)
        row.rig_name = "arm-2"
        session.add(row)
        session.commit()
    try:
        body = _get(lab3, ids=f"{a},{b}").json()
        assert any("different rigs" in w and "arm-2" in w for w in body["warnings"])
        rig = next(r for r in body["settings"]["record"] if r["key"] == "rig_name")
        assert rig == {"key": "rig_name", "values": ["sim", "arm-2"], "same": False}
        r = _get(lab3, ids=f"{a},{b}", rig="sim")
        assert r.status_code == 409 and f"trial {b} belongs to rig 'arm-2'" in r.json()["detail"]
    finally:
        with Session(lab3.lab.engine) as session:
            row = session.get(Trial, b)
            row.rig_name = "sim"
            session.add(row)
            session.commit()


def test_csv_one_row_per_trial_and_instant(lab3):
    a, b = lab3.ids[:2]
    r = _get(lab3, ids=f"{a},{b}", align="event:first_estimate", format="csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    head = [json.loads(line.split(": ", 1)[1]) for line in r.text.splitlines()
            if line.startswith("# align:")]
    df = pd.read_csv(io.StringIO(r.text), comment="#")
    assert list(df.columns[:5]) == ["trial", "t_aligned_s", "t_s", "k", "error_norm"]
    counts = df.groupby("trial").size().to_dict()
    assert counts == {tid: lab3.trial(tid)["samples_count"] for tid in (a, b)}
    shift = {s["id"]: s["shift_s"] for s in head[0]["shifts"]}
    for tid, g in df.groupby("trial"):
        assert np.allclose(g["t_aligned_s"], g["t_s"] - shift[tid], atol=1e-5)


def test_client_compare_dataframe(lab3):
    b, late = lab3.ids[1], lab3.late
    client = LabClient(lab3.base, TOKEN, timeout_s=180.0)
    df = client.compare([b, late], align="auto")
    assert set(df["trial"]) == {b, late}
    assert {"t_aligned_s", "error_norm", "command1_kpa", "theta10_rad", "shift_s"} <= set(df)
    shift = df.attrs["alignment"]["shifts"][1]["shift_s"]
    assert abs(shift - 0.713) < PERIOD
    assert (df[df.trial == late]["shift_s"] == shift).all()
    assert any(r["key"] == "name" for r in df.attrs["differing"]["record"])
    with pytest.raises(ClientError, match="at most 6"):
        client.compare(range(1, 8))


def test_one_mcap_holds_every_trial_on_the_aligned_clock(lab3):
    a, b, c = lab3.ids
    r = lab3.http.get("/api/compare/export.mcap", params={"ids": f"{a},{b},{c}",
                                                           "shifts": f"{b}:0.25"})
    assert r.status_code == 200, r.text
    reader = make_reader(io.BytesIO(r.content))
    summary = reader.get_summary()
    channels = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert set(channels) == {t for tid in (a, b, c) for t in prefixed_topics(tid)}
    assert channels[f"/trial_{a}/camera/image"].name == "foxglove.CompressedImage"
    assert channels[f"/trial_{c}/arm/scene"].name == "foxglove.SceneUpdate"
    first: dict[str, tuple[int, dict]] = {}
    counts: dict[str, int] = {}
    last = 0
    for _schema, channel, message in reader.iter_messages(log_time_order=False):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert message.log_time >= last  # written in time order, all trials merged
        last = message.log_time
        if channel.topic.endswith("/signals") and channel.topic not in first:
            first[channel.topic] = (message.log_time, json.loads(message.data))
    for tid in (a, b, c):
        n = lab3.trial(tid)["samples_count"]
        assert counts[f"/trial_{tid}/signals"] == n
        frames = lab3.http.get(f"/api/trials/{tid}/frames").json()["frames"]
        assert counts[f"/trial_{tid}/camera/image"] == len(frames) > 0
        assert counts[f"/trial_{tid}/camera/detections"] == len(frames)
    # On one clock: trial b's messages 0.25 s earlier than its own start would put them.
    (ta, sa), (tb, sb) = first[f"/trial_{a}/signals"], first[f"/trial_{b}/signals"]
    assert (tb - ta) / 1e9 == pytest.approx((sb["t_s"] - 0.25) - sa["t_s"], abs=1e-6)
    meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(meta["compare"]["ids"]) == [a, b, c] and f"trial_{b}" in meta
    assert sorted(x.name for x in reader.iter_attachments()) == sorted(
        f"trial_{tid}.json" for tid in (a, b, c))
    assert len(TOPICS) == 4


def test_series_from_real_samples_keeps_the_record(lab3):
    a = lab3.ids[0]
    with Session(lab3.lab.engine) as session:
        samples = session.exec(select(Sample).where(Sample.trial_id == a)
                               .order_by(Sample.k)).all()
    s = series_from_samples(lab3.trial(a), samples, PERIOD)
    assert s.command_kpa.shape == (len(samples), 2) and s.theta_rad.shape[1] == 10
    assert s.command_kpa[-1, 0] == pytest.approx(
        json.loads(samples[-1].command_pa_json)[0] * 1e-3)


def test_every_rod_at_its_own_time_in_one_answer(lab3):
    a, b = lab3.ids[:2]
    r = lab3.http.get("/api/compare/at", params={"at": f"{a}:0.5,{b}:1.25"})
    assert r.status_code == 200, r.text
    rods = r.json()["rods"]
    assert [x["trial_id"] for x in rods] == [a, b] and [x["t_s"] for x in rods] == [0.5, 1.25]
    for x, t in zip(rods, (0.5, 1.25), strict=True):
        at = lab3.http.get(f"/api/trials/{x['trial_id']}/at", params={"t_s": t}).json()
        assert x["k"] == at["k"] and x["points_m"] == at["points_m"]
        assert len(x["target_points_m"]) == len(x["points_m"])
    assert lab3.http.get("/api/compare/at", params={"at": "999:1"}).status_code == 404
    assert lab3.http.get("/api/compare/at", params={"at": f"{a}:1,{a}:2"}).status_code == 409
    bad = lab3.http.get("/api/compare/at", params={"at": f"{a}:-1"})
    assert bad.status_code == 422 and bad.json()["detail"].startswith("at: 1 to 6 entries")
