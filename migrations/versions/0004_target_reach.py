"""The target's reach, measured after a trial has started (issue 23, item 10).

- ``reach_json``: the QP's realizability residual at the target, and, where that is above the
  threshold and the target was not made from pressures, the nearest static shape the arm holds
  and the warnings it gave. The search takes up to ~0.35 s of statics, so it runs after the
  trial's start has been answered; its result lands here (and as a ``target_reach`` event).
  Null for trials recorded before it, and while the search runs.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("reach_json", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("reach_json")
