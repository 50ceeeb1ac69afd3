"""Shared fixtures: the default sim rig and its statics."""

from __future__ import annotations

import os

import pytest

from core.params import load_rig
from core.statics import StaticsSolver


@pytest.fixture(scope="session")
def rig():
    return load_rig()


@pytest.fixture(scope="session")
def statics(rig):
    return StaticsSolver(rig)


# -- database backends: the records tests run on SQLite and, given a server, on PostgreSQL ----
# SOFTARM_TEST_PG_URL names a PostgreSQL server (an admin URL, e.g. the one `.ci/pg-throwaway
# start` prints); each test gets a fresh database on it, dropped afterwards. Without it the
# PostgreSQL half is skipped, unless SOFTARM_REQUIRE_POSTGRES=1 (CI), where it fails.

def _pg_database(admin_url: str, name: str):
    import sqlalchemy as sa

    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(admin_url).set(database=name)
    return admin, url.render_as_string(hide_password=False)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """A fresh, empty database URL on each backend."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'records.db'}"
        return
    import os
    import uuid

    admin_url = os.environ.get("SOFTARM_TEST_PG_URL")
    if not admin_url:
        if os.environ.get("SOFTARM_REQUIRE_POSTGRES") == "1":
            pytest.fail("SOFTARM_REQUIRE_POSTGRES=1 but SOFTARM_TEST_PG_URL is not set")
        pytest.skip("no PostgreSQL server (set SOFTARM_TEST_PG_URL; .ci/run starts one)")
    import sqlalchemy as sa

    name = f"softarm_test_{uuid.uuid4().hex[:12]}"
    admin, url = _pg_database(admin_url, name)
    try:
        yield url
    finally:
        with admin.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


# The servers the tests start leave the collector's scans alone (settings.gc_freeze): a frozen
# heap is never collected, and one test process starts hundreds of servers, each of whose
# objects would stay frozen after it stopped. test_server_priority asks for it explicitly.
os.environ.setdefault("SOFTARM_GC_FREEZE", "false")
