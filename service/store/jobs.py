"""Job rows: creation with idempotency, listing, cancellation, and the worker's claim/heartbeat/finish protocol.

The database owns job state. A worker *claims* a job with one conditional UPDATE (queued, or running
with a stale heartbeat), heartbeats while it runs, and finishes it with another conditional UPDATE
keyed on its worker id, so a worker that lost its claim can never overwrite a newer attempt.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

from sqlalchemy import and_, case, func, or_, select, update
from sqlalchemy import delete as sa_delete
from sqlalchemy.orm import Session

from service.store import outbox
from service.store.artifacts import StoredFile
from service.store.db import changed
from service.store.models import (
    ArtifactRow,
    CallbackOutbox,
    Delivery,
    ExportRow,
    Image,
    Job,
    JobInput,
    StageTiming,
    utcnow,
)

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
    """Delete a finished job's row and everything hanging off it (inputs, artifacts, timings, callbacks, exports)."""
    for table in (JobInput, ArtifactRow, StageTiming, Delivery, CallbackOutbox, ExportRow):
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
    """Queued jobs are cancelled now; running ones stop at their next stage boundary.

    One UPDATE decides on the row's status at that moment, not on the status this session read: a worker
    claiming the job in between cannot make the cancel disappear. It always sets ``cancel_requested``
    (which a claim and the worker's progress reports obey); ``cancelled`` only where the job is still queued,
    and then its callback is queued in the outbox.
    """
    now = utcnow()
    queued = Job.status == "queued"
    after = session.execute(
        update(Job)
        .where(Job.id == job.id, Job.status.in_(("queued", "running")))
        .values(
            cancel_requested=True,
            updated_at=now,
            status=case((queued, "cancelled"), else_=Job.status),
            finished_at=case((queued, now), else_=Job.finished_at),
            progress_stage=case((queued, "cancelled"), else_=Job.progress_stage),
        )
        .returning(Job.status, Job.callback_url)
        .execution_options(synchronize_session=False)
    ).first()
    if after is not None and after.status == "cancelled":  # it was queued: cancelled by this statement
        outbox.add(session, job.id, "cancelled", after.callback_url)
    session.flush()
    session.refresh(job)
    return job


def claim(
    session: Session, job_id: str, worker_id: str, *, stale_before: datetime, hard_limit_s: float | None = None
) -> Job | None:
    """Take the job for this worker: atomically, and only if queued or abandoned (stale heartbeat).

    ``hard_limit_s`` sets this attempt's ``deadline_at``. An abandoned job past its deadline is not taken
    again: its worker was killed by the hard time limit, and :func:`reap` fails it with a time-limit problem.
    """
    now = utcnow()
    abandoned = and_(
        Job.status == "running",
        Job.heartbeat_at < stale_before,
        or_(Job.deadline_at.is_(None), Job.deadline_at > now),
    )
    claimable = or_(Job.status == "queued", abandoned)
    deadline = None if hard_limit_s is None else now + timedelta(seconds=hard_limit_s)
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, claimable, Job.cancel_requested.is_(False), Job.attempts < Job.max_attempts)
        .values(
            status="running",
            attempts=Job.attempts + 1,
            worker_id=worker_id,
            started_at=now,
            heartbeat_at=now,
            deadline_at=deadline,
            updated_at=now,
            progress_stage="starting",
            progress_fraction=0.0,
            resends=0,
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


def finished_by(session: Session, job_id: str, worker_id: str, attempt: int) -> bool:
    """Whether attempt ``attempt`` of ``worker_id`` wrote the job's final state: a finish that committed while its
    connection dropped, so its writer never heard back."""
    owner = (Job.id == job_id, Job.worker_id == worker_id, Job.attempts == attempt, Job.status.in_(FINAL))
    return session.scalar(select(func.count()).select_from(Job).where(*owner)) == 1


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
    artifacts: tuple[int, list[StoredFile]] | None = None,
) -> bool:
    """Write the final state and queue its callback in the outbox, if this worker still owns the job.

    ``artifacts`` ``(attempt, files)``: the set that attempt stored becomes the job's (``artifact_attempt`` and the
    artifact rows) in the same transaction as the fenced UPDATE, so only the owner's set is ever switched to.
    """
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
    if artifacts is not None:
        values["artifact_attempt"] = artifacts[0]
    res = session.execute(
        update(Job).where(Job.id == job_id, Job.worker_id == worker_id, Job.status == "running").values(**values)
    )
    if res.rowcount != 1:
        return False
    job = session.get(Job, job_id)
    assert job is not None  # the UPDATE just matched it
    outbox.add(session, job_id, status, job.callback_url)
    for stage, seconds in (stage_seconds or {}).items():
        session.merge(StageTiming(job_id=job_id, stage=stage, pipeline=job.pipeline, seconds=seconds))
    if artifacts is not None:
        session.execute(sa_delete(ArtifactRow).where(ArtifactRow.job_id == job_id))
        session.add_all(
            ArtifactRow(job_id=job_id, name=f.name, media_type=f.media_type, size_bytes=f.size_bytes, sha256=f.sha256)
            for f in artifacts[1]
        )
    return True


