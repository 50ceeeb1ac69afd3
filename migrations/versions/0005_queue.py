"""The experiment queue (issue 25): items the server runs one after another, kept across
restarts.

- ``queue_items``: one row per item, in ``position`` order within its rig. ``kind`` is
  ``trial`` | ``calibration`` | ``wait`` | ``rest``; ``spec_json`` the item's body (a trial's is
  the POST /api/trials body, validated the same way); ``status`` ``queued`` | ``running`` |
  ``done`` | ``failed`` | ``interrupted`` | ``stopped``; ``trial_id`` the trial or calibration it
  made; ``outcome`` that record's status (``converged``, ``timeout``, ...); ``message`` why it
  failed or was interrupted; ``rest_s`` how long the rest before it took and
  ``start_error_rad`` how far the rested arm was from the hanging arm's static shape.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-18
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "queue_items",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("rig_name", sa.String(200), nullable=True),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(20), nullable=False),
        sa.Column("spec_json", sa.Text(), nullable=False),
        sa.Column("status", sa.String(20), nullable=False),
        sa.Column("trial_id", sa.Integer(), sa.ForeignKey("trials.id", ondelete="SET NULL"),
                  nullable=True),
        sa.Column("outcome", sa.String(20), nullable=True),
        sa.Column("message", sa.Text(), nullable=True),
        sa.Column("campaign", sa.String(200), nullable=True),
        sa.Column("rest_s", sa.Float(), nullable=True),
        sa.Column("start_error_rad", sa.Float(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
    )
    op.create_index("ix_queue_items_rig_position", "queue_items", ["rig_name", "position"])
    op.create_index("ix_queue_items_status", "queue_items", ["status"])


def downgrade() -> None:
    op.drop_index("ix_queue_items_status", "queue_items")
    op.drop_index("ix_queue_items_rig_position", "queue_items")
    op.drop_table("queue_items")
