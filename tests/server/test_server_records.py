"""Records, on SQLite and on PostgreSQL (the ``db_url`` fixture, tests/conftest.py): migrations
up and down; one database shared by several rigs (rig names, the list filter, a restart that
touches only its own rig's trials); a server killed mid-trial leaves the trial ``interrupted``
with the samples it had written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from datetime import datetime

import httpx
import pytest
import sqlalchemy as sa
from alembic.config import Config
from alembic.script import ScriptDirectory

from app.server.records.db import MIGRATIONS_DIR, mark_interrupted, open_database, run_migrations
from tests.helpers.server_harness import AUTH, TOKEN, LiveServer, free_port, wait_for

TABLES = {"rig_configs", "trials", "samples", "named_targets"}


def _head() -> str:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return ScriptDirectory.from_config(cfg).get_current_head()


def _version(engine) -> str:
    with engine.connect() as c:
        return c.execute(sa.text("select version_num from alembic_version")).scalar()


def test_migrations_upgrade_and_downgrade_an_empty_database(db_url):
    run_migrations(db_url)
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    insp = sa.inspect(engine)
    assert TABLES <= set(insp.get_table_names())
    assert {c["name"] for c in insp.get_columns("samples")} >= {
        "trial_id", "k", "t_s", "error_norm", "command_pa_json", "measured_pa_json", "gain_json",
        "theta_markers_json"}
    assert {c["name"] for c in insp.get_columns("trials")} >= {"rig_name", "tags_json", "note",
                                                                "frames_dir",
                                                                "final_pressure_pa_json"}
    assert _version(engine) == _head()
    run_migrations(db_url, "base", downgrade=True)
    assert not TABLES & set(sa.inspect(engine).get_table_names())
    run_migrations(db_url)  # and up again
    assert TABLES <= set(sa.inspect(engine).get_table_names())
    engine.dispose()


def test_migration_0002_names_existing_trials_by_their_rig_and_goes_back_down(db_url):
    run_migrations(db_url, "0001")
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with engine.begin() as c:
        c.execute(sa.text(
            "insert into rig_configs (name, kind, digest, params_json, created_at) "
            "values ('bench-arm', 'sim', 'd1', '{}', CURRENT_TIMESTAMP)"))
        rc = c.execute(sa.text("select id from rig_configs")).scalar()
        c.execute(sa.text(
            "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
            "controller_json, rig_config_id) values ('old', 'converged', CURRENT_TIMESTAMP, "
            "10, 0.5, '{}', '{}', :rc)"), {"rc": rc})
    run_migrations(db_url, "0002")
    with engine.connect() as c:
        assert c.execute(sa.text("select rig_name from trials")).scalar() == "bench-arm"
    run_migrations(db_url, "0001", downgrade=True)
    assert "rig_name" not in {c["name"] for c in sa.inspect(engine).get_columns("trials")}
    with engine.connect() as c:  # the row itself survives the downgrade
        assert c.execute(sa.text("select name from trials")).scalar() == "old"
    engine.dispose()


def test_servers_starting_together_migrate_once(db_url):
    if db_url.startswith("sqlite"):
        pytest.skip("one SQLite file belongs to one server; the lock is PostgreSQL's")
    # Processes, as real servers are (Alembic's context is one per process, not per thread).
    code = ("import sys; from app.server.records.db import open_database; "
            "open_database(sys.argv[1]).dispose()")
    procs = [subprocess.Popen([sys.executable, "-c", code, db_url], stderr=subprocess.PIPE)
             for _ in range(3)]
    failures = [p.stderr.read().decode()[-500:] for p in procs if p.wait(60) != 0]
    assert failures == []
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    assert _version(engine) == _head()
    engine.dispose()


def _running_trial(engine, rig_name: str | None) -> int:
    with engine.begin() as c:
        return c.execute(sa.text(
            "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
            "controller_json, rig_name) values ('t', 'running', CURRENT_TIMESTAMP, 10, 0.5, "
            "'{}', '{}', :r) returning id"), {"r": rig_name}).scalar()


def test_a_restart_interrupts_only_its_own_rigs_trials(db_url):
    engine = open_database(db_url)
    if db_url.startswith("sqlite"):
        with engine.connect() as c:
            assert c.execute(sa.text("pragma journal_mode")).scalar() == "wal"
    assert mark_interrupted(engine, "rig-a") == 0
    mine, other, legacy = (_running_trial(engine, n) for n in ("rig-a", "rig-b", None))
    assert mark_interrupted(engine, "rig-a") == 2
    with engine.connect() as c:
        status = dict(c.execute(sa.text("select id, status from trials")).all())
    assert status == {mine: "interrupted", other: "running", legacy: "interrupted"}
    engine.dispose()


def test_two_rigs_share_one_database_and_the_list_filters_by_rig(db_url, tmp_path):
    with LiveServer(tmp_path, db_url=db_url, rig_name="rig-a") as a, \
            LiveServer(tmp_path, db_url=db_url, rig_name="rig-b") as b:
        ta = a.start_trial(name="on-a", target={"from_pressure_kpa": [5, 0]}, timeout_s=0.5)
        tb = b.start_trial(name="on-b", target={"from_pressure_kpa": [5, 0]}, timeout_s=0.5)
        a.wait_trial_end(ta)
        b.wait_trial_end(tb)
        assert a.http.get("/api/health").json()["rig_name"] == "rig-a"
        # Either server reads the whole database; ?rig= keeps one rig's trials.
        both = {t["id"]: t["rig_name"] for t in b.http.get("/api/trials").json()}
        assert both == {ta: "rig-a", tb: "rig-b"}
        only_a = a.http.get("/api/trials", params={"rig": "rig-a"}).json()
        assert [t["id"] for t in only_a] == [ta]
        assert b.http.get("/api/trials", params={"rig": "rig-c"}).json() == []
        r = a.http.get("/api/trials", params={"rig": ""})
        assert r.status_code == 422 and "rig" in r.text
        from app.client import LabClient

        client = LabClient(a.base, TOKEN)
        assert [t["id"] for t in client.trials(rig="rig-b")] == [tb]
        assert b.trial(ta)["samples_count"] > 0


def _server(db_url: str, port: int) -> subprocess.Popen:
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, SOFTARM_STATE_SOURCE="truth",
               SOFTARM_FLUSH_S="0.2", SOFTARM_SIM_SPEED="2")
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--db-url", db_url, "--port", str(port),
         "--no-viser"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_restart_after_a_kill_mid_trial_leaves_it_interrupted_with_its_samples(db_url, tmp_path):
    port = free_port()
    proc = _server(db_url, port)
    base = f"http://127.0.0.1:{port}"
    try:
        def up():
            if proc.poll() is not None:
                raise AssertionError(proc.stderr.read().decode())
            try:
                return httpx.get(f"{base}/api/health", timeout=1).json()["status"] == "ok"
            except httpx.HTTPError:
                return False
        wait_for(up, 30.0, 0.1, "subprocess server")
        with httpx.Client(base_url=base, headers=AUTH, timeout=5) as http:
            # A stop error no noisy estimate reaches: the trial must still be running at the
            # kill (the twin now converges at 30 kPa in ~1 s of sim time).
            r = http.post("/api/trials", json={"name": "doomed", "timeout_s": 600,
                                               "target": {"from_pressure_kpa": [30, 0]},
                                               "controller": {"stop_error": 1e-6}})
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            wait_for(lambda: http.get(f"/api/trials/{tid}").json()["samples_count"] >= 10,
                     20.0, 0.1, "samples on disk")
            time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    on_disk = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with on_disk.connect() as c:
        n = c.execute(sa.text("select count(*) from samples where trial_id = :t"),
                      {"t": tid}).scalar()
        status, rig_name = c.execute(sa.text("select status, rig_name from trials where id = :t"),
                                     {"t": tid}).one()
    on_disk.dispose()
    assert status == "running" and n >= 10 and rig_name == "sim"

    with LiveServer(tmp_path, db_url=db_url) as srv:
        t = srv.trial(tid)
        assert t["status"] == "interrupted" and "stopped" in t["reason"]
        assert t["samples_count"] == n
        # Its end is its last sample's time (loop time from its start), not the restart's.
        last_t = srv.http.get(f"/api/trials/{tid}/samples").json()["samples"][-1]["t_s"]
        span = (datetime.fromisoformat(t["ended_at"]) - datetime.fromisoformat(t["started_at"]))
        assert span.total_seconds() == pytest.approx(last_t, abs=1e-3)
        assert srv.anon.get("/api/health").json()["interrupted_at_start"] == 1
        rows = srv.http.get(f"/api/trials/{tid}/samples", params={"format": "csv"}).text
        assert len([r for r in rows.strip().splitlines() if not r.startswith("#")]) == n + 1
        # A new trial runs normally on the same database.
        new = srv.start_trial(target={"from_pressure_kpa": [5, 0]}, timeout_s=30)
        assert new > tid


@pytest.mark.parametrize("url, says", [
    ("mysql://lab@db/softarm", "driver 'mysql' is not supported"),
    ("postgresql://lab@db/softarm", "driver 'postgresql' is not supported"),
    ("not a url", "is not a SQLAlchemy URL"),
])
def test_an_unsupported_database_url_is_a_one_line_cli_error(url, says, capsys):
    from app.cli import main

    assert main(["serve", "--db-url", url, "--no-viser"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and says in err


def test_an_unreachable_database_says_so_without_the_password(tmp_path):
    url = f"postgresql+psycopg://lab:s3cret@/softarm?host={tmp_path}&port=5999"
    with pytest.raises(ValueError, match="cannot open database") as info:
        open_database(url)
    assert "s3cret" not in str(info.value) and "***" in str(info.value)


def test_servers_racing_to_store_the_same_rig_config_share_one_row(db_url):
    """Two servers with identical rigs both find no row and both insert: the second insert
    loses on the unique digest, and it answers with the winner's row."""
    import hashlib

    from sqlalchemy import event
    from sqlmodel import Session

    from app.server.records.db import store_rig_config

    engine = open_database(db_url)
    text = '{"rig": "same"}'
    digest = hashlib.sha256(text.encode()).hexdigest()
    other = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    raced = []

    def the_other_server_wins(_session):
        if not raced:
            raced.append(True)
            with other.begin() as c:
                c.execute(sa.text("insert into rig_configs (name, kind, digest, params_json, "
                                  "created_at) values ('winner', 'sim', :d, :p, "
                                  "CURRENT_TIMESTAMP)"), {"d": digest, "p": text})

    event.listen(Session, "before_commit", the_other_server_wins)
    try:
        rid = store_rig_config(engine, "loser", "sim", text)
    finally:
        event.remove(Session, "before_commit", the_other_server_wins)
    assert raced
    with engine.connect() as c:
        rows = c.execute(sa.text("select id, name from rig_configs")).all()
    assert rows == [(rid, "winner")]
    assert store_rig_config(engine, "again", "sim", text) == rid
    other.dispose()
    engine.dispose()


