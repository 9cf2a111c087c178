"""Job rows: creation with idempotency, listing, cancellation, and the worker's claim/heartbeat/finish protocol.

The database owns job state. A worker *claims* a job with one conditional UPDATE (queued, or running
with a stale heartbeat), heartbeats while it runs, and finishes it with another conditional UPDATE
keyed on its worker id, so a worker that lost its claim can never overwrite a newer attempt.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, func, or_, select, update
from sqlalchemy import delete as sa_delete
from sqlalchemy.orm import Session

from service.store.artifacts import StoredFile
from service.store.models import ArtifactRow, Delivery, ExportRow, Image, Job, JobInput, StageTiming, utcnow

FINAL = frozenset({"succeeded", "failed", "cancelled"})
STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with a different request body."""


@dataclass(frozen=True)
class NewJob:
    tenant: str
    pipeline: str
    inputs: dict[str, Any]
    params: dict[str, Any]
    input_images: dict[str, str]  # role -> image id
    callback_url: str | None
    idempotency_key: str | None
    request_hash: str
    max_attempts: int
    export: list[str] | None = None
    route: str | None = None
    study_instance_uid: str | None = None


def create(session: Session, job_id: str, new: NewJob) -> tuple[Job, bool]:
    """Insert a queued job; returns ``(job, created)``. A repeated key with the same body returns the first job."""
    if new.idempotency_key is not None:
        existing = by_idempotency_key(session, new.tenant, new.idempotency_key)
        if existing is not None:
            if existing.request_hash != new.request_hash:
                raise IdempotencyConflict
            return existing, False
    now = utcnow()
    job = Job(
        id=job_id,
        tenant=new.tenant,
        pipeline=new.pipeline,
        status="queued",
        inputs=new.inputs,
        params=new.params,
        callback_url=new.callback_url,
        idempotency_key=new.idempotency_key,
        request_hash=new.request_hash,
        max_attempts=new.max_attempts,
        export=new.export,
        route=new.route,
        study_instance_uid=new.study_instance_uid,
        created_at=now,
        enqueued_at=now,
        updated_at=now,
    )
    session.add(job)
    session.add_all(
        JobInput(job_id=job_id, role=role, image_id=image_id) for role, image_id in new.input_images.items()
    )
    session.flush()
    return job, True


def by_idempotency_key(session: Session, tenant: str, key: str) -> Job | None:
    return session.scalar(select(Job).where(Job.tenant == tenant, Job.idempotency_key == key))


def count_active(session: Session, tenant: str) -> int:
    """The tenant's queued and running jobs."""
    return (
        session.scalar(
            select(func.count()).select_from(Job).where(Job.tenant == tenant, Job.status.in_(("queued", "running")))
        )
        or 0
    )


def delete(session: Session, job: Job) -> None:
    """Delete a finished job's row and everything hanging off it (inputs, artifacts, timings, deliveries, exports)."""
    for table in (JobInput, ArtifactRow, StageTiming, Delivery, ExportRow):
        session.execute(sa_delete(table).where(table.job_id == job.id))
    session.delete(job)


def finished_before(session: Session, cutoff: datetime) -> list[str]:
    """Ids of final jobs that finished before ``cutoff`` (retention)."""
    return list(session.scalars(select(Job.id).where(Job.status.in_(FINAL), Job.finished_at < cutoff)))


def by_id(session: Session, job_id: str) -> Job | None:
    """Any tenant's job (for workers; the API always goes through :func:`get`)."""
    return session.get(Job, job_id)


def get(session: Session, tenant: str, job_id: str) -> Job | None:
    return session.scalar(select(Job).where(Job.id == job_id, Job.tenant == tenant))


