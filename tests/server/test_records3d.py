"""A 3D rig's records (issue 38; app/server/records/three_d.py), on SQLite and on PostgreSQL
(the ``db_url`` fixture, tests/conftest.py) where a database is involved: migration 0009 up,
down and up again on a database holding a planar trial (read as before each time); the
recorder writing a 3D estimate's markers (their frames back within 1e-6) and a planar one's
as before; a 3D target's record; the CSV, MCAP, playback, the samples API and the client's
DataFrame with the 3D data for a 3D trial and without it for a planar one."""

from __future__ import annotations

import io
import json
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa
from sqlmodel import Session, select

from app.loop.session import PeriodSample
from app.server.records.db import Sample, Trial, open_database, run_migrations
from app.server.records.export_csv import read_csv_header, samples_csv
from app.server.records.export_mcap import (
    _ROD3D_TO_WORLD,
    TOPICS,
    TOPICS_3D,
    TrialExport,
    _quaternion,
    write_trial_mcap,
)
from app.server.records.playback import PlaybackCache
from app.server.records.recorder import Recorder
from app.server.records.three_d import frames_of, rotvec_json, target_json, target_record
from core.devices.base import BoardReading
from core.estimation import StateEstimate, bend_angles
from core.loop import StepOutput, Target
from core.rod3d import so3_exp

M = 10  # the sim rig's markers
MUSCLES = ["m1", "m2"]
DOWN = np.array([0.0, 0.0, 1.0])  # the clamp's tangent (core/rod3d.py: z down)


