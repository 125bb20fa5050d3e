"""episode triage: sort indexes and per-episode TD-error summaries

The episode list is sorted server-side (issue 11 item 3): indexes on the sort columns ``length``,
``episode_reward`` and ``backward_steps`` (``id`` is the primary key; the flag count is read through
``episode_flags``' primary key, which starts with ``episode_id``). ``episode_td_summaries`` keeps, per
model and episode, the mean |TD error| over the stored steps, so that sorting by it reads one row per
episode instead of every step; it is filled here from the per-step rows already stored, and written with
them from now on (``registry.store_td_errors``).

Nothing here rebuilds ``episodes`` (on SQLite a rebuilt table would cascade-delete its steps): only
indexes are added to it.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 17:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

SORT_COLUMNS = ("length", "episode_reward", "backward_steps")


def upgrade() -> None:
    for col in SORT_COLUMNS:
        op.create_index(op.f(f"ix_episodes_{col}"), "episodes", [col], unique=False)
    op.create_table(
        "episode_td_summaries",
        sa.Column("model_id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("mean_abs_td_error", sa.Float(), nullable=False),
        sa.Column("n_steps", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_episode_td_summaries_episode_id_episodes"),
            ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["model_id"], ["models.id"], name=op.f("fk_episode_td_summaries_model_id_models"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("model_id", "episode_id", name=op.f("pk_episode_td_summaries")),
    )
    with op.batch_alter_table("episode_td_summaries", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_episode_td_summaries_episode_id"), ["episode_id"], unique=False)
        batch_op.create_index("ix_episode_td_summaries_model_mean", ["model_id", "mean_abs_td_error"], unique=False)
    op.execute(
        "INSERT INTO episode_td_summaries (model_id, episode_id, mean_abs_td_error, n_steps) "
        "SELECT model_id, episode_id, AVG(ABS(td_error)), COUNT(*) FROM td_errors GROUP BY model_id, episode_id"
    )


def downgrade() -> None:
    with op.batch_alter_table("episode_td_summaries", schema=None) as batch_op:
        batch_op.drop_index("ix_episode_td_summaries_model_mean")
        batch_op.drop_index(batch_op.f("ix_episode_td_summaries_episode_id"))
    op.drop_table("episode_td_summaries")
    for col in reversed(SORT_COLUMNS):
        op.drop_index(op.f(f"ix_episodes_{col}"), table_name="episodes")
