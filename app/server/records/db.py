"""Trial records: SQLModel tables, the engine, and Alembic at start.

The schema changes only through ``migrations/`` (Alembic, batch mode for SQLite); ``open_database``
applies ``upgrade head`` before anything else touches the database. Pressures are stored in Pa
(SI inside); the API converts to kPa at its edge. The SQL is kept portable (no SQLite-only
types): SQLite is the embedded default, and a ``postgresql+psycopg://`` URL puts the records of
one or many rigs in one PostgreSQL database (each trial carries its ``rig_name``). Large blobs
(replays, camera frames) stay on the rig's disk; the records only name them.

Pressure vectors (one entry per muscle, channel order: a rig has 1..8) are stored as JSON arrays
of Pa in text columns (migration 0003): ``samples.command_pa_json``/``measured_pa_json``,
``trials.final_pressure_pa_json``; ``samples.gain_json`` is the QP's gain that period. A
non-finite entry is stored as null. ``vector_json``/``vector_of`` write and read them.

A 3D rig's samples (issue 38, migration 0009) add their markers' frames, centres and
confidences, and a 3D target's record its frames and tip: app/server/records/three_d.py.
"""

from __future__ import annotations

import hashlib
import json
import math
from datetime import UTC, datetime, timedelta
from pathlib import Path

from sqlalchemy import Column, ForeignKey, Index, Integer, Text, event, func, or_
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, IntegrityError, OperationalError
from sqlmodel import Field, Session, SQLModel, create_engine, select

from app.server.resources import make_private_dir, migrations_dir

__all__ = [
    "RigConfig",
    "Trial",
    "Sample",
    "NamedTarget",
    "QueueItem",
    "utcnow",
    "iso",
    "open_database",
    "check_database_url",
    "display_url",
    "run_migrations",
    "mark_interrupted",
    "probe_writable",
    "RecordsUnwritable",
    "store_rig_config",
    "MIGRATIONS_DIR",
    "vector_json",
    "vector_of",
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
    # Migration 0003: the last commanded pressures, a JSON array of Pa (one per muscle).
    final_pressure_pa_json: str | None = Field(default=None,
                                               sa_column=Column(Text, nullable=True))
    target_json: str = Field(sa_column=Column(Text, nullable=False))
    controller_json: str = Field(sa_column=Column(Text, nullable=False))
    rig_config_id: int | None = Field(default=None, foreign_key="rig_configs.id")
    # Migration 0002: run metadata, the rig's name (one database, many rigs), frames on disk.
    tags_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    note: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    rig_name: str | None = Field(default=None, max_length=200, index=True)
    frames_dir: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    # Migration 0004: the target's reach (app.server.services.service.target_reach), measured once
    # the trial
    # has started; null while the nearest-shape search runs and for older trials.
    reach_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    # Migration 0006: a tracking trial's trajectory (core.trajectory spec(), SI) and, from its
    # end, its tracking summary (core.tracking); null for posture trials and calibrations.
    trajectory_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    tracking_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    # Migration 0009 (issue 38): 3 for a trial on a 3D rig (set by the recorder with its first
    # 3D sample), null for a planar trial.
    dimension: int | None = None


class Sample(SQLModel, table=True):
    """One loop period of a trial. ``t_s`` counts from the trial's start (loop time)."""

    __tablename__ = "samples"
    id: int | None = Field(default=None, primary_key=True)
    trial_id: int = Field(foreign_key="trials.id", index=True)
    k: int
    t_s: float
    error_norm: float | None = None
    # Migration 0003: JSON arrays of Pa, one entry per muscle (channel order); measured is
    # null when the board gave no reading that period. gain: the QP's gain (null unsolved).
    command_pa_json: str = Field(sa_column=Column(Text, nullable=False))
    measured_pa_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    gain_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    residual: float | None = None
    markers_found: int
    theta_markers_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    # Migration 0006: the target this period controlled toward (a tracking trial's moving
    # target, rad at the markers); null for a posture trial (its record's target holds).
    target_theta_markers_json: str | None = Field(default=None,
                                                  sa_column=Column(Text, nullable=True))
    # Migration 0008: a named controller's own record of this period (issue 37: a JSON
    # object, at most 2 KiB, app/server/records/recorder.py); null for the paper's QP.
    controller_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    # Migration 0009 (issue 38): a 3D estimate's markers (app/server/records/three_d.py): m
    # rotation vectors [x, y, z] (rad, so3_log of each frame, core/rod3d.py's world frame),
    # m triangulated centres [x, y, z] (m) and m confidences; null for a planar sample.
    rotvec_markers_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    points_markers_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    confidence_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))


