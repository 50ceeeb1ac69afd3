"""Migration 0003 (pressure vectors) on a database of realistic size: how long the upgrade from
0002 takes, on SQLite and (given ``--pg ADMIN_URL``, e.g. the URL `.ci/pg-throwaway start`
prints) on PostgreSQL.

    .venv/bin/python bench/bench_migration.py [--trials 100] [--samples 1800] [--pg URL]

The database is made at revision 0002 with ``--trials`` finished trials of ``--samples`` samples
each (1800 = a 60 s trial at 30 Hz), then upgraded to 0003; the rows are checked to be all
there afterwards.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
import uuid
from pathlib import Path

import sqlalchemy as sa

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.server.records.db import run_migrations  # noqa: E402


def fill(url: str, trials: int, samples: int) -> None:
    run_migrations(url, "0002")
    rng = random.Random(0)
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    with engine.begin() as c:
        for t in range(trials):
            tid = c.execute(sa.text(
                "insert into trials (name, status, started_at, timeout_s, hold_s, target_json, "
                "controller_json, final_pressure1_pa, final_pressure2_pa) values (:n, "
                "'converged', CURRENT_TIMESTAMP, 60, 0.5, '{}', '{}', :a, :b) returning id"),
                {"n": f"t{t}", "a": rng.uniform(0, 3e4), "b": rng.uniform(0, 3e4)}).scalar()
            c.execute(sa.text(
                "insert into samples (trial_id, k, t_s, error_norm, command1_pa, command2_pa, "
                "measured1_pa, measured2_pa, residual, markers_found, theta_markers_json) "
                "values (:t, :k, :ts, 0.1, :c1, :c2, :m1, :m2, 0.01, 10, '[0.1]')"),
                [{"t": tid, "k": k, "ts": k / 30, "c1": rng.uniform(0, 3e4),
                  "c2": rng.uniform(0, 3e4), "m1": rng.uniform(0, 3e4),
                  "m2": rng.uniform(0, 3e4)} for k in range(samples)])
    engine.dispose()


def measure(url: str, label: str, trials: int, samples: int) -> None:
    t0 = time.perf_counter()
    fill(url, trials, samples)
    filled = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_migrations(url, "0003")
    upgrade = time.perf_counter() - t0
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    with engine.connect() as c:
        n = c.execute(sa.text("select count(*) from samples where command_pa_json is not null"
                              )).scalar()
    engine.dispose()
    assert n == trials * samples, (n, trials * samples)
    print(f"{label}: {trials} trials x {samples} samples = {n} rows; filled in {filled:.1f} s, "
          f"upgrade 0002 -> 0003 {upgrade:.2f} s ({upgrade / n * 1e6:.1f} us a sample)")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--samples", type=int, default=1800)
    ap.add_argument("--pg", help="a PostgreSQL admin URL (a scratch database is made on it)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        measure(f"sqlite:///{d}/bench.db", "SQLite", args.trials, args.samples)
    if args.pg:
        name = f"softarm_bench_{uuid.uuid4().hex[:8]}"
        admin = sa.create_engine(args.pg, isolation_level="AUTOCOMMIT")
        with admin.connect() as c:
            c.execute(sa.text(f'CREATE DATABASE "{name}"'))
        try:
            url = sa.engine.make_url(args.pg).set(database=name)
            measure(url.render_as_string(hide_password=False), "PostgreSQL", args.trials,
                    args.samples)
        finally:
            with admin.connect() as c:
                c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            admin.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main())
