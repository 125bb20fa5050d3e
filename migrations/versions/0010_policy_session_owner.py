"""policy session owner: the token that opened a delivery

``policy_sessions.token_id`` is the API token that opened the session; a robot token may read, act on
and close only its own sessions (another's is answered as unknown, 404), an admin token any. Sessions
opened before this revision (or without a token, authentication off) have none: an admin's to close.

Only a column is added (``ALTER TABLE ... ADD COLUMN``; no table is rebuilt, no foreign key: a deleted
token leaves the id behind, which no token then matches).

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-22 09:00:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("policy_sessions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("token_id", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("policy_sessions", schema=None) as batch_op:
        batch_op.drop_column("token_id")
