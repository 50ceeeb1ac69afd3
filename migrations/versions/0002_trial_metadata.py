"""Trial metadata shared by this round's work: tags, a note, the rig's name, frames on disk.

- ``tags_json``/``note``: run metadata an operator sets at start and edits later (issue 14).
- ``rig_name``: which rig ran the trial, so one database (PostgreSQL) serves several rigs
  (issue 15). Filled from the rig config for existing rows.
- ``frames_dir``: where the trial's recorded camera frames lie, relative to the data directory
  (large blobs stay on the rig's disk, referenced from the record).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("tags_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("note", sa.Text(), nullable=True))
        batch.add_column(sa.Column("rig_name", sa.String(200), nullable=True))
        batch.add_column(sa.Column("frames_dir", sa.Text(), nullable=True))
        batch.create_index("ix_trials_rig_name", ["rig_name"])
    op.execute(
        "UPDATE trials SET rig_name = (SELECT name FROM rig_configs"
        " WHERE rig_configs.id = trials.rig_config_id) WHERE rig_name IS NULL"
    )


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_index("ix_trials_rig_name")
        batch.drop_column("frames_dir")
        batch.drop_column("rig_name")
        batch.drop_column("note")
        batch.drop_column("tags_json")