def _frames(rng: np.random.Generator, k: int, max_angle: float = 2.5) -> np.ndarray:
    axes = rng.normal(size=(k, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return so3_exp(axes * rng.uniform(0.0, max_angle, (k, 1)))


def _estimate_3d(rng: np.random.Generator, t: float) -> StateEstimate:
    rot = _frames(rng, M)
    points = np.cumsum(0.03 * rot[:, :, 2], axis=0)
    confidence = rng.uniform(0.2, 1.0, M)
    points[7] = np.nan  # a marker the cameras did not triangulate
    confidence[7] = np.nan
    theta = bend_angles(rot, DOWN)
    return StateEstimate(True, None, M, t, theta, np.interp(np.arange(30), np.arange(M), theta),
                         rotations_markers=rot, rotations_grid=_frames(rng, 30),
                         points_m=points, confidence=confidence)


def _estimate_planar(rng: np.random.Generator, t: float) -> StateEstimate:
    theta = rng.uniform(-0.5, 0.5, M)
    return StateEstimate(True, None, M, t, theta, np.interp(np.arange(30), np.arange(M), theta))


def _target_3d(rng: np.random.Generator) -> Target:
    rot = _frames(rng, M, 1.0)
    grid = _frames(rng, 30, 1.0)
    return Target(bend_angles(rot, DOWN), bend_angles(grid, DOWN), "markers",
                  rotations_markers=rot, rotations_grid=grid, tip_m=(0.01, -0.02, 0.28))


def _trial(engine, name: str, record: str) -> int:
    with Session(engine) as session:
        row = Trial(name=name, status="converged", timeout_s=5.0, hold_s=0.5, target_json=record,
                    controller_json="{}")
        session.add(row)
        session.commit()
        return int(row.id)


def _period(tid: int, k: int, est: StateEstimate) -> PeriodSample:
    command = np.array([1000.0 * k, 500.0])
    return PeriodSample(tid, k, 0.05 * k, est, StepOutput(command, 0.1 * k, None, None),
                        command, BoardReading((1.0, 2.0), (990.0, 505.0), 0.0))


def _record(engine, n: int = 6, seed: int = 38):
    """A planar trial and a 3D one, ``n`` periods each, through the recorder."""
    rng = np.random.default_rng(seed)
    planar_target = Target(np.full(M, 0.1), np.full(30, 0.1), "markers")
    target = _target_3d(rng)
    planar = _trial(engine, "planar", target_json(planar_target, {"source": "markers"}))
    three = _trial(engine, "3d", target_json(target, {"source": "markers"}))
    ests = {planar: [_estimate_planar(rng, 0.05 * k) for k in range(1, n + 1)],
            three: [_estimate_3d(rng, 0.05 * k) for k in range(1, n + 1)]}
    ests[three][2] = StateEstimate.invalid("no markers", 0, 0.15)  # an invalid period
    recorder = Recorder(engine, flush_s=5.0)
    recorder.start()
    for tid, row in ests.items():
        for k, est in enumerate(row, start=1):
            recorder.sample(_period(tid, k, est))
    assert recorder.flush()
    recorder.stop()
    assert recorder.errors == 0 and recorder.failure is None
    return planar, three, ests, target


def _samples(engine, tid: int) -> list[Sample]:
    with Session(engine) as session:
        rows = list(session.exec(select(Sample).where(Sample.trial_id == tid)
                                 .order_by(Sample.k)).all())
        for r in rows:
            session.expunge(r)
        return rows


def _public(engine, tid: int) -> dict:
    with Session(engine) as session:
        row = session.get(Trial, tid)
        return {"id": tid, "name": row.name, "status": row.status,
                "target": json.loads(row.target_json), "controller": {}}


@pytest.fixture
def recorded(db_url):
    engine = open_database(db_url)
    try:
        yield (engine, *_record(engine))
    finally:
        engine.dispose()


# -- migration 0009 ------------------------------------------------------------------------------
_COLUMNS_0008 = ("id", "trial_id", "k", "t_s", "error_norm", "command_pa_json",
                 "measured_pa_json", "gain_json", "residual", "markers_found",
                 "theta_markers_json", "target_theta_markers_json", "controller_json")


def _read_planar(engine, tid: int) -> tuple[list, str, dict]:
    """The planar trial as the readers see it, from the columns 0008 has: the rows, the CSV."""
    with engine.connect() as c:
        rows = [dict(r._mapping) for r in c.execute(sa.text(
            f"select {', '.join(_COLUMNS_0008)} from samples where trial_id = :t order by k"),
            {"t": tid})]
        trial = dict(c.execute(sa.text("select name, status, target_json from trials where "
                                       "id = :t"), {"t": tid}).one()._mapping)
    public = {"id": tid, "name": trial["name"], "status": trial["status"],
              "target": json.loads(trial["target_json"]), "controller": {}}
    text = samples_csv(public, [SimpleNamespace(**r) for r in rows], M, MUSCLES)
    return rows, text, trial


def test_migration_0009_up_down_up_keeps_a_planar_trial_as_it_reads(db_url):
    run_migrations(db_url, "0008")
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with engine.begin() as c:
        c.execute(sa.text(
            "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
            "controller_json) values ('old', 'converged', CURRENT_TIMESTAMP, 10, 0.5, "
            "'{\"source\":\"markers\",\"theta_markers_rad\":[0.1,0.2]}', '{}')"))
        tid = c.execute(sa.text("select id from trials")).scalar()
        for k in (1, 2, 3):
            c.execute(sa.text(
                "insert into samples (trial_id, k, t_s, error_norm, command_pa_json, "
                "measured_pa_json, markers_found, theta_markers_json) values (:t, :k, :ts, "
                "0.25, '[1000.0,0.0]', '[998.5,1.0]', 10, '[0.1,0.2]')"),
                {"t": tid, "k": k, "ts": 0.05 * k})
    before = _read_planar(engine, tid)
    assert "rotvec_markers_json" not in {c["name"] for c in sa.inspect(engine)
                                         .get_columns("samples")}

    run_migrations(db_url)  # 0009
    cols = {c["name"] for c in sa.inspect(engine).get_columns("samples")}
    assert {"rotvec_markers_json", "points_markers_json", "confidence_json"} <= cols
    assert "dimension" in {c["name"] for c in sa.inspect(engine).get_columns("trials")}
    assert _read_planar(engine, tid) == before
    orm = open_database(db_url)
    rows = _samples(orm, tid)
    assert [(s.rotvec_markers_json, s.points_markers_json, s.confidence_json) for s in rows] \
        == [(None, None, None)] * 3
    with Session(orm) as session:
        assert session.get(Trial, tid).dimension is None
    # The ORM's rows (with 0009's columns, all null) make the very same CSV: no 3D columns.
    assert samples_csv(_public(orm, tid), rows, M, MUSCLES) == before[1]
    # A 3D trial recorded at 0009, then the way down: the planar trial reads as before.
    _p, three, _e, _t = _record(orm, n=3)
    orm.dispose()
    run_migrations(db_url, "0008", downgrade=True)
    cols = {c["name"] for c in sa.inspect(engine).get_columns("samples")}
    assert not {"rotvec_markers_json", "points_markers_json", "confidence_json"} & cols
    assert "dimension" not in {c["name"] for c in sa.inspect(engine).get_columns("trials")}
    assert _read_planar(engine, tid) == before
    with engine.connect() as c:  # the 3D trial's bend angles stay
        assert c.execute(sa.text("select count(*) from samples where trial_id = :t and "
                                 "theta_markers_json is not null"), {"t": three}).scalar() == 2
    run_migrations(db_url)  # and up again
    assert _read_planar(engine, tid) == before
    with engine.connect() as c:
        assert c.execute(sa.text("select count(*) from samples where rotvec_markers_json is "
                                 "not null")).scalar() == 0
    engine.dispose()


# -- the recorder --------------------------------------------------------------------------------
def test_the_recorder_keeps_a_3d_estimates_markers_and_a_planar_sample_as_before(recorded):
    engine, planar, three, ests, _target = recorded
    rows = _samples(engine, three)
    assert [s.k for s in rows] == list(range(1, 7))
    for s, est in zip(rows, ests[three], strict=True):
        if not est.valid:  # an invalid 3D period: nothing of a shape
            assert (s.theta_markers_json, s.rotvec_markers_json, s.points_markers_json,
                    s.confidence_json) == (None, None, None, None)
            continue
        back = frames_of(s.rotvec_markers_json)
        assert back.shape == (M, 3, 3)
        assert np.max(np.abs(back - est.rotations_markers)) < 1e-6
        assert np.max(np.abs(frames_of(json.loads(s.rotvec_markers_json))
                             - est.rotations_markers)) < 1e-6
        points = json.loads(s.points_markers_json)
        assert points[7] is None  # NaN -> null
        assert np.max(np.abs(np.array([p for i, p in enumerate(points) if i != 7])
                             - np.delete(est.points_m, 7, axis=0))) < 1e-6
        conf = json.loads(s.confidence_json)
        assert conf[7] is None
        assert conf[:7] == pytest.approx(est.confidence[:7], abs=1e-4)
        # theta_markers_json: the markers' bend angles, as the planar columns always were.
        assert json.loads(s.theta_markers_json) == pytest.approx(
            bend_angles(est.rotations_markers, DOWN), abs=1e-6)
    for s, est in zip(_samples(engine, planar), ests[planar], strict=True):
        assert (s.rotvec_markers_json, s.points_markers_json, s.confidence_json) == \
            (None, None, None)
        assert s.theta_markers_json == "[" + ",".join(
            f"{v:.6f}" for v in est.theta_markers_rad) + "]"
        assert s.command_pa_json == f"[{1000.0 * s.k!r},500.0]"
    with Session(engine) as session:
        assert session.get(Trial, three).dimension == 3
        assert session.get(Trial, planar).dimension is None


def test_a_3d_targets_record_carries_its_frames_and_tip_and_a_planar_one_is_unchanged():
    rng = np.random.default_rng(5)
    planar = Target(np.array([0.1234567, -0.2]), np.zeros(30), "pressure", (1e4, 0.0))
    assert target_record(planar, {"source": "pressure", "pressure_kpa": [10, 0]}) == {
        "source": "pressure", "pressure_kpa": [10, 0], "theta_markers_rad": [0.123457, -0.2]}
    assert json.loads(target_json(planar)) == {"source": "pressure",
                                               "theta_markers_rad": [0.123457, -0.2]}
    target = _target_3d(rng)
    rec = json.loads(target_json(target, {"source": "markers"}))
    assert rec["source"] == "markers" and rec["dimension"] == 3
    assert rec["theta_markers_rad"] == pytest.approx(target.theta_markers_rad, abs=1e-6)
    assert rec["tip_m"] == [0.01, -0.02, 0.28]
    assert np.max(np.abs(frames_of(rec["rotvec_markers_rad"]) - target.rotations_markers)) < 1e-6
    assert np.max(np.abs(frames_of(rec["rotvec_grid_rad"]) - target.rotations_grid)) < 1e-6


def test_stored_rotation_vectors_give_the_frames_back_at_every_angle():
    """Up to a turn of pi (an arm bent back up), where so3_log's axis from the skew part
    vanishes: the stored vectors give the frames back within 1e-6."""
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0.0, np.pi, 300), np.pi - 10.0 ** -rng.uniform(
        1, 9, 99), [0.0]])
    frames = so3_exp(axes * angles[:, None])
    back = frames_of(rotvec_json(frames))
    assert np.max(np.abs(back - frames)) < 1e-6
    assert frames_of("[null,[0.1,null,0.2]]").shape == (2, 3, 3)
    assert np.isnan(frames_of("[null,[0.1,null,0.2]]")).all()


