"""deployment gate and single-use viewer tickets

The deployment gate (docs/api.md, "Deployment gate"): how each deployment got through (``gate``: passed,
overridden; rows from before are ``unchecked``), the evaluation it judged, its verdict, and for an
override who (token name and id) and why. Evaluations record their torque-stop rate (older rows: NULL,
which the gate does not accept — evaluate again or override). ``used_viewer_tickets``: a viewer ticket
opens once.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16 14:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("torque_stop_rate", sa.Float(), nullable=True))
    with op.batch_alter_table("deployments", schema=None) as batch_op:
        batch_op.add_column(sa.Column("gate", sa.String(length=20), nullable=False, server_default="unchecked"))
        batch_op.add_column(sa.Column("evaluation_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("gate_report", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("override_by", sa.String(length=100), nullable=True))
        batch_op.add_column(sa.Column("override_token_id", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("override_reason", sa.Text(), nullable=True))
        batch_op.create_foreign_key(batch_op.f("fk_deployments_evaluation_id_evaluations"), "evaluations",
                                    ["evaluation_id"], ["id"], ondelete="SET NULL")
    with op.batch_alter_table("deployments", schema=None) as batch_op:
        batch_op.alter_column("gate", server_default=None)
    op.create_table(
        "used_viewer_tickets",
        sa.Column("nonce", sa.String(length=64), nullable=False),
        sa.Column("expires_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("nonce", name=op.f("pk_used_viewer_tickets")),
    )
    with op.batch_alter_table("used_viewer_tickets", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_used_viewer_tickets_expires_at"), ["expires_at"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("used_viewer_tickets", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_used_viewer_tickets_expires_at"))
    op.drop_table("used_viewer_tickets")
    with op.batch_alter_table("deployments", schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f("fk_deployments_evaluation_id_evaluations"), type_="foreignkey")
        batch_op.drop_column("override_reason")
        batch_op.drop_column("override_token_id")
        batch_op.drop_column("override_by")
        batch_op.drop_column("gate_report")
        batch_op.drop_column("evaluation_id")
        batch_op.drop_column("gate")
    with op.batch_alter_table("evaluations", schema=None) as batch_op:
        batch_op.drop_column("torque_stop_rate")
