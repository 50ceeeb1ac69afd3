"""Trial ids are never given twice (issue 33): the largest id ever given, kept apart.

SQLite gives a new row the largest rowid + 1, so deleting the newest trial handed its id to
the next start, and a script or a record holding the old id then named another trial.
``id_floors`` keeps, per table, the largest id ever given; the service starts the next trial
above it (app/server/services/service.py, ``_next_trial_id``). PostgreSQL's sequences never
give an id twice; the table is kept there too, so that one schema serves both.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "id_floors",
        sa.Column("name", sa.String(length=40), primary_key=True),
        sa.Column("value", sa.Integer(), nullable=False),
    )
    op.execute("INSERT INTO id_floors (name, value) "
               "SELECT 'trials', COALESCE(MAX(id), 0) FROM trials")


def downgrade() -> None:
    op.drop_table("id_floors")
