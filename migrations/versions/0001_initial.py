"""initial schema

Revision ID: 0001
Revises:
Create Date: 2026-12-13 21:19:25.275787
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "api_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("prefix", sa.String(length=12), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("last_used_at", sa.DateTime(), nullable=True),
        sa.Column("revoked", sa.Boolean(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_tokens")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_api_tokens_token_hash")),
    )
    op.create_table(
        "datasets",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("description", sa.Text(), nullable=True),
        sa.Column("filter", sa.JSON(), nullable=False),
        sa.Column("frozen_at", sa.DateTime(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_datasets")),
        sa.UniqueConstraint("name", name=op.f("uq_datasets_name")),
    )
    op.create_table(
        "operators",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("anon_id", sa.String(length=100), nullable=False),
        sa.Column("display_name", sa.String(length=200), nullable=True),
        sa.Column("experience", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_operators")),
        sa.UniqueConstraint("anon_id", name=op.f("uq_operators_anon_id")),
    )
    op.create_table(
        "phantoms",
        sa.Column("id", sa.String(length=100), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("definition", sa.JSON(), nullable=False),
        sa.Column("mask_blob", sa.String(length=64), nullable=False),
        sa.Column("outset_x", sa.Float(), nullable=False),
        sa.Column("outset_y", sa.Float(), nullable=False),
        sa.Column("target_x", sa.Float(), nullable=False),
        sa.Column("target_y", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_phantoms")),
    )
    op.create_table(
        "demo_sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("content_hash", sa.String(length=64), nullable=False),
        sa.Column("kind", sa.String(length=20), nullable=False),
        sa.Column("operator_id", sa.Integer(), nullable=False),
        sa.Column("phantom_id", sa.String(length=100), nullable=False),
        sa.Column("date", sa.Date(), nullable=False),
        sa.Column("robot", sa.String(length=200), nullable=True),
        sa.Column("device", sa.String(length=200), nullable=True),
        sa.Column("notes", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["operator_id"], ["operators.id"], name=op.f("fk_demo_sessions_operator_id_operators")
        ),
        sa.ForeignKeyConstraint(
            ["phantom_id"], ["phantoms.id"], name=op.f("fk_demo_sessions_phantom_id_phantoms")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_demo_sessions")),
        sa.UniqueConstraint("content_hash", name=op.f("uq_demo_sessions_content_hash")),
    )
    with op.batch_alter_table("demo_sessions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_demo_sessions_operator_id"), ["operator_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_demo_sessions_phantom_id"), ["phantom_id"], unique=False)

    op.create_table(
        "training_jobs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("algorithm", sa.String(length=40), nullable=False),
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("preset", sa.String(length=40), nullable=False),
        sa.Column("overrides", sa.JSON(), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("stage", sa.String(length=40), nullable=True),
        sa.Column("progress", sa.Float(), nullable=False),
        sa.Column("current_step", sa.Integer(), nullable=False),
        sa.Column("total_steps", sa.Integer(), nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(), nullable=True),
        sa.Column("worker", sa.String(length=200), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("log_tail", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=True),
        sa.Column("finished_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["dataset_id"], ["datasets.id"], name=op.f("fk_training_jobs_dataset_id_datasets")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_training_jobs")),
    )
    with op.batch_alter_table("training_jobs", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_training_jobs_dataset_id"), ["dataset_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_training_jobs_status"), ["status"], unique=False)

    op.create_table(
        "episodes",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("blob_key", sa.String(length=64), nullable=False),
        sa.Column("operator_id", sa.Integer(), nullable=False),
        sa.Column("phantom_id", sa.String(length=100), nullable=False),
        sa.Column("date", sa.Date(), nullable=False),
        sa.Column("outcome", sa.String(length=20), nullable=False),
        sa.Column("success", sa.Boolean(), nullable=False),
        sa.Column("length", sa.Integer(), nullable=False),
        sa.Column("episode_reward", sa.Float(), nullable=False),
        sa.Column("backward_steps", sa.Integer(), nullable=False),
        sa.Column("high_speed_rotations", sa.Integer(), nullable=False),
        sa.Column("low_speed_rotations", sa.Integer(), nullable=False),
        sa.Column("terminated", sa.Boolean(), nullable=False),
        sa.Column("truncated", sa.Boolean(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("notes", sa.Text(), nullable=True),
        sa.Column("meta", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["operator_id"], ["operators.id"], name=op.f("fk_episodes_operator_id_operators")
        ),
        sa.ForeignKeyConstraint(
            ["phantom_id"], ["phantoms.id"], name=op.f("fk_episodes_phantom_id_phantoms")
        ),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["demo_sessions.id"],
            name=op.f("fk_episodes_session_id_demo_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_episodes")),
        sa.UniqueConstraint("blob_key", name=op.f("uq_episodes_blob_key")),
    )
    with op.batch_alter_table("episodes", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_episodes_date"), ["date"], unique=False)
        batch_op.create_index("ix_episodes_filters", ["operator_id", "phantom_id", "outcome"], unique=False)
        batch_op.create_index(batch_op.f("ix_episodes_session_id"), ["session_id"], unique=False)

    op.create_table(
        "models",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("algorithm", sa.String(length=40), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("dataset_id", sa.Integer(), nullable=True),
        sa.Column("checkpoint_blob", sa.String(length=64), nullable=False),
        sa.Column("config_blob", sa.String(length=64), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("training_hours", sa.Float(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["dataset_id"], ["datasets.id"], name=op.f("fk_models_dataset_id_datasets")),
        sa.ForeignKeyConstraint(
            ["job_id"], ["training_jobs.id"], name=op.f("fk_models_job_id_training_jobs")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_models")),
        sa.UniqueConstraint("job_id", name=op.f("uq_models_job_id")),
        sa.UniqueConstraint("name", "version", name="uq_models_name_version"),
    )
    op.create_table(
        "dataset_episodes",
        sa.Column("dataset_id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(
            ["dataset_id"],
            ["datasets.id"],
            name=op.f("fk_dataset_episodes_dataset_id_datasets"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_dataset_episodes_episode_id_episodes")
        ),
        sa.PrimaryKeyConstraint("dataset_id", "episode_id", name=op.f("pk_dataset_episodes")),
    )
    with op.batch_alter_table("dataset_episodes", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_dataset_episodes_episode_id"), ["episode_id"], unique=False)

    op.create_table(
        "deployments",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["model_id"], ["models.id"], name=op.f("fk_deployments_model_id_models")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_deployments")),
    )
    op.create_table(
        "episode_flags",
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("flag", sa.String(length=50), nullable=False),
        sa.ForeignKeyConstraint(
            ["episode_id"],
            ["episodes.id"],
            name=op.f("fk_episode_flags_episode_id_episodes"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("episode_id", "flag", name=op.f("pk_episode_flags")),
    )
    with op.batch_alter_table("episode_flags", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_episode_flags_flag"), ["flag"], unique=False)

    op.create_table(
        "evaluations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("n_episodes", sa.Integer(), nullable=False),
        sa.Column("seeds", sa.JSON(), nullable=False),
        sa.Column("success_rate", sa.Float(), nullable=False),
        sa.Column("backward_steps_mean", sa.Float(), nullable=True),
        sa.Column("backward_steps_std", sa.Float(), nullable=True),
        sa.Column("episode_reward_mean", sa.Float(), nullable=False),
        sa.Column("episode_reward_std", sa.Float(), nullable=False),
        sa.Column("training_hours", sa.Float(), nullable=True),
        sa.Column("details", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["model_id"], ["models.id"], name=op.f("fk_evaluations_model_id_models"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_evaluations")),
    )
    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_evaluations_model_id"), ["model_id"], unique=False)

    op.create_table(
        "policy_sessions",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("phantom_id", sa.String(length=100), nullable=True),
        sa.Column("robot", sa.String(length=200), nullable=True),
        sa.Column("notes", sa.Text(), nullable=True),
        sa.Column("status", sa.String(length=20), nullable=False),
        sa.Column("outcome", sa.String(length=20), nullable=True),
        sa.Column("n_steps", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("closed_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_policy_sessions_episode_id_episodes")
        ),
        sa.ForeignKeyConstraint(
            ["phantom_id"], ["phantoms.id"], name=op.f("fk_policy_sessions_phantom_id_phantoms")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_policy_sessions")),
    )
    op.create_table(
        "steps",
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("t", sa.Integer(), nullable=False),
        sa.Column("action", sa.Integer(), nullable=True),
        sa.Column("reward", sa.Float(), nullable=True),
        sa.Column("tip_x", sa.Float(), nullable=False),
        sa.Column("tip_y", sa.Float(), nullable=False),
        sa.Column("torque", sa.Float(), nullable=False),
        sa.Column("on_path", sa.Boolean(), nullable=False),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_steps_episode_id_episodes"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("episode_id", "t", name=op.f("pk_steps")),
    )
    op.create_table(
        "td_errors",
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("t", sa.Integer(), nullable=False),
        sa.Column("td_error", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_td_errors_episode_id_episodes"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["model_id"], ["models.id"], name=op.f("fk_td_errors_model_id_models"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("model_id", "episode_id", "t", name=op.f("pk_td_errors")),
    )
    with op.batch_alter_table("td_errors", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_td_errors_episode_id"), ["episode_id"], unique=False)

    op.create_table(
        "policy_steps",
        sa.Column("session_id", sa.String(length=36), nullable=False),
        sa.Column("t", sa.Integer(), nullable=False),
        sa.Column("model_id", sa.Integer(), nullable=True),
        sa.Column("action", sa.Integer(), nullable=False),
        sa.Column("probs", sa.JSON(), nullable=False),
        sa.Column("torque", sa.Float(), nullable=False),
        sa.Column("safety", sa.Boolean(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("vessel_packed", sa.LargeBinary(), nullable=False),
        sa.Column("wire_packed", sa.LargeBinary(), nullable=False),
        sa.Column("tip_x", sa.Float(), nullable=True),
        sa.Column("tip_y", sa.Float(), nullable=True),
        sa.Column("server_ms", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["model_id"], ["models.id"], name=op.f("fk_policy_steps_model_id_models")),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["policy_sessions.id"],
            name=op.f("fk_policy_steps_session_id_policy_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("session_id", "t", name=op.f("pk_policy_steps")),
    )


def downgrade() -> None:
    op.drop_table("policy_steps")
    with op.batch_alter_table("td_errors", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_td_errors_episode_id"))

    op.drop_table("td_errors")
    op.drop_table("steps")
    op.drop_table("policy_sessions")
    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_evaluations_model_id"))

    op.drop_table("evaluations")
    with op.batch_alter_table("episode_flags", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_episode_flags_flag"))

    op.drop_table("episode_flags")
    op.drop_table("deployments")
    with op.batch_alter_table("dataset_episodes", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_dataset_episodes_episode_id"))

    op.drop_table("dataset_episodes")
    op.drop_table("models")
    with op.batch_alter_table("episodes", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_episodes_session_id"))
        batch_op.drop_index("ix_episodes_filters")
        batch_op.drop_index(batch_op.f("ix_episodes_date"))

    op.drop_table("episodes")
    with op.batch_alter_table("training_jobs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_training_jobs_status"))
        batch_op.drop_index(batch_op.f("ix_training_jobs_dataset_id"))

    op.drop_table("training_jobs")
    with op.batch_alter_table("demo_sessions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_demo_sessions_phantom_id"))
        batch_op.drop_index(batch_op.f("ix_demo_sessions_operator_id"))

    op.drop_table("demo_sessions")
    op.drop_table("phantoms")
    op.drop_table("operators")
    op.drop_table("datasets")
    op.drop_table("api_tokens")