# -- the readers ---------------------------------------------------------------------------------
def test_the_csv_of_a_3d_trial_has_its_markers_and_a_planar_ones_does_not(recorded):
    engine, planar, three, ests, target = recorded
    text = samples_csv(_public(engine, three), _samples(engine, three), M, MUSCLES)
    assert read_csv_header(text)["dimension"] == 3
    df = pd.read_csv(io.StringIO(text), comment="#")
    rot = [f"{c}_{i}" for i in range(1, M + 1) for c in ("rx", "ry", "rz")]
    pos = [f"{c}_{i}" for i in range(1, M + 1) for c in ("x", "y", "z")]
    conf = [f"confidence_{i}" for i in range(1, M + 1)]
    tgt = [f"target_{c}" for c in rot]
    assert list(df.columns[-(len(rot) + len(pos) + len(conf) + len(tgt)):]) == \
        rot + pos + conf + tgt
    first = df.iloc[0]
    frames = so3_exp(first[rot].to_numpy(float).reshape(M, 3))
    assert np.max(np.abs(frames - ests[three][0].rotations_markers)) < 1e-6
    assert np.isnan(first["x_8"]) and np.isnan(first["confidence_8"])
    assert first["z_1"] == pytest.approx(ests[three][0].points_m[0, 2], abs=1e-6)
    assert df.loc[2, rot].isna().all()  # the invalid period
    assert np.max(np.abs(so3_exp(first[tgt].to_numpy(float).reshape(M, 3))
                         - target.rotations_markers)) < 1e-6
    flat = samples_csv(_public(engine, planar), _samples(engine, planar), M, MUSCLES)
    assert "dimension" not in read_csv_header(flat)
    cols = set(pd.read_csv(io.StringIO(flat), comment="#").columns)
    assert not {"rx_1", "x_1", "confidence_1", "target_rx_1"} & cols
    assert "theta10_rad" in cols and "target_theta10_rad" in cols


