"""episode span annotations

A reviewer labels a time range of an episode ("tip lost 31–38", issue 11 item 2): ``episode_spans`` holds
the episode, the steps ``t_start..t_end`` (both included), a short label, a note, who made it (the API
token's name) and when. Spans go with their episode (``ON DELETE CASCADE``).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16 17:20:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "episode_spans",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("episode_id", sa.Integer(), nullable=False),
        sa.Column("t_start", sa.Integer(), nullable=False),
        sa.Column("t_end", sa.Integer(), nullable=False),
        sa.Column("label", sa.String(length=50), nullable=False),
        sa.Column("note", sa.Text(), nullable=True),
        sa.Column("author", sa.String(length=100), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["episode_id"], ["episodes.id"], name=op.f("fk_episode_spans_episode_id_episodes"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_episode_spans")),
    )
    with op.batch_alter_table("episode_spans", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_episode_spans_episode_id"), ["episode_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_episode_spans_label"), ["label"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("episode_spans", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_episode_spans_label"))
        batch_op.drop_index(batch_op.f("ix_episode_spans_episode_id"))
    op.drop_table("episode_spans")
