"""Tracking trials (issue 26): a moving target per sample, the trajectory and its summary.

- ``samples.target_theta_markers_json``: the target's marker angles (rad, JSON array) the
  period controlled toward; only a tracking trial's samples carry it (null otherwise: a
  posture trial's target is its record's ``target_json``).
- ``trials.trajectory_json``: the trajectory as it ran (core.trajectory's ``spec()``, SI);
  null for a posture trial or a calibration.
- ``trials.tracking_json``: how well it was followed (core.tracking's summary: RMS of
  ||e_theta|| after the first cycle, the worst error, the lag), written with the trial's end.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("target_theta_markers_json", sa.Text(), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("trajectory_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("tracking_json", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("tracking_json")
        batch.drop_column("trajectory_json")
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("target_theta_markers_json")