def encode_cursor(row: Any) -> str:
    """An opaque cursor for a row with ``created_at`` and ``id`` (jobs, images)."""
    raw = json.dumps([row.created_at.isoformat(), row.id]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[datetime, str]:
    """Raises ``ValueError`` on a cursor this service did not issue."""
    try:
        created, job_id = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
        return datetime.fromisoformat(created), str(job_id)
    except Exception as exc:
        msg = "cursor is not one this service issued"
        raise ValueError(msg) from exc


def keyset(query: Any, model: Any, *, cursor: str | None, limit: int) -> Any:
    """``query`` over ``model`` (a table with ``created_at`` and ``id``) after ``cursor``, newest first, ``limit + 1`` rows.

    The extra row tells whether there is a next page. Raises ``ValueError`` on a cursor this service did not issue.
    """
    if cursor:
        created, row_id = decode_cursor(cursor)
        query = query.where(or_(model.created_at < created, and_(model.created_at == created, model.id < row_id)))
    return query.order_by(model.created_at.desc(), model.id.desc()).limit(limit + 1)


def keyset_page(
    session: Session, query: Any, model: Any, *, cursor: str | None, limit: int
) -> tuple[list[Any], str | None]:
    """One page of ``query`` over ``model`` (see :func:`keyset`) and the cursor of the next page."""
    return split_page(list(session.scalars(keyset(query, model, cursor=cursor, limit=limit))), limit)


def split_page(rows: list[Any], limit: int) -> tuple[list[Any], str | None]:
    """The ``limit + 1`` rows of :func:`keyset` -> the page's ``limit`` rows and the next page's cursor (or ``None``)."""
    return rows[:limit], encode_cursor(rows[limit - 1]) if len(rows) > limit else None


def request_cancel(session: Session, job: Job) -> Job:
    """Queued jobs are cancelled now; running ones stop at their next stage boundary."""
    now = utcnow()
    if job.status == "queued":
        session.execute(
            update(Job)
            .where(Job.id == job.id, Job.status == "queued")
            .values(status="cancelled", finished_at=now, updated_at=now, progress_stage="cancelled")
        )
    elif job.status == "running":
        session.execute(update(Job).where(Job.id == job.id).values(cancel_requested=True, updated_at=now))
    session.flush()
    session.refresh(job)
    return job


def claim(session: Session, job_id: str, worker_id: str, *, stale_before: datetime) -> Job | None:
    """Take the job for this worker: atomically, and only if queued or abandoned (stale heartbeat)."""
    now = utcnow()
    claimable = or_(Job.status == "queued", and_(Job.status == "running", Job.heartbeat_at < stale_before))
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, claimable, Job.cancel_requested.is_(False), Job.attempts < Job.max_attempts)
        .values(
            status="running",
            attempts=Job.attempts + 1,
            worker_id=worker_id,
            started_at=now,
            heartbeat_at=now,
            updated_at=now,
            progress_stage="starting",
            progress_fraction=0.0,
        )
        # The database decides; objects already in this session are refreshed from it, not evaluated
        # in Python (SQLite hands back naive datetimes, which cannot be compared with aware ones).
        .execution_options(synchronize_session="fetch")
    )
    session.flush()
    if result.rowcount != 1:
        return None
    return session.get(Job, job_id, populate_existing=True)


def heartbeat(session: Session, job_id: str, worker_id: str) -> bool:
    """Refresh the claim; False when another attempt owns the job now."""
    now = utcnow()
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
        .values(heartbeat_at=now)
    )
    return result.rowcount == 1


def set_progress(session: Session, job_id: str, worker_id: str, stage: str, fraction: float) -> bool | None:
    """Record progress and heartbeat; returns whether cancellation was requested (None: claim lost)."""
    now = utcnow()
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running")
        .values(progress_stage=stage, progress_fraction=fraction, heartbeat_at=now, updated_at=now)
    )
    if result.rowcount != 1:
        return None
    return bool(session.scalar(select(Job.cancel_requested).where(Job.id == job_id)))


def finish(
    session: Session,
    job_id: str,
    worker_id: str,
    *,
    status: str,
    result: dict[str, Any] | None = None,
    error: dict[str, Any] | None = None,
    log: str | None = None,
    stage_seconds: dict[str, float] | None = None,
) -> bool:
    """Write the final state, if this worker still owns the job."""
    now = utcnow()
    fraction = 1.0 if status == "succeeded" else None
    values: dict[str, Any] = dict(
        status=status,
        result=result,
        error=error,
        finished_at=now,
        updated_at=now,
        heartbeat_at=now,
        progress_stage=status,
    )
    if fraction is not None:
        values["progress_fraction"] = fraction
    if log is not None:
        values["log"] = log
    res = session.execute(
        update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running").values(**values)
    )
    if res.rowcount != 1:
        return False
    job = session.get(Job, job_id)
    for stage, seconds in (stage_seconds or {}).items():
        session.merge(StageTiming(job_id=job_id, stage=stage, pipeline=job.pipeline, seconds=seconds))
    return True


