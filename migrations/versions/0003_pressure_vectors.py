"""Pressure vectors of any length (issue 16): a rig has 1..8 muscles, so a sample's command
and reading and a trial's final pressures are JSON arrays of Pa (one entry per muscle, channel
order) instead of two columns each; and each sample keeps the QP's gain (issue 14's friction
list: the gain was published live but never recorded).

- ``samples.command1_pa``/``command2_pa`` -> ``command_pa_json`` (not null);
  ``measured1_pa``/``measured2_pa`` -> ``measured_pa_json`` (null when both were null);
  new ``gain_json`` (null for rows written before this revision).
- ``trials.final_pressure1_pa``/``final_pressure2_pa`` -> ``final_pressure_pa_json``.

Existing rows keep their values: the arrays are built in SQL from the old columns with every
digit (SQLite ``printf('%!.17g')``, PostgreSQL's shortest exact ``float8`` text); a null or
non-finite entry becomes JSON ``null``. The downgrade goes back for records of at most two
muscles (a one-muscle row gets ``command2_pa = 0``, its second reading null) and refuses, naming
the count, while any record holds more: it would have to drop pressures.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def _text(dialect: str, column: str) -> str:
    """SQL: ``column`` (a float) as JSON number text, or ``null`` (null, NaN, infinite)."""
    exact = f"printf('%!.17g', {column})" if dialect == "sqlite" else f"CAST({column} AS TEXT)"
    # NaN and the infinities fail BETWEEN on both backends (SQLite stores NaN as NULL).
    return (f"CASE WHEN {column} BETWEEN -1e308 AND 1e308 THEN {exact} ELSE 'null' END")


def _array(dialect: str, *columns: str) -> str:
    """SQL: a JSON array of ``columns``, or NULL when every one of them is NULL."""
    body = " || ',' || ".join(_text(dialect, c) for c in columns)
    all_null = " AND ".join(f"{c} IS NULL" for c in columns)
    return f"CASE WHEN {all_null} THEN NULL ELSE '[' || {body} || ']' END"


def upgrade() -> None:
    dialect = op.get_bind().dialect.name
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("command_pa_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("measured_pa_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("gain_json", sa.Text(), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("final_pressure_pa_json", sa.Text(), nullable=True))
    op.execute("UPDATE samples SET "
               f"command_pa_json = {_array(dialect, 'command1_pa', 'command2_pa')}, "
               f"measured_pa_json = {_array(dialect, 'measured1_pa', 'measured2_pa')}")
    op.execute("UPDATE trials SET final_pressure_pa_json = "
               f"{_array(dialect, 'final_pressure1_pa', 'final_pressure2_pa')}")
    with op.batch_alter_table("samples") as batch:
        batch.alter_column("command_pa_json", existing_type=sa.Text(), nullable=False)
        batch.drop_column("command1_pa")
        batch.drop_column("command2_pa")
        batch.drop_column("measured1_pa")
        batch.drop_column("measured2_pa")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("final_pressure1_pa")
        batch.drop_column("final_pressure2_pa")


def _length(dialect: str, column: str) -> str:
    return (f"json_array_length({column})" if dialect == "sqlite"
            else f"json_array_length(CAST({column} AS json))")


def _entry(dialect: str, column: str, i: int) -> str:
    """SQL: entry ``i`` of the JSON array ``column`` as a float (NULL for null/absent)."""
    if dialect == "sqlite":
        return f"CAST(json_extract({column}, '$[{i}]') AS REAL)"
    return f"CAST(CAST({column} AS json) ->> {i} AS double precision)"


def downgrade() -> None:
    bind = op.get_bind()
    dialect = bind.dialect.name
    measured = _length(dialect, "COALESCE(measured_pa_json, '[]')")
    wide = bind.execute(sa.text(
        f"SELECT COUNT(*) FROM samples WHERE {_length(dialect, 'command_pa_json')} > 2 "
        f"OR {measured} > 2")).scalar()
    wide_trials = bind.execute(sa.text(
        "SELECT COUNT(*) FROM trials WHERE final_pressure_pa_json IS NOT NULL AND "
        f"{_length(dialect, 'final_pressure_pa_json')} > 2")).scalar()
    if wide or wide_trials:
        raise RuntimeError(
            f"cannot downgrade below 0003: {wide} samples and {wide_trials} trials hold more "
            "than two pressures (a rig of more than two muscles), which revision 0002's two "
            "columns cannot store; export and delete those trials first")
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("command1_pa", sa.Float(), nullable=True))
        batch.add_column(sa.Column("command2_pa", sa.Float(), nullable=True))
        batch.add_column(sa.Column("measured1_pa", sa.Float(), nullable=True))
        batch.add_column(sa.Column("measured2_pa", sa.Float(), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("final_pressure1_pa", sa.Float(), nullable=True))
        batch.add_column(sa.Column("final_pressure2_pa", sa.Float(), nullable=True))
    c, m, f = "command_pa_json", "measured_pa_json", "final_pressure_pa_json"
    op.execute("UPDATE samples SET "
               f"command1_pa = COALESCE({_entry(dialect, c, 0)}, 0), "
               f"command2_pa = COALESCE({_entry(dialect, c, 1)}, 0), "
               f"measured1_pa = {_entry(dialect, m, 0)}, "
               f"measured2_pa = {_entry(dialect, m, 1)}")
    op.execute("UPDATE trials SET "
               f"final_pressure1_pa = {_entry(dialect, f, 0)}, "
               f"final_pressure2_pa = CASE WHEN {f} IS NULL THEN NULL "
               f"ELSE COALESCE({_entry(dialect, f, 1)}, 0) END")
    with op.batch_alter_table("samples") as batch:
        batch.alter_column("command1_pa", existing_type=sa.Float(), nullable=False)
        batch.alter_column("command2_pa", existing_type=sa.Float(), nullable=False)
        batch.drop_column("gain_json")
        batch.drop_column("measured_pa_json")
        batch.drop_column("command_pa_json")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("final_pressure_pa_json")
