"""Job lifecycle and respond-async uploads: re-sends of a queued job's message counted (backoff); each attempt's hard time limit; artifact sets per attempt; the callback outbox; images.status and images.error (pending uploads)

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
    op.create_table(
        "callback_outbox",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("job_id", sa.String(length=36), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("next_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("sent_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("callback_outbox", schema=None) as batch_op:
        batch_op.create_index("ix_callback_outbox_state_next", ["state", "next_at"], unique=False)
        batch_op.create_index(batch_op.f("ix_callback_outbox_job_id"), ["job_id"], unique=False)
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("resends", sa.Integer(), server_default="0", nullable=False))
        batch_op.add_column(sa.Column("deadline_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("artifact_attempt", sa.Integer(), nullable=True))


    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.add_column(sa.Column("status", sa.String(length=16), server_default="ready", nullable=False))
        batch_op.add_column(sa.Column("error", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.drop_column("error")
        batch_op.drop_column("status")
    op.drop_table("callback_outbox")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("artifact_attempt")
        batch_op.drop_column("deadline_at")
        batch_op.drop_column("resends")
