"""model vs human: per-step π and greedy action of a model on an episode, and its agreement per episode

Issue 11, item 1: the worker's TD pass (``casog td``) also gives the model's π over the 10 actions and
its greedy action at each step; ``policy_actions`` keeps them per (model, episode, step) with whether the
greedy action is the recorded one, and ``episode_policy_summaries`` the share of steps that agree per
(model, episode), indexed with the model for the episode list's sort by disagreement (item 3). Both are
filled by the worker from now on (``registry.store_policy_actions``); nothing earlier holds π, so there is
nothing to backfill.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 20:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _keys(table: str) -> list[sa.ForeignKeyConstraint]:
    return [
        sa.ForeignKeyConstraint(["episode_id"], ["episodes.id"], name=op.f(f"fk_{table}_episode_id_episodes"),
                                ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["model_id"], ["models.id"], name=op.f(f"fk_{table}_model_id_models"),
                                ondelete="CASCADE"),
    ]


def upgrade() -> None:
    op.create_table(
        "policy_actions",
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("t", sa.Integer(), nullable=False),
        sa.Column("greedy", sa.Integer(), nullable=False),
        sa.Column("probs", sa.JSON(), nullable=False),
        sa.Column("agrees", sa.Boolean(), nullable=False),
        *_keys("policy_actions"),
        sa.PrimaryKeyConstraint("model_id", "episode_id", "t", name=op.f("pk_policy_actions")),
    )
    with op.batch_alter_table("policy_actions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_policy_actions_episode_id"), ["episode_id"], unique=False)
    op.create_table(
        "episode_policy_summaries",
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("agreement", sa.Float(), nullable=False),
        sa.Column("n_steps", sa.Integer(), nullable=False),
        sa.Column("n_disagree", sa.Integer(), nullable=False),
        *_keys("episode_policy_summaries"),
        sa.PrimaryKeyConstraint("model_id", "episode_id", name=op.f("pk_episode_policy_summaries")),
    )
    with op.batch_alter_table("episode_policy_summaries", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_episode_policy_summaries_episode_id"), ["episode_id"], unique=False)
        batch_op.create_index("ix_episode_policy_summaries_model_agreement", ["model_id", "agreement"],
                              unique=False)


def downgrade() -> None:
    with op.batch_alter_table("episode_policy_summaries", schema=None) as batch_op:
        batch_op.drop_index("ix_episode_policy_summaries_model_agreement")
        batch_op.drop_index(batch_op.f("ix_episode_policy_summaries_episode_id"))
    op.drop_table("episode_policy_summaries")
    with op.batch_alter_table("policy_actions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_policy_actions_episode_id"))
    op.drop_table("policy_actions")
