"""run spec: the resolved training config on the job row

``training_jobs.config`` keeps the job's run spec — algorithm, preset, overrides and seed resolved once
into the library's ``TrainConfig`` (``to_dict``) when the job is created — which the worker writes whole
to a file for ``casog train --spec`` (issue 12 item 2). Jobs queued before have NULL here and are
resolved from their preset and overrides when they run (``jobs.run_spec``), as they were validated then.

Only a column is added (``ALTER TABLE ... ADD COLUMN``; no table is rebuilt).

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 20:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("training_jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("config", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("training_jobs", schema=None) as batch_op:
        batch_op.drop_column("config")
