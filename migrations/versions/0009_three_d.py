"""A 3D rig's records (issue 38): the markers' frames, centres and confidences per sample, and
the trial's dimension.

- ``samples.rotvec_markers_json``: a JSON array of m ``[x, y, z]`` rotation vectors (rad),
  ``core.rod3d.so3_log`` of each marker's frame (core/rod3d.py's world frame: z down, the
  clamp at the origin);
- ``samples.points_markers_json``: m ``[x, y, z]`` triangulated marker centres (m);
- ``samples.confidence_json``: m per-marker confidences in [0, 1];
- ``trials.dimension``: 3 for a trial on a 3D rig, null for a planar one.

All nullable: a planar sample or trial, and every row written before this revision, has null
there and reads as before (app/server/records/three_d.py). The downgrade drops them (a 3D
trial's frames with them; its bend angles stay in ``theta_markers_json``).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-25
"""

import sqlalchemy as sa
from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("samples") as batch:
        batch.add_column(sa.Column("rotvec_markers_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("points_markers_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("confidence_json", sa.Text(), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("dimension", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("dimension")
    with op.batch_alter_table("samples") as batch:
        batch.drop_column("confidence_json")
        batch.drop_column("points_markers_json")
        batch.drop_column("rotvec_markers_json")
