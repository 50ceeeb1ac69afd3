"""Records: migrations up and down on an empty database; a server killed mid-trial leaves the
trial ``interrupted`` with the samples it had written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import sqlalchemy as sa
from server_harness import AUTH, TOKEN, LiveServer, free_port, wait_for

from app.db import mark_interrupted, open_database, run_migrations

TABLES = {"rig_configs", "trials", "samples", "named_targets"}


def _head() -> str:
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    from app.db import MIGRATIONS_DIR

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return ScriptDirectory.from_config(cfg).get_current_head()


def test_migrations_upgrade_and_downgrade_an_empty_database(tmp_path):
    url = f"sqlite:///{tmp_path / 'm.db'}"
    run_migrations(url)
    engine = sa.create_engine(url)
    insp = sa.inspect(engine)
    assert TABLES <= set(insp.get_table_names())
    assert {c["name"] for c in insp.get_columns("samples")} >= {
        "trial_id", "k", "t_s", "error_norm", "command1_pa", "measured1_pa", "theta_markers_json"}
    with engine.connect() as c:
        assert c.execute(sa.text("select version_num from alembic_version")).scalar() == _head()
    assert _head() == "0002"  # this round's shared columns
    assert {c["name"] for c in insp.get_columns("trials")} >= {
        "tags_json", "note", "rig_name", "frames_dir"}
    run_migrations(url, "0001", downgrade=True)
    assert "rig_name" not in {c["name"] for c in
                              sa.inspect(sa.create_engine(url)).get_columns("trials")}
    run_migrations(url, "base", downgrade=True)
    assert not TABLES & set(sa.inspect(sa.create_engine(url)).get_table_names())
    run_migrations(url)  # and up again
    assert TABLES <= set(sa.inspect(sa.create_engine(url)).get_table_names())


def test_wal_mode_and_interrupted_marking(tmp_path):
    engine = open_database(f"sqlite:///{tmp_path / 'w.db'}")
    with engine.connect() as c:
        assert c.execute(sa.text("pragma journal_mode")).scalar() == "wal"
    assert mark_interrupted(engine) == 0


def test_restart_after_a_kill_mid_trial_leaves_it_interrupted_with_its_samples(tmp_path):
    db = tmp_path / "kill.db"
    port = free_port()
    env = dict(os.environ, SOFTARM_TOKEN=TOKEN, SOFTARM_STATE_SOURCE="truth",
               SOFTARM_FLUSH_S="0.2", SOFTARM_SIM_SPEED="2")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--db", str(db), "--port", str(port),
         "--no-viser"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    try:
        def up():
            try:
                return httpx.get(f"{base}/api/health", timeout=1).json()["status"] == "ok"
            except httpx.HTTPError:
                return False
        wait_for(up, 30.0, 0.1, "subprocess server")
        with httpx.Client(base_url=base, headers=AUTH, timeout=5) as http:
            r = http.post("/api/trials", json={"name": "doomed", "timeout_s": 600,
                                               "target": {"from_pressure_kpa": [30, 0]}})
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
    on_disk = sa.create_engine(f"sqlite:///{db}")
    with on_disk.connect() as c:
        n = c.execute(sa.text("select count(*) from samples where trial_id = :t"),
                      {"t": tid}).scalar()
        status = c.execute(sa.text("select status from trials where id = :t"),
                           {"t": tid}).scalar()
    assert status == "running" and n >= 10

    with LiveServer(tmp_path, db=db) as srv:
        t = srv.trial(tid)
        assert t["status"] == "interrupted" and "stopped" in t["reason"]
        assert t["samples_count"] == n
        assert t["ended_at"] is not None
        assert srv.anon.get("/api/health").json()["interrupted_at_start"] == 1
        rows = srv.http.get(f"/api/trials/{tid}/samples", params={"format": "csv"}).text
        assert len([r for r in rows.strip().splitlines() if not r.startswith("#")]) == n + 1
        # A new trial runs normally on the same database.
        new = srv.start_trial(target={"from_pressure_kpa": [5, 0]}, timeout_s=30)
        assert new > tid