# -- migration 0003: pressure vectors --------------------------------------------------------
# Awkward floats (no short decimal form) so a lossy conversion would show.
_P = (1e4 / 3, 12345.678901234567, 0.1, 29999.999999999996)


def _db_at_0002_with_records(db_url: str):
    """A database made at revision 0002 holding two finished trials (one with final
    pressures, one without) and their samples, one sample with no reading."""
    run_migrations(db_url, "0002")
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with engine.begin() as c:
        c.execute(sa.text(
            "insert into rig_configs (name, kind, digest, params_json, created_at) "
            "values ('sim', 'sim', 'd0002', '{}', CURRENT_TIMESTAMP)"))
        rc = c.execute(sa.text("select id from rig_configs")).scalar()
        ids = []
        for name, final in (("kept", (_P[0], _P[1])), ("no-final", (None, None))):
            ids.append(c.execute(sa.text(
                "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
                "controller_json, rig_config_id, rig_name, final_error, final_pressure1_pa, "
                "final_pressure2_pa) values (:n, 'converged', CURRENT_TIMESTAMP, 10, 0.5, "
                "'{\"source\":\"pressure\",\"pressure_kpa\":[10,0]}', '{}', :rc, 'sim', 0.1, "
                ":f1, :f2) returning id"), {"n": name, "rc": rc, "f1": final[0],
                                            "f2": final[1]}).scalar())
        rows = [(ids[0], 1, _P[0], _P[1], _P[2], _P[3]), (ids[0], 2, 0.0, 30000.0, None, None),
                (ids[1], 1, 5000.0, 0.0, 4999.5, 0.25)]
        for tid, k, c1, c2, m1, m2 in rows:
            c.execute(sa.text(
                "insert into samples (trial_id, k, t_s, error_norm, command1_pa, command2_pa, "
                "measured1_pa, measured2_pa, residual, markers_found, theta_markers_json) "
                "values (:t, :k, :ts, 0.5, :c1, :c2, :m1, :m2, 0.01, 10, '[0.1,0.2]')"),
                {"t": tid, "k": k, "ts": k / 30, "c1": c1, "c2": c2, "m1": m1, "m2": m2})
    return engine, ids, rows