def fail_unclaimable(session: Session, job_id: str, error: dict[str, Any], *, stale_before: datetime) -> bool:
    """Fail a job that can never run again (attempts exhausted) unless it reached a final state or is alive again.

    Guarded like the re-queue in :func:`reap`: a running job whose heartbeat came back since it was found stale
    (a worker that was only slow) is left to finish.
    """
    now = utcnow()
    res = session.execute(
        update(Job)
        .where(
            Job.id == job_id,
            or_(Job.status == "queued", and_(Job.status == "running", Job.heartbeat_at < stale_before)),
        )
        .values(status="failed", error=error, finished_at=now, updated_at=now, progress_stage="failed")
    )
    if res.rowcount != 1:
        return False
    outbox.add(session, job_id, "failed", session.scalar(select(Job.callback_url).where(Job.id == job_id)))
    return True


#: Re-sends of a queued job's run message back off 1, 2, 4 … up to this many doublings × ``requeue_after_s``.
MAX_RESEND_DOUBLINGS = 6


@dataclass(frozen=True)
class ReapPlan:
    requeue: list[str]
    exhausted: list[str]
    cancelled: list[str]
    stale_before: datetime
    timed_out: list[str]  # failed with a time-limit problem (their attempt's hard limit killed the worker)

    @property
    def finalized(self) -> list[str]:
        """Jobs this pass moved to a final state (their callback is due, their scratch can go)."""
        return self.cancelled + self.timed_out


def reap(
    session: Session,
    *,
    heartbeat_timeout_s: float,
    requeue_after_s: float,
    time_limit_error: dict[str, Any] | None = None,
) -> ReapPlan:
    """Find abandoned work: running jobs with a stale heartbeat, queued jobs whose message may be lost.

    Stale running jobs go back to ``queued`` (or fail when their attempts are used up; or are
    cancelled when a cancel was requested; or fail with ``time_limit_error`` once past their attempt's
    ``deadline_at``, attempts unchanged). Returns the ids to enqueue again.

    A queued job's message is sent again ``requeue_after_s`` after it was last sent, then after twice, four
    times … that (``jobs.resends`` counts them; a claim resets it), so a long backlog that is only slow is not
    multiplied. Each row is taken by one conditional UPDATE on the ``enqueued_at`` this pass read: of several
    API replicas reaping at once, one sends.
    """
    now = utcnow()
    stale_before = now - timedelta(seconds=heartbeat_timeout_s)
    requeue: list[str] = []
    exhausted: list[str] = []
    cancelled: list[str] = []
    timed_out: list[str] = []
    stale = session.scalars(select(Job).where(Job.status == "running", Job.heartbeat_at < stale_before)).all()
    for job in stale:
        if job.cancel_requested:
            values: dict[str, Any] = dict(status="cancelled", finished_at=now, progress_stage="cancelled")
            bucket = cancelled
        elif job.deadline_at is not None and _aware(job.deadline_at) <= now:
            error = time_limit_error or {"type": "time-limit"}
            values = dict(status="failed", error=error, finished_at=now, progress_stage="failed")
            bucket = timed_out
        elif job.attempts >= job.max_attempts:
            exhausted.append(job.id)
            continue
        else:
            values = dict(status="queued", worker_id=None, enqueued_at=now, resends=0, progress_stage="requeued")
            bucket = requeue
        res = session.execute(
            update(Job)
            .where(Job.id == job.id, Job.status == "running", Job.heartbeat_at == job.heartbeat_at)
            .values(updated_at=now, **values)
        )
        if res.rowcount == 1:
            bucket.append(job.id)
            if values["status"] != "queued":
                outbox.add(session, job.id, values["status"], job.callback_url)
    # a message last sent before this is presumed lost: requeue_after_s × 2**resends ago (capped)
    lost_before = case(
        *((Job.resends == k, now - timedelta(seconds=requeue_after_s * 2**k)) for k in range(MAX_RESEND_DOUBLINGS)),
        else_=now - timedelta(seconds=requeue_after_s * 2**MAX_RESEND_DOUBLINGS),
    )
    candidates = session.execute(
        select(Job.id, Job.enqueued_at).where(Job.status == "queued", Job.enqueued_at < lost_before)
    ).all()
    for job_id, enqueued_at in candidates:
        res = session.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "queued", Job.enqueued_at == enqueued_at)
            .values(enqueued_at=now, resends=Job.resends + 1)
        )
        if changed(res) == 1:
            requeue.append(job_id)
    return ReapPlan(
        requeue=requeue, exhausted=exhausted, cancelled=cancelled, stale_before=stale_before, timed_out=timed_out
    )


def _aware(moment: datetime) -> datetime:
    """A stored timestamp as aware UTC (SQLite hands back naive ones)."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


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


def artifacts(session: Session, job_id: str) -> list[ArtifactRow]:
    """The job's artifact rows, by name."""
    return list(session.scalars(select(ArtifactRow).where(ArtifactRow.job_id == job_id).order_by(ArtifactRow.name)))


def artifact(session: Session, job_id: str, name: str) -> ArtifactRow | None:
    return session.get(ArtifactRow, (job_id, name))
