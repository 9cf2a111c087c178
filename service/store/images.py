"""Image rows: insert, read within a tenant, delete unless a job still needs the image."""

from __future__ import annotations

from sqlalchemy import and_, or_, select
from sqlalchemy import delete as sql_delete
from sqlalchemy.orm import Session

from service.store.jobs import decode_cursor, encode_cursor
from service.store.models import Image, Job, JobInput


def get(session: Session, tenant: str, image_id: str) -> Image | None:
    return session.scalar(select(Image).where(Image.id == image_id, Image.tenant == tenant))


def list_page(
    session: Session,
    tenant: str,
    *,
    study_instance_uid: str | None = None,
    series_instance_uid: str | None = None,
    modality: str | None = None,
    cursor: str | None = None,
    limit: int = 20,
) -> tuple[list[Image], str | None]:
    """The tenant's images newest first, keyset-paginated on (created_at, id) like jobs.

    Raises ``ValueError`` on a cursor this service did not issue.
    """
    query = select(Image).where(Image.tenant == tenant)
    if study_instance_uid:
        query = query.where(Image.study_instance_uid == study_instance_uid)
    if series_instance_uid:
        query = query.where(Image.series_instance_uid == series_instance_uid)
    if modality:
        query = query.where(Image.modality == modality)
    if cursor:
        created, image_id = decode_cursor(cursor)
        query = query.where(or_(Image.created_at < created, and_(Image.created_at == created, Image.id < image_id)))
    rows = list(session.scalars(query.order_by(Image.created_at.desc(), Image.id.desc()).limit(limit + 1)))
    next_cursor = encode_cursor(rows[limit - 1]) if len(rows) > limit else None
    return rows[:limit], next_cursor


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