def test_migration_0003_keeps_every_pressure_of_existing_records_and_goes_back_down(db_url):
    import json

    engine, (kept, no_final), rows = _db_at_0002_with_records(db_url)
    run_migrations(db_url, "0003")
    cols = {c["name"] for c in sa.inspect(engine).get_columns("samples")}
    assert {"command_pa_json", "measured_pa_json", "gain_json"} <= cols
    assert not {"command1_pa", "command2_pa", "measured1_pa", "measured2_pa"} & cols
    assert not {"final_pressure1_pa", "final_pressure2_pa"} & {
        c["name"] for c in sa.inspect(engine).get_columns("trials")}
    with engine.connect() as c:
        samples = c.execute(sa.text(
            "select trial_id, k, command_pa_json, measured_pa_json, gain_json from samples "
            "order by trial_id, k")).all()
        trials = dict(c.execute(sa.text("select id, final_pressure_pa_json from trials")).all())
    assert len(samples) == len(rows)
    for (tid, k, command, measured, gain), (tid0, k0, c1, c2, m1, m2) in zip(
            samples, rows, strict=True):
        assert (tid, k) == (tid0, k0)
        assert json.loads(command) == [c1, c2]  # every digit: floats compare exactly
        assert (None if measured is None else json.loads(measured)) == (
            None if m1 is None else [m1, m2])
        assert gain is None
    assert json.loads(trials[kept]) == [_P[0], _P[1]] and trials[no_final] is None
    run_migrations(db_url, "0002", downgrade=True)
    with engine.connect() as c:
        back = c.execute(sa.text(
            "select trial_id, k, command1_pa, command2_pa, measured1_pa, measured2_pa "
            "from samples order by trial_id, k")).all()
        finals = dict((r[0], (r[1], r[2])) for r in c.execute(sa.text(
            "select id, final_pressure1_pa, final_pressure2_pa from trials")).all())
    assert [tuple(r) for r in back] == rows
    assert finals == {kept: (_P[0], _P[1]), no_final: (None, None)}
    engine.dispose()


