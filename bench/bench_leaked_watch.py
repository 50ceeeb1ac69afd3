"""N servers started and stopped in one process (as the test suite does), then: how many
loop-watch threads remain, how late a 1 ms sleep wakes, and how long two servers on one
PostgreSQL database take for their first start_trial (test_two_rigs' steps). Issue 38's stop:
the watch thread outlived its server until 1860649.

    .venv/bin/python bench/bench_leaked_watch.py REPO_ROOT N PG_ADMIN_URL

REPO_ROOT: a checkout (a worktree of an older commit measures the leak); PG_ADMIN_URL: what
`.ci/pg-throwaway start` prints.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path


def main() -> None:
    if len(sys.argv) != 4:
        raise SystemExit("usage: bench_leaked_watch.py REPO_ROOT N PG_ADMIN_URL")
    root, n, admin_url = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    sys.path.insert(0, root)
    os.chdir(root)
    import numpy as np
    import sqlalchemy as sa

    from tests.helpers.server_harness import LiveServer

    t0 = time.monotonic()
    for _ in range(n):
        with LiveServer(Path(tempfile.mkdtemp()), twin=False, state_source="truth"):
            pass
    time.sleep(0.5)  # the last server's watch ends within a look (20 ms)
    watch = sum(t.name == "softarm-loop-watch" for t in threading.enumerate())
    late = []
    for _ in range(500):
        a = time.perf_counter()
        time.sleep(0.001)
        late.append(time.perf_counter() - a - 0.001)
    ms = np.array(late) * 1e3
    print(f"{n} servers in {time.monotonic() - t0:.0f} s: {watch} watch threads left, "
          f"{threading.active_count()} threads; 1 ms sleep late p50 {np.median(ms):.2f} ms, "
          f"p99 {np.percentile(ms, 99):.2f} ms, max {ms.max():.1f} ms", flush=True)
    name = f"softarm_test_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    tmp = Path(tempfile.mkdtemp())
    try:
        with LiveServer(tmp, db_url=url, rig_name="rig-a") as a, \
                LiveServer(tmp, db_url=url, rig_name="rig-b") as b:
            t1 = time.monotonic()
            a.start_trial(name="on-a", target={"from_pressure_kpa": [5, 0]}, timeout_s=0.5)
            t2 = time.monotonic()
            b.start_trial(name="on-b", target={"from_pressure_kpa": [5, 0]}, timeout_s=0.5)
            print(f"start_trial a {t2 - t1:.2f} s, b {time.monotonic() - t2:.2f} s", flush=True)
    finally:
        with admin.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


if __name__ == "__main__":
    main()
