"""selection: how the policy picks its action from π, on evaluations and deployments

``evaluations.selection`` says whether the deliveries took the greedy action (the paper's evaluation)
or drew it from π; ``deployments.selection`` says which of the two the policy endpoint serves. The gate
judges a deployment on the latest evaluation of its selection. Every row before this revision was
greedy, which is what the server default gives them.

Only columns are added (``ALTER TABLE ... ADD COLUMN``; no table is rebuilt).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-21 13:50:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

TABLES = ("evaluations", "deployments")


def upgrade() -> None:
    for table in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column("selection", sa.String(length=10), server_default="greedy", nullable=False))


def downgrade() -> None:
    for table in TABLES:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_column("selection")
