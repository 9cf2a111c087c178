"""PACS integration: images carry their StudyInstanceUID, images listed newest first; series received over DIMSE;
jobs' export nodes, route and study; export records

Revision ID: 0002_pacs
Revises: 0001
"""

from alembic import op
import sqlalchemy as sa


revision = "0002_pacs"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.add_column(sa.Column("study_instance_uid", sa.String(length=64), nullable=True))
        batch_op.create_index(batch_op.f("ix_images_study_instance_uid"), ["study_instance_uid"], unique=False)
        batch_op.create_index("ix_images_tenant_created", ["tenant", "created_at", "id"], unique=False)
    op.create_table(
        "received_series",
        sa.Column("id", sa.String(length=36), nullable=False),
        sa.Column("tenant", sa.String(length=128), nullable=False),
        sa.Column("calling_ae", sa.String(length=16), nullable=False),
        sa.Column("study_instance_uid", sa.String(length=64), nullable=False),
        sa.Column("series_instance_uid", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("instances", sa.Integer(), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("image_id", sa.String(length=36), nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("first_received_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("last_received_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("received_series", schema=None) as batch_op:
        batch_op.create_index("ix_received_series_status_last", ["status", "last_received_at"], unique=False)
        batch_op.create_index(batch_op.f("ix_received_series_study_instance_uid"), ["study_instance_uid"], unique=False)


    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("export", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("route", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("study_instance_uid", sa.String(length=64), nullable=True))
        batch_op.create_index(batch_op.f("ix_jobs_study_instance_uid"), ["study_instance_uid"], unique=False)
    op.create_table(
        "exports",
        sa.Column("job_id", sa.String(length=36), nullable=False),
        sa.Column("node", sa.String(length=64), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("sop_instance_uids", sa.JSON(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("job_id", "node"),
    )


def downgrade() -> None:
    op.drop_table("exports")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_jobs_study_instance_uid"))
        batch_op.drop_column("study_instance_uid")
        batch_op.drop_column("route")
        batch_op.drop_column("export")
    op.drop_table("received_series")
    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.drop_index("ix_images_tenant_created")
        batch_op.drop_index(batch_op.f("ix_images_study_instance_uid"))
        batch_op.drop_column("study_instance_uid")
