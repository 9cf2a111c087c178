"""Job lifecycle: re-sends of a queued job's message counted (backoff); each attempt's hard time limit; artifact sets per attempt

Revision ID: 0003_lifecycle
Revises: 0002_pacs
"""

from alembic import op
import sqlalchemy as sa


revision = "0003_lifecycle"
down_revision = "0002_pacs"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("resends", sa.Integer(), server_default="0", nullable=False))
        batch_op.add_column(sa.Column("deadline_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("artifact_attempt", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("artifact_attempt")
        batch_op.drop_column("deadline_at")
        batch_op.drop_column("resends")