class NamedTarget(SQLModel, table=True):
    """A target shape saved under a name (resolved to marker angles when saved)."""

    __tablename__ = "named_targets"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=100, unique=True, index=True)
    source: str = Field(max_length=20)
    theta_markers_json: str = Field(sa_column=Column(Text, nullable=False))
    pressure_kpa_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    created_at: datetime = Field(default_factory=utcnow)


class IdFloor(SQLModel, table=True):
    """The largest id a table has ever given (migration 0007): trial ids are never given
    twice, though a trial's record may be deleted."""

    __tablename__ = "id_floors"
    name: str = Field(primary_key=True, max_length=40)
    value: int


class QueueItem(SQLModel, table=True):
    """One item of the experiment queue (app.server.services.queue), in ``position`` order per
    rig."""

    __tablename__ = "queue_items"
    __table_args__ = (Index("ix_queue_items_rig_position", "rig_name", "position"),)
    id: int | None = Field(default=None, primary_key=True)
    rig_name: str | None = Field(default=None, max_length=200)
    position: int
    kind: str = Field(max_length=20)  # trial | calibration | wait | rest
    spec_json: str = Field(sa_column=Column(Text, nullable=False))
    status: str = Field(max_length=20, index=True)
    trial_id: int | None = Field(default=None, sa_column=Column(
        Integer, ForeignKey("trials.id", ondelete="SET NULL"), nullable=True))
    outcome: str | None = Field(default=None, max_length=20)
    message: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    campaign: str | None = Field(default=None, max_length=200)
    rest_s: float | None = None  # the rest before it (vent, then still)
    start_error_rad: float | None = None  # the rested arm vs the hanging arm's static shape
    created_at: datetime = Field(default_factory=utcnow)
    started_at: datetime | None = None
    ended_at: datetime | None = None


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


# The backends the migrations and the tests cover; anything else is refused at start.
SUPPORTED_DRIVERS = ("sqlite", "postgresql+psycopg")


