"""Image rows: insert, read within a tenant, delete unless a job still needs the image."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import delete as sql_delete
from sqlalchemy import select
from sqlalchemy.orm import Session

from service.store.artifacts import ArtifactStore
from service.store.jobs import keyset_page
from service.store.models import Image, Job, JobInput


def get(session: Session, tenant: str, image_id: str) -> Image | None:
    return session.scalar(select(Image).where(Image.id == image_id, Image.tenant == tenant))


def new(
    *, image_id: str, tenant: str, meta: Any, meta_json: dict[str, Any], sha256: str, size_bytes: int, n_files: int
) -> Image:
    """The row of a validated image; ``meta`` is its ImageMeta (kind, modality, series and study UIDs)."""
    return Image(
        id=image_id,
        tenant=tenant,
        kind=meta.kind,
        modality=meta.modality,
        meta=meta_json,
        sha256=sha256,
        size_bytes=size_bytes,
        n_files=n_files,
        series_instance_uid=meta.series_instance_uid,
        study_instance_uid=meta.study_instance_uid,
    )


def commit_new(session: Session, row: Image, store: ArtifactStore) -> None:
    """Insert and commit ``row``; on failure roll back and delete its stored image folder (nothing half-written)."""
    try:
        session.add(row)
        session.commit()
    except BaseException:
        session.rollback()
        store.delete_image(row.id)
        raise


def commit_with_links(session: Session, job_id: str, rows: dict[str, Image], store: ArtifactStore) -> None:
    """Insert the image ``rows`` and link each to the job as its role (``{role: row}``), in one transaction; on
    failure roll back and delete their stored image folders."""
    try:
        session.add_all(rows.values())
        session.flush()
        session.add_all(JobInput(job_id=job_id, role=role, image_id=row.id) for role, row in rows.items())
        session.commit()
    except BaseException:
        session.rollback()
        for row in rows.values():
            store.delete_image(row.id)
        raise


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
    return keyset_page(session, query, Image, cursor=cursor, limit=limit)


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
