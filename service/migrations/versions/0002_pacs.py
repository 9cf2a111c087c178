"""PACS integration: images carry their StudyInstanceUID; images listed newest first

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


def downgrade() -> None:
    with op.batch_alter_table("images", schema=None) as batch_op:
        batch_op.drop_index("ix_images_tenant_created")
        batch_op.drop_index(batch_op.f("ix_images_study_instance_uid"))
        batch_op.drop_column("study_instance_uid")