def display_url(url: str) -> str:
    """The URL with any password masked (for logs and the start banner)."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "<unparseable database URL>"


def check_database_url(url: str) -> str:
    """``url`` if it names a supported backend; ValueError with the reason otherwise."""
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise ValueError(f"database URL {url!r} is not a SQLAlchemy URL ({exc})") from None
    if parsed.drivername not in SUPPORTED_DRIVERS:
        raise ValueError(f"database URL {display_url(url)}: driver {parsed.drivername!r} is not "
                         f"supported (use {' or '.join(d + '://' for d in SUPPORTED_DRIVERS)})")
    if parsed.drivername.startswith("postgresql"):
        try:
            import psycopg  # noqa: F401
        except ImportError:
            raise ValueError("database URL names PostgreSQL but psycopg is not installed "
                             "(pip install 'softarm[postgres]')") from None
    return url


def open_database(url: str) -> Engine:
    """Migrate to head and return an engine (SQLite: WAL, busy timeout, foreign keys;
    PostgreSQL: sessions in UTC, stale pooled connections replaced)."""
    check_database_url(url)
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if str(path) not in ("", ":memory:"):
            make_private_dir(path.parent)
    try:
        run_migrations(url)
    except OperationalError as exc:
        # The usual first-run mistake (server down, wrong host or password): one clear line.
        first = str(exc.orig or exc).strip().splitlines()[0]
        raise ValueError(f"cannot open database {display_url(url)}: {first}") from exc
    kwargs: dict = {}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"check_same_thread": False}
    else:
        # A database server restarts under a long-running lab server: ping before reuse.
        kwargs["pool_pre_ping"] = True
        kwargs["connect_args"] = {"options": "-c timezone=UTC"}
    engine = create_engine(url, **kwargs)
    if url.startswith("sqlite"):
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


class RecordsUnwritable(ValueError):
    """The records cannot be written at start (a full disk, a file-size limit): the message
    is the one line to show."""


def _first_line(exc: BaseException) -> str:
    return str(getattr(exc, "orig", None) or exc).strip().splitlines()[0][:200]


def _running_of(rig_name: str | None) -> list:
    """The conditions of the trials a restart marks interrupted (this rig's, or unnamed)."""
    where = [Trial.status == "running"]
    if rig_name is not None:
        where.append(or_(Trial.rig_name == rig_name, Trial.rig_name.is_(None)))
    return where


def mark_interrupted(engine: Engine, rig_name: str | None = None) -> int:
    """Trials left ``running`` by a previous process become ``interrupted``; returns how many.

    With ``rig_name`` only that rig's trials (and unattributed ones, from before migration
    0002) are touched: in a database shared by several rigs, one server's restart must not end
    another rig's running trial. Each one's ``ended_at`` is its last recorded sample's time (its
    start plus the sample's ``t_s``), not this restart's: the records say when it stopped.
    RecordsUnwritable (one line) when the database cannot take the change: nothing is
    changed then."""
    where = _running_of(rig_name)
    with Session(engine) as session:
        rows = session.exec(select(Trial).where(*where)).all()
        for row in rows:
            # Only these trials' samples (a scan of every sample took the start seconds on a
            # soaked database); ix_samples_trial_id finds them.
            t_last = session.exec(select(func.max(Sample.t_s)).where(
                Sample.trial_id == row.id)).one()
            row.status = "interrupted"
            row.reason = "server stopped while the trial ran"
            row.ended_at = row.started_at + timedelta(seconds=float(t_last or 0.0))
            session.add(row)
        try:
            session.commit()
        except OperationalError as exc:
            session.rollback()
            raise RecordsUnwritable(
                f"cannot mark the {len(rows)} trial(s) the last server left running as "
                f"interrupted: the database cannot be written ({_first_line(exc)})") from exc
        return len(rows)


def probe_writable(engine: Engine, rig_name: str | None = None) -> None:
    """Whether the write ``mark_interrupted`` makes at start can be made, without changing
    anything: the trials it would mark are changed and changed back in one transaction, so
    their pages are written at its commit as its own would be (a statement that leaves a page
    as it was writes nothing). RecordsUnwritable (one line) when it fails."""
    where = _running_of(rig_name)
    with Session(engine) as session:
        ids = list(session.exec(select(Trial.id).where(*where)).all())
        if not ids:
            return  # mark_interrupted writes nothing either
        rows = session.exec(select(Trial).where(Trial.id.in_(ids))).all()  # type: ignore[union-attr]
        try:
            for row in rows:
                row.status = "interrupted"
            session.flush()
            for row in rows:
                row.status = "running"
            session.flush()
            session.commit()
        except OperationalError as exc:
            session.rollback()
            raise RecordsUnwritable(
                f"the database cannot be written ({_first_line(exc)}): the {len(ids)} "
                "trial(s) the last server left running cannot be marked interrupted; free "
                "space on its disk (or lift the file-size limit) and start again") from exc


def store_rig_config(engine: Engine, name: str, kind: str, params_json: str) -> int:
    """The id of the ``rig_configs`` row with these parameters, inserted if new.

    Rigs with the same parameters share one row (``digest``). Two servers starting together on
    one database may both find it missing: the second insert then fails on the unique digest,
    and the row the first one wrote is the answer."""
    digest = hashlib.sha256(params_json.encode()).hexdigest()
    query = select(RigConfig).where(RigConfig.digest == digest)
    with Session(engine) as session:
        row = session.exec(query).first()
        if row is not None:
            return int(row.id)
        session.add(RigConfig(name=name, kind=kind, digest=digest, params_json=params_json))
        try:
            session.commit()
        except IntegrityError:
            session.rollback()
        row = session.exec(query).one()
        return int(row.id)


def vector_json(values) -> str:
    """A vector (any iterable of numbers) as the records store it: a compact JSON array,
    non-finite entries as null."""
    out = []
    for v in values:
        f = float(v)
        out.append(repr(f) if math.isfinite(f) else "null")
    return "[" + ",".join(out) + "]"


def vector_of(text: str | None, scale: float = 1.0, nd: int | None = None
              ) -> list[float | None] | None:
    """A stored vector back as a list (times ``scale``, rounded to ``nd`` places); None for
    None."""
    if text is None:
        return None
    out: list[float | None] = []
    for v in json.loads(text):
        if v is None:
            out.append(None)
        else:
            x = float(v) * scale
            out.append(round(x, nd) if nd is not None else x)
    return out


def dumps(value) -> str:
    return json.dumps(value, separators=(",", ":"), allow_nan=False)
