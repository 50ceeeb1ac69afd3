"""A named controller's own record of each period (issue 37).

``samples.controller_json``: the JSON object a controller returns with its pressures each
period (core.controllers.api.ControllerOutput.record: gains, residual, a learning
controller's cycle and RMS), at most 2 KiB (app/server/records/recorder.py); null for the
paper's QP and for rows written before this revision.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-24
"""

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("controller_json", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("controller_json")