def _mcap(engine, tid: int, grid) -> tuple[dict, dict, list]:
    from mcap.reader import make_reader

    with Session(engine) as session:
        started = session.get(Trial, tid).started_at
    buf = io.BytesIO()
    counts = write_trial_mcap(buf, TrialExport(trial=_public(engine, tid), started_at=started,
                                               samples=_samples(engine, tid), grid=grid))
    reader = make_reader(io.BytesIO(buf.getvalue()))
    summary = reader.get_summary()
    channels = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    markers = [json.loads(m.data) for _s, ch, m in reader.iter_messages()
               if ch.topic == "/signals3d"]
    return counts, channels, markers


def test_the_mcap_of_a_3d_trial_has_its_marker_poses_and_a_planar_ones_does_not(recorded,
                                                                                 statics):
    engine, planar, three, ests, target = recorded
    grid = statics.model.grid
    counts, channels, markers = _mcap(engine, three, grid)
    # (no frames recorded: the camera channels carry no message and are not in the file)
    assert set(channels) == {"/arm/scene", "/signals"} | set(TOPICS_3D)
    assert set(counts) == set(TOPICS) | set(TOPICS_3D)
    assert channels["/arm/markers"] == "foxglove.PosesInFrame"
    assert channels["/signals3d"] == "softarm.Markers3D"
    assert counts["/signals3d"] == 6 and counts["/arm/markers"] == 5  # not the invalid one
    assert counts["/arm/scene"] == 6  # the rod where found, the target's ghost every period
    assert markers[2]["rotvec_rad"] is None
    assert np.max(np.abs(frames_of(markers[0]["rotvec_rad"])
                         - ests[three][0].rotations_markers)) < 1e-6
    assert markers[0]["points_m"][7] is None
    assert np.max(np.abs(frames_of(markers[0]["target_rotvec_rad"])
                         - target.rotations_markers)) < 1e-6
    counts, channels, markers = _mcap(engine, planar, grid)
    assert set(channels) == {"/arm/scene", "/signals"} and set(counts) == set(TOPICS)
    assert markers == []


