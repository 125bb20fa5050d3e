"""blob journal in the database: all-or-nothing blob batches without flock

``blob_journal`` lists the blob keys each batch is storing (``backend/blobs.py``): a row is committed
before its put, under a database lock (PostgreSQL's advisory lock, SQLite's write lock) that the
check-then-delete of a failed or killed batch also takes. It replaces ``data/journals/*.journal`` and its
``flock``, which no process on another host (or on an object store) shares; journal files left by a
deployment before this revision are taken in at start-up (``BlobJournal.adopt_files``).

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-22 11:15:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "blob_journal",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("batch", sa.String(32), nullable=False),
        sa.Column("key", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_blob_journal")),
    )
    op.create_index(op.f("ix_blob_journal_batch"), "blob_journal", ["batch"], unique=False)
    op.create_index(op.f("ix_blob_journal_key"), "blob_journal", ["key"], unique=False)


def downgrade() -> None:
    op.drop_index(op.f("ix_blob_journal_key"), table_name="blob_journal")
    op.drop_index(op.f("ix_blob_journal_batch"), table_name="blob_journal")
    op.drop_table("blob_journal")
