"""Image rows: insert, read within a tenant, delete unless a job still needs the image."""

from __future__ import annotations

import uuid
from datetime import datetime
from typing import Any, cast

from sqlalchemy import CursorResult, select, update
from sqlalchemy import delete as sql_delete
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.store.artifacts import ArtifactStore
from service.store.db import changed
from service.store.jobs import FINAL, keyset_page
from service.store.models import Image, Job, JobInput, ReceivedSeries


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


class ImageInUse(Exception):
    """A queued or running job links the image (the database's foreign key refused its deletion)."""


def delete(session: Session, image: Image) -> None:
    """Remove the row and the ``received_series`` rows that became it (they name the patient's study and
    series UIDs); finished jobs keep their inputs' ids in ``jobs.inputs`` but lose the link.

    Only finished jobs' links are removed: the link of a job created since the caller's :func:`in_use` check
    stays, and its foreign key makes the delete fail with :class:`ImageInUse` (the session is rolled back)
    instead of leaving that job without its input.
    """
    finished = select(Job.id).where(Job.status.in_(FINAL))
    try:
        session.execute(sql_delete(JobInput).where(JobInput.image_id == image.id, JobInput.job_id.in_(finished)))
        session.execute(sql_delete(ReceivedSeries).where(ReceivedSeries.image_id == image.id))
        session.execute(sql_delete(Image).where(Image.id == image.id))
        session.flush()
    except IntegrityError as exc:
        session.rollback()
        raise ImageInUse(image.id) from exc


def settle(
    factory: sessionmaker[Session],
    image_id: str,
    *,
    ready: Image | None,
    error: dict[str, Any] | None,
    store: ArtifactStore,
) -> None:
    """A pending image becomes ``ready`` with ``ready``'s kind, modality and meta, or ``failed`` with ``error``.

    When the row is no longer pending (gone), the stored folder of ``ready`` is removed: nothing is left unowned.
    """
    if ready is not None:
        values: dict[str, Any] = dict(
            status="ready",
            kind=ready.kind,
            modality=ready.modality,
            meta=ready.meta,
            n_files=ready.n_files,
            series_instance_uid=ready.series_instance_uid,
            study_instance_uid=ready.study_instance_uid,
        )
    else:
        values = dict(status="failed", error=error)
    with factory() as session:
        res = session.execute(update(Image).where(Image.id == image_id, Image.status == "pending").values(**values))
        session.commit()
    if changed(res) != 1 and ready is not None:
        store.delete_image(image_id)


def fail_abandoned(factory: sessionmaker[Session], store: ArtifactStore, error: dict[str, Any]) -> list[str]:
    """Fail with ``error`` every pending image whose ingest died with its process; returns their ids.

    A pending image's staging folder is named by its id and locked by the process ingesting it until the
    image is settled (:func:`service.uploads.pending_image`), so a pending image whose folder no live process
    holds will never settle. A live process's pending upload — this one's or another's sharing the data
    folder — keeps its lock and is left alone.
    """
    with factory() as session:
        pending = session.scalars(select(Image.id).where(Image.status == "pending")).all()
    abandoned = [image_id for image_id in pending if not store.staging_held(_staging_name(image_id))]
    for image_id in abandoned:
        settle(factory, image_id, ready=None, error=error, store=store)
    return abandoned


def _staging_name(image_id: str) -> str:
    """The staging folder name of a pending image (its id's 32 hex digits); ``""`` for an id that is no UUID."""
    try:
        return uuid.UUID(image_id).hex
    except ValueError:
        return ""


def delete_failed_series_before(session: Session, cutoff: datetime) -> int:
    """Remove the ``failed`` ``received_series`` rows last touched before ``cutoff`` (retention); returns how many.

    A stored series' row goes with its image (:func:`delete`); a failed one has no image to go with.
    """
    query = sql_delete(ReceivedSeries).where(
        ReceivedSeries.status == "failed", ReceivedSeries.last_received_at < cutoff
    )
    result = cast(CursorResult, session.execute(query))  # a DELETE's result is a cursor result: it has rowcount
    return result.rowcount or 0


def created_before(session: Session, cutoff: datetime) -> list[Image]:
    """Images older than ``cutoff`` that no queued or running job needs (retention)."""
    rows = session.scalars(select(Image).where(Image.created_at < cutoff)).all()
    return [row for row in rows if not in_use(session, row.id)]