def test_a_poses_quaternion_is_its_frame_in_the_scene():
    rng = np.random.default_rng(1)
    for r in list(_frames(rng, 50, np.pi)) + [np.eye(3), so3_exp(np.array([np.pi, 0, 0]))]:
        want = _ROD3D_TO_WORLD @ r
        x, y, z, w = _quaternion(want)
        assert x * x + y * y + z * z + w * w == pytest.approx(1.0)
        got = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        assert np.max(np.abs(got - want)) < 1e-9


def test_playback_of_a_3d_trial_shows_its_markers_and_of_a_planar_one_as_before(recorded,
                                                                              statics):
    engine, planar, three, ests, target = recorded
    grid = statics.model.grid
    cache = PlaybackCache(SimpleNamespace(engine=engine, frames_path=lambda _d: None, viz=None))
    inst = cache.timeline(three).instant(0.05, grid)
    assert inst["k"] == 1
    assert np.max(np.abs(frames_of(inst["rotvec_markers_rad"])
                         - ests[three][0].rotations_markers)) < 1e-6
    assert inst["points_markers_m"][7] is None and inst["confidence"][7] is None
    assert np.max(np.abs(frames_of(inst["target_rotvec_markers_rad"])
                         - target.rotations_markers)) < 1e-6
    flat = cache.timeline(planar).instant(0.05, grid)
    assert set(flat) == {"trial_id", "t_s", "duration_s", "target_markers_rad", "frame",
                         "frame_t_s", "k", "sample_t_s", "theta_markers_rad", "points_m",
                         "command_kpa", "measured_kpa", "error_norm"}


def test_the_api_and_the_client_give_a_3d_trials_markers_and_a_planar_ones_as_before(tmp_path):
    from app.client import LabClient, frames_3d
    from tests.helpers.server_harness import TOKEN, LiveServer

    with LiveServer(tmp_path, twin=False, state_source="truth", sim_speed=4.0) as srv:
        planar, three, ests, target = _record(srv.lab.engine)
        got = {tid: srv.http.get(f"/api/trials/{tid}/samples").json()["samples"]
               for tid in (planar, three)}
        text = srv.http.get(f"/api/trials/{three}/samples", params={"format": "csv"}).text
        at = {tid: srv.http.get(f"/api/trials/{tid}/at", params={"t_s": 0.05}).json()
              for tid in (planar, three)}
        client = LabClient(srv.base, TOKEN)
        df = client.samples([planar, three], rig_params=False)
        df_flat = client.samples([planar], rig_params=False)
    # JSON: a 3D sample's markers beside its planar fields; a planar sample's keys as before.
    assert set(got[planar][0]) == {"k", "t_s", "error_norm", "command_kpa", "measured_kpa",
                                   "gain", "residual", "markers_found", "theta_markers_rad",
                                   "target_theta_markers_rad", "controller"}
    s = got[three][0]
    assert np.max(np.abs(frames_of(s["rotvec_markers_rad"])
                         - ests[three][0].rotations_markers)) < 1e-6
    assert s["points_markers_m"][7] is None and len(s["confidence"]) == M
    assert "rotvec_markers_rad" not in got[three][2]  # the invalid period
    assert "rx_1" in pd.read_csv(io.StringIO(text), comment="#").columns
    assert at[planar]["rotvec_markers_rad"] is None
    assert at[three]["rotvec_markers_rad"] == s["rotvec_markers_rad"]
    # The DataFrame: the CSV's columns for the 3D trial, NaN in the planar trial's rows.
    flat, solid = df[df["trial_id"] == planar], df[df["trial_id"] == three]
    assert {"rx_1", "rz_10", "x_1", "z_10", "confidence_10", "target_rx_1"} <= set(df)
    assert flat[["rx_1", "x_1", "confidence_1"]].isna().all().all()
    assert np.max(np.abs(frames_3d(solid.iloc[0]) - ests[three][0].rotations_markers)) < 1e-6
    assert np.max(np.abs(frames_3d(solid.iloc[0], "target_") - target.rotations_markers)) < 1e-6
    assert np.isnan(frames_3d(solid.iloc[2])).all()
    assert (solid["target.dimension"] == 3).all()
    # A planar trial alone: the columns it always had, none of the 3D ones.
    assert not [c for c in df_flat.columns if c.startswith(("rx_", "x_", "confidence_",
                                                             "target_rx_", "target.rotvec",
                                                             "target.dimension"))]
    assert "theta10_rad" in df_flat and "target_theta10_rad" in df_flat
