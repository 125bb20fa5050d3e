"""policy session target: where an autonomous delivery goes

``policy_sessions.target_x``/``target_y`` are the delivery's target on its phantom (a centreline node,
px): the ``target`` the session was opened with, else the phantom's own. A model that sees the target
(``observation="target"``) gets it marked as a third channel on every step. Sessions opened before this
revision, or without a phantom, have none.

Only columns are added (``ALTER TABLE ... ADD COLUMN``; no table is rebuilt).

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-22 06:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("policy_sessions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("target_x", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("target_y", sa.Float(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("policy_sessions", schema=None) as batch_op:
        batch_op.drop_column("target_y")
        batch_op.drop_column("target_x")
