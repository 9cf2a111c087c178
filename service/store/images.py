"""Image rows: insert, read within a tenant, delete unless a job still needs the image."""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import delete as sql_delete
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.store.models import Image, Job, JobInput


def get(session: Session, tenant: str, image_id: str) -> Image | None:
    return session.scalar(select(Image).where(Image.id == image_id, Image.tenant == tenant))


def in_use(session: Session, image_id: str) -> bool:
    """True while a queued or running job takes the image as input."""
    query = (
        select(Job.id)
        .join(JobInput, JobInput.job_id == Job.id)
        .where(JobInput.image_id == image_id, Job.status.in_(("queued", "running")))
        .limit(1)
    )
    return session.scalar(query) is not None


def delete(session: Session, image: Image) -> None:
    """Remove the row; finished jobs keep their inputs' ids in ``jobs.inputs`` but lose the link."""
    session.execute(sql_delete(JobInput).where(JobInput.image_id == image.id))
    session.execute(sql_delete(Image).where(Image.id == image.id))


def created_before(session: Session, cutoff: datetime) -> list[Image]:
    """Images older than ``cutoff`` that no queued or running job needs (retention)."""
    rows = session.scalars(select(Image).where(Image.created_at < cutoff)).all()
    return [row for row in rows if not in_use(session, row.id)]
