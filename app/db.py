"""Trial records: SQLModel tables, the engine, and Alembic at start.

The schema changes only through ``migrations/`` (Alembic, batch mode for SQLite); ``open_database``
applies ``upgrade head`` before anything else touches the database. Pressures are stored in Pa
(SI inside); the API converts to kPa at its edge. The SQL is kept portable (no SQLite-only
types), so the URL may point at PostgreSQL.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

from sqlalchemy import Column, Text, event, update
from sqlalchemy.engine import Engine
from sqlmodel import Field, Session, SQLModel, create_engine

from app.resources import migrations_dir

__all__ = [
    "RigConfig",
    "Trial",
    "Sample",
    "NamedTarget",
    "utcnow",
    "iso",
    "open_database",
    "run_migrations",
    "mark_interrupted",
    "MIGRATIONS_DIR",
]

MIGRATIONS_DIR = migrations_dir()  # top-level migrations/, or the wheel's package data


def utcnow() -> datetime:
    """Now, aware, in UTC (every stored time is UTC)."""
    return datetime.now(UTC)


def iso(t: datetime | None) -> str | None:
    if t is None:
        return None
    t = t.replace(tzinfo=UTC) if t.utcoffset() is None else t.astimezone(UTC)
    return t.isoformat().replace("+00:00", "Z")


class RigConfig(SQLModel, table=True):
    """A rig's full parameter set, stored once per distinct content (``digest``)."""

    __tablename__ = "rig_configs"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=200)
    kind: str = Field(max_length=20)
    digest: str = Field(max_length=64, unique=True, index=True)
    params_json: str = Field(sa_column=Column(Text, nullable=False))
    created_at: datetime = Field(default_factory=utcnow)


class Trial(SQLModel, table=True):
    """One closed-loop run toward a target."""

    __tablename__ = "trials"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=200, index=True)
    status: str = Field(max_length=20, index=True)
    reason: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    started_at: datetime = Field(default_factory=utcnow, index=True)
    ended_at: datetime | None = None
    timeout_s: float
    hold_s: float
    time_to_converge_s: float | None = None
    final_error: float | None = None
    final_pressure1_pa: float | None = None
    final_pressure2_pa: float | None = None
    target_json: str = Field(sa_column=Column(Text, nullable=False))
    controller_json: str = Field(sa_column=Column(Text, nullable=False))
    rig_config_id: int | None = Field(default=None, foreign_key="rig_configs.id")
    # Migration 0002: run metadata, the rig's name (one database, many rigs), frames on disk.
    tags_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    note: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    rig_name: str | None = Field(default=None, max_length=200, index=True)
    frames_dir: str | None = Field(default=None, sa_column=Column(Text, nullable=True))


class Sample(SQLModel, table=True):
    """One loop period of a trial. ``t_s`` counts from the trial's start (loop time)."""

    __tablename__ = "samples"
    id: int | None = Field(default=None, primary_key=True)
    trial_id: int = Field(foreign_key="trials.id", index=True)
    k: int
    t_s: float
    error_norm: float | None = None
    command1_pa: float
    command2_pa: float
    measured1_pa: float | None = None
    measured2_pa: float | None = None
    residual: float | None = None
    markers_found: int
    theta_markers_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))


class NamedTarget(SQLModel, table=True):
    """A target shape saved under a name (resolved to marker angles when saved)."""

    __tablename__ = "named_targets"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=100, unique=True, index=True)
    source: str = Field(max_length=20)
    theta_markers_json: str = Field(sa_column=Column(Text, nullable=False))
    pressure_kpa_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    created_at: datetime = Field(default_factory=utcnow)


def run_migrations(url: str, revision: str = "head", *, downgrade: bool = False) -> None:
    """``alembic upgrade head`` (or a downgrade) on ``url``, programmatically."""
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    if downgrade:
        command.downgrade(cfg, revision)
    else:
        command.upgrade(cfg, revision)


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=5000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


def open_database(url: str) -> Engine:
    """Migrate to head and return an engine (SQLite: WAL, busy timeout, foreign keys)."""
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if str(path) not in ("", ":memory:"):
            path.parent.mkdir(parents=True, exist_ok=True)
    run_migrations(url)
    kwargs: dict = {}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"check_same_thread": False}
    engine = create_engine(url, **kwargs)
    if url.startswith("sqlite"):
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def mark_interrupted(engine: Engine) -> int:
    """Trials left ``running`` by a previous process become ``interrupted``; returns how many."""
    with Session(engine) as session:
        result = session.exec(  # type: ignore[call-overload]
            update(Trial)
            .where(Trial.status == "running")
            .values(status="interrupted", reason="server stopped while the trial ran",
                    ended_at=utcnow())
        )
        session.commit()
        return int(result.rowcount or 0)


def dumps(value) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False)
