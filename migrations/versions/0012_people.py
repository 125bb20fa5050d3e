"""people: who signs in, and who made each record

``people`` holds a name and a role (a group of scopes). ``api_tokens`` gains ``kind`` (``token``, ``link``:
a sign-in link, ``session``: the browser sign-in a link was redeemed for), ``person_id`` and
``expires_at``. The records a person makes name them: ``demo_sessions.uploaded_by``, ``episodes.notes_by``,
``episode_spans.author_person_id``, ``deployments.deployed_by`` and ``override_person_id`` (each a name and a
plain person id). Rows from before this revision keep what they had (null where nothing was recorded).

Only ``api_tokens`` is rebuilt on SQLite (for its foreign key to ``people``); elsewhere columns are added.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-22 08:20:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

ADDED = {
    "demo_sessions": [("uploaded_by", sa.String(100)), ("uploaded_by_person_id", sa.Integer())],
    "episodes": [("notes_by", sa.String(100)), ("notes_by_person_id", sa.Integer())],
    "episode_spans": [("author_person_id", sa.Integer())],
    "deployments": [("override_person_id", sa.Integer()), ("deployed_by", sa.String(100)),
                    ("deployed_by_person_id", sa.Integer())],
}


def upgrade() -> None:
    op.create_table(
        "people",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("role", sa.String(20), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_people")),
        sa.UniqueConstraint("name", name=op.f("uq_people_name")),
    )
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.add_column(sa.Column("kind", sa.String(10), server_default="token", nullable=False))
        batch_op.add_column(sa.Column("person_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("expires_at", sa.DateTime(), nullable=True))
        batch_op.create_index(batch_op.f("ix_api_tokens_person_id"), ["person_id"], unique=False)
        batch_op.create_foreign_key(batch_op.f("fk_api_tokens_person_id_people"), "people", ["person_id"], ["id"])
    for table, columns in ADDED.items():
        with op.batch_alter_table(table, schema=None) as batch_op:
            for name, type_ in columns:
                batch_op.add_column(sa.Column(name, type_, nullable=True))


def downgrade() -> None:
    for table, columns in ADDED.items():
        with op.batch_alter_table(table, schema=None) as batch_op:
            for name, _ in reversed(columns):
                batch_op.drop_column(name)
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_api_tokens_person_id_people"), type_="foreignkey")
        batch_op.drop_index(batch_op.f("ix_api_tokens_person_id"))
        batch_op.drop_column("expires_at")
        batch_op.drop_column("person_id")
        batch_op.drop_column("kind")
    op.drop_table("people")
