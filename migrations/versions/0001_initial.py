"""Initial schema: rig configs, trials, samples, named targets.

Revision ID: 0001
Revises:
Create Date: 2024-06-01
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "rig_configs",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("kind", sa.String(20), nullable=False),
        sa.Column("digest", sa.String(64), nullable=False),
        sa.Column("params_json", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_rig_configs_digest", "rig_configs", ["digest"], unique=True)
    op.create_table(
        "trials",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("status", sa.String(20), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("timeout_s", sa.Float(), nullable=False),
        sa.Column("hold_s", sa.Float(), nullable=False),
        sa.Column("time_to_converge_s", sa.Float(), nullable=True),
        sa.Column("final_error", sa.Float(), nullable=True),
        sa.Column("final_pressure1_pa", sa.Float(), nullable=True),
        sa.Column("final_pressure2_pa", sa.Float(), nullable=True),
        sa.Column("target_json", sa.Text(), nullable=False),
        sa.Column("controller_json", sa.Text(), nullable=False),
        sa.Column("rig_config_id", sa.Integer(), sa.ForeignKey("rig_configs.id"),
                  nullable=True),
    )
    op.create_index("ix_trials_name", "trials", ["name"])
    op.create_index("ix_trials_status", "trials", ["status"])
    op.create_index("ix_trials_started_at", "trials", ["started_at"])
    op.create_table(
        "samples",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("trial_id", sa.Integer(), sa.ForeignKey("trials.id"), nullable=False),
        sa.Column("k", sa.Integer(), nullable=False),
        sa.Column("t_s", sa.Float(), nullable=False),
        sa.Column("error_norm", sa.Float(), nullable=True),
        sa.Column("command1_pa", sa.Float(), nullable=False),
        sa.Column("command2_pa", sa.Float(), nullable=False),
        sa.Column("measured1_pa", sa.Float(), nullable=True),
        sa.Column("measured2_pa", sa.Float(), nullable=True),
        sa.Column("residual", sa.Float(), nullable=True),
        sa.Column("markers_found", sa.Integer(), nullable=False),
        sa.Column("theta_markers_json", sa.Text(), nullable=True),
    )
    op.create_index("ix_samples_trial_id", "samples", ["trial_id"])
    op.create_table(
        "named_targets",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("source", sa.String(20), nullable=False),
        sa.Column("theta_markers_json", sa.Text(), nullable=False),
        sa.Column("pressure_kpa_json", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_named_targets_name", "named_targets", ["name"], unique=True)


def downgrade() -> None:
    with op.batch_alter_table("named_targets") as batch:
        batch.drop_index("ix_named_targets_name")
    op.drop_table("named_targets")
    with op.batch_alter_table("samples") as batch:
        batch.drop_index("ix_samples_trial_id")
    op.drop_table("samples")
    with op.batch_alter_table("trials") as batch:
        batch.drop_index("ix_trials_started_at")
        batch.drop_index("ix_trials_status")
        batch.drop_index("ix_trials_name")
    op.drop_table("trials")
    with op.batch_alter_table("rig_configs") as batch:
        batch.drop_index("ix_rig_configs_digest")
    op.drop_table("rig_configs")