def test_the_server_shows_trials_recorded_before_0003(db_url, tmp_path):
    engine, (kept, _), rows = _db_at_0002_with_records(db_url)
    engine.dispose()
    with LiveServer(tmp_path, db_url=db_url) as srv:
        t = srv.trial(kept)
        assert t["final_pressure_kpa"] == [round(_P[0] * 1e-3, 4), round(_P[1] * 1e-3, 4)]
        samples = srv.http.get(f"/api/trials/{kept}/samples").json()["samples"]
        assert [s["command_kpa"] for s in samples] == [
            [round(r[2] * 1e-3, 4), round(r[3] * 1e-3, 4)] for r in rows[:2]]
        assert samples[1]["measured_kpa"] == [None, None]
        csv = srv.http.get(f"/api/trials/{kept}/samples", params={"format": "csv"}).text
        header = [line for line in csv.splitlines() if not line.startswith("#")][0]
        assert header.startswith("k,t_s,error_norm,command1_kpa,command2_kpa,measured1_kpa,"
                                 "measured2_kpa,residual")


def test_downgrade_below_0003_refuses_while_a_record_holds_more_than_two_pressures(db_url):
    run_migrations(db_url)
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with engine.begin() as c:
        tid = c.execute(sa.text(
            "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
            "controller_json, final_pressure_pa_json) values ('four', 'converged', "
            "CURRENT_TIMESTAMP, 10, 0.5, '{}', '{}', '[1.0,2.0,3.0,4.0]') returning id"
        )).scalar()
        c.execute(sa.text(
            "insert into samples (trial_id, k, t_s, command_pa_json, markers_found) "
            "values (:t, 1, 0.0, '[1.0,2.0,3.0,4.0]', 10)"), {"t": tid})
    with pytest.raises(RuntimeError, match="1 samples and 1 trials hold more than two"):
        run_migrations(db_url, "0002", downgrade=True)
    # The refused step changed nothing: the records are all there. PostgreSQL rolls the whole
    # downgrade back (transactional DDL); SQLite keeps the steps above the refused one (0004's
    # reach column, advice measured after each start, is dropped).
    assert _version(engine) == (_head() if engine.dialect.name == "postgresql" else "0003")
    with engine.connect() as c:
        assert c.execute(sa.text("select command_pa_json from samples")).scalar() \
            == "[1.0,2.0,3.0,4.0]"
    engine.dispose()