def fail_unclaimable(session: Session, job_id: str, error: dict[str, Any]) -> bool:
    """Fail a job that can never run again (attempts exhausted) unless it already reached a final state."""
    now = utcnow()
    res = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.status.in_(("queued", "running")))
        .values(status="failed", error=error, finished_at=now, updated_at=now, progress_stage="failed")
    )
    return res.rowcount == 1


@dataclass(frozen=True)
class ReapPlan:
    requeue: list[str]
    exhausted: list[str]
    cancelled: list[str]


def reap(session: Session, *, heartbeat_timeout_s: float, requeue_after_s: float) -> ReapPlan:
    """Find abandoned work: running jobs with a stale heartbeat, queued jobs whose message may be lost.

    Stale running jobs go back to ``queued`` (or fail when their attempts are used up; or are
    cancelled when a cancel was requested). Returns the ids to enqueue again.
    """
    now = utcnow()
    stale_before = now - timedelta(seconds=heartbeat_timeout_s)
    requeue: list[str] = []
    exhausted: list[str] = []
    cancelled: list[str] = []
    stale = session.scalars(select(Job).where(Job.status == "running", Job.heartbeat_at < stale_before)).all()
    for job in stale:
        if job.cancel_requested:
            values = dict(status="cancelled", finished_at=now, progress_stage="cancelled")
            bucket = cancelled
        elif job.attempts >= job.max_attempts:
            exhausted.append(job.id)
            continue
        else:
            values = dict(status="queued", worker_id=None, enqueued_at=now, progress_stage="requeued")
            bucket = requeue
        res = session.execute(
            update(Job)
            .where(Job.id == job.id, Job.status == "running", Job.heartbeat_at == job.heartbeat_at)
            .values(updated_at=now, **values)
        )
        if res.rowcount == 1:
            bucket.append(job.id)
    lost_before = now - timedelta(seconds=requeue_after_s)
    for job in session.scalars(select(Job).where(Job.status == "queued", Job.enqueued_at < lost_before)).all():
        session.execute(update(Job).where(Job.id == job.id, Job.status == "queued").values(enqueued_at=now))
        requeue.append(job.id)
    return ReapPlan(requeue=requeue, exhausted=exhausted, cancelled=cancelled)


def counts_by_status(session: Session) -> dict[str, int]:
    rows = session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
    return {status: 0 for status in STATUSES} | {status: int(n) for status, n in rows}


def stage_duration_totals(session: Session) -> list[tuple[str, str, float, int]]:
    """``(pipeline, stage, total seconds, count)`` over all finished jobs."""
    rows = session.execute(
        select(StageTiming.pipeline, StageTiming.stage, func.sum(StageTiming.seconds), func.count()).group_by(
            StageTiming.pipeline, StageTiming.stage
        )
    ).all()
    return [(p, s, float(t or 0.0), int(n)) for p, s, t, n in rows]


def record_delivery(session: Session, delivery: Delivery) -> None:
    session.add(delivery)


def deliveries(session: Session, job_id: str) -> list[Delivery]:
    return list(session.scalars(select(Delivery).where(Delivery.job_id == job_id).order_by(Delivery.id)))


def input_images(session: Session, job_id: str) -> dict[str, tuple[str, dict[str, Any]]]:
    """The job's inputs: role (``"fixed"``, ``"dsa[0]"``, …) -> (image id, the image's stored meta)."""
    rows = session.execute(
        select(JobInput.role, Image.id, Image.meta)
        .join(Image, Image.id == JobInput.image_id)
        .where(JobInput.job_id == job_id)
    ).all()
    return {role: (image_id, meta) for role, image_id, meta in rows}


def replace_artifacts(session: Session, job_id: str, stored: list[StoredFile]) -> None:
    """Record ``stored`` as the job's artifacts, dropping rows of an earlier attempt."""
    session.execute(sa_delete(ArtifactRow).where(ArtifactRow.job_id == job_id))
    session.add_all(
        ArtifactRow(job_id=job_id, name=f.name, media_type=f.media_type, size_bytes=f.size_bytes, sha256=f.sha256)
        for f in stored
    )


def artifacts(session: Session, job_id: str) -> list[ArtifactRow]:
    """The job's artifact rows, by name."""
    return list(session.scalars(select(ArtifactRow).where(ArtifactRow.job_id == job_id).order_by(ArtifactRow.name)))


def artifact(session: Session, job_id: str, name: str) -> ArtifactRow | None:
    return session.get(ArtifactRow, (job_id, name))
