"""demonstrate here: where a demonstration started

A volunteer can start a teleoperated delivery at a stored state where a model's TD error is large (issue
11 item 4, "Demonstrate here"): the simulator replays that episode's first ``start_t`` actions from its
seed. The saved demonstration keeps where it started on its episode row: ``start_episode_id`` (indexed:
"how many demonstrations started here") and ``start_t``, both null for the usual start.

``start_episode_id`` is a plain integer, no foreign key: the record outlives the episode it names, and
on SQLite a foreign key would rebuild ``episodes`` (cascading away its steps); columns are only added.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 20:50:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("episodes", sa.Column("start_episode_id", sa.Integer(), nullable=True))
    op.add_column("episodes", sa.Column("start_t", sa.Integer(), nullable=True))
    op.create_index(op.f("ix_episodes_start_episode_id"), "episodes", ["start_episode_id"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_episodes_start_episode_id"), table_name="episodes")
    op.drop_column("episodes", "start_t")
    op.drop_column("episodes", "start_episode_id")