def test_downgrade_below_0003_keeps_one_muscle_records_with_a_zero_second_command(db_url):
    run_migrations(db_url)
    engine = sa.create_engine(db_url, poolclass=sa.pool.NullPool)
    with engine.begin() as c:
        tid = c.execute(sa.text(
            "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
            "controller_json, final_pressure_pa_json) values ('one', 'converged', "
            "CURRENT_TIMESTAMP, 10, 0.5, '{}', '{}', '[1234.5]') returning id")).scalar()
        c.execute(sa.text(
            "insert into samples (trial_id, k, t_s, command_pa_json, measured_pa_json, "
            "markers_found) values (:t, 1, 0.0, '[1234.5]', '[1200.25]', 10)"), {"t": tid})
    run_migrations(db_url, "0002", downgrade=True)
    with engine.connect() as c:
        assert tuple(c.execute(sa.text(
            "select command1_pa, command2_pa, measured1_pa, measured2_pa from samples")).one()) \
            == (1234.5, 0.0, 1200.25, None)
        assert tuple(c.execute(sa.text(
            "select final_pressure1_pa, final_pressure2_pa from trials")).one()) == (1234.5, 0.0)
    engine.dispose()


def test_a_trial_end_is_announced_only_once_its_record_is_written(tmp_path):
    """The runner announces a trial's end from the recorder's ``after`` callback: whoever
    rereads the records on that announcement (the dashboard's history) sees the end."""
    from sqlmodel import Session

    from app.server.records.db import Trial, open_database
    from app.server.records.recorder import Recorder

    engine = open_database(f"sqlite:///{tmp_path / 'lab.db'}")
    with Session(engine) as session:
        trial = Trial(name="t", status="running", timeout_s=5.0, hold_s=0.5, target_json="{}",
                      controller_json="{}")
        session.add(trial)
        session.commit()
        tid = trial.id
    seen: list[str] = []

    def reread() -> None:
        with Session(engine) as session:
            seen.append(session.get(Trial, tid).status)

    recorder = Recorder(engine, flush_s=5.0)  # a long flush: only the end may write it
    recorder.start()
    recorder.end_trial(tid, {"status": "converged"}, after=reread)
    assert recorder.flush()
    recorder.stop()
    engine.dispose()
    assert seen == ["converged"]
