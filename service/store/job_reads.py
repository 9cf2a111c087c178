"""The public job record read with prebuilt Core statements: the hot read path of ``GET /v1/jobs[/{id}]``.

The ORM read of one job cost three queries (the job, then its exports and its deliveries loaded as
pydantic walked the object) and about 2.5 ms of Python per request (py-spy under ``hey -c 100``).
Here one statement reads the job's columns together with whether it has any exports or deliveries;
only a job that has them costs a second statement per child table. The result is a plain ``dict``
in the shape ``JobPublic.model_validate`` takes (``progress`` nested, ``export_rows`` as the exports
alias), so the JSON is the same as the ORM path's (``tests/service/test_job_reads.py``).

The read pool runs these in autocommit (:class:`service.api.reads.ReadPool`): a job's exports and
deliveries are read just after its row, so they are never older than it — an export may already
show ``sent`` where the row read a moment before would not yet have changed; nothing in a record
depends on the two being the same instant.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import Connection, bindparam, exists, select

from service.store.jobs import keyset, split_page
from service.store.models import Delivery, ExportRow, Job

_jobs = Job.__table__
_exports = ExportRow.__table__
_deliveries = Delivery.__table__

#: Columns of the public record, in the order of ``JobPublic``.
_COLUMNS = (
    _jobs.c.id,
    _jobs.c.pipeline,
    _jobs.c.status,
    _jobs.c.progress_stage,
    _jobs.c.progress_fraction,
    _jobs.c.inputs,
    _jobs.c.params,
    _jobs.c.attempts,
    _jobs.c.created_at,
    _jobs.c.started_at,
    _jobs.c.finished_at,
    _jobs.c.result,
    _jobs.c.error,
    _jobs.c.callback_url,
    _jobs.c.export,
    _jobs.c.route,
    _jobs.c.study_instance_uid,
)
_RECORD = select(
    *_COLUMNS,
    exists().where(_exports.c.job_id == _jobs.c.id).label("has_exports"),
    exists().where(_deliveries.c.job_id == _jobs.c.id).label("has_deliveries"),
)
#: One job of one tenant (binds ``job_id``, ``tenant``).
ONE_JOB = _RECORD.where(_jobs.c.id == bindparam("job_id"), _jobs.c.tenant == bindparam("tenant"))
_MANY = _RECORD.where(_jobs.c.id.in_(bindparam("job_ids", expanding=True)))


def _children(table: Any, *columns: str, order_by: str) -> Any:
    """The rows of a child table for the jobs bound as ``job_ids`` (expanding): ``job_id`` then ``columns``."""
    return (
        select(table.c.job_id, *(table.c[name] for name in columns))
        .where(table.c.job_id.in_(bindparam("job_ids", expanding=True)))
        .order_by(table.c.job_id, table.c[order_by])
    )


#: Exports by node and deliveries by id: the order of the ORM relationships.
_EXPORTS = _children(_exports, "node", "status", "attempts", "sop_instance_uids", "error", order_by="node")
_DELIVERIES = _children(
    _deliveries, "status", "attempt", "response_status", "error", "delivered", "sent_at", order_by="id"
)


def _records(conn: Connection, rows: Sequence[Any]) -> list[dict[str, Any]]:
    """Job rows of :data:`_RECORD` -> public-record dicts, children read only for the jobs that have them."""
    records = []
    for row in rows:
        record = row._asdict()
        record["progress"] = {"stage": record.pop("progress_stage"), "fraction": record.pop("progress_fraction")}
        record["export_rows"] = []
        record["deliveries"] = []
        records.append(record)
    by_id = {record["id"]: record for record in records}
    for flag, statement, key in (
        ("has_exports", _EXPORTS, "export_rows"),
        ("has_deliveries", _DELIVERIES, "deliveries"),
    ):
        wanted = [record["id"] for record in records if record.pop(flag)]
        if wanted:
            for child in conn.execute(statement, {"job_ids": wanted}):
                values = child._asdict()
                by_id[values.pop("job_id")][key].append(values)
    return records


def one(conn: Connection, tenant: str, job_id: str) -> dict[str, Any] | None:
    """The tenant's job ``job_id`` as a public-record dict, or ``None`` (not theirs, or no such job)."""
    row = conn.execute(ONE_JOB, {"job_id": job_id, "tenant": tenant}).first()
    return None if row is None else _records(conn, [row])[0]


def many(conn: Connection, job_ids: Sequence[str]) -> list[dict[str, Any]]:
    """Any tenant's jobs among ``job_ids`` (the event streams' poller checked ownership when each stream opened)."""
    if not job_ids:
        return []
    return _records(conn, conn.execute(_MANY, {"job_ids": list(job_ids)}).all())


def page(
    conn: Connection, tenant: str, *, status: str | None, pipeline: str | None, cursor: str | None, limit: int
) -> tuple[list[dict[str, Any]], str | None]:
    """One page of the tenant's jobs as public-record dicts, newest first, and the next page's cursor.

    Raises ``ValueError`` on a cursor this service did not issue.
    """
    query = _RECORD.where(_jobs.c.tenant == tenant)
    if status:
        query = query.where(_jobs.c.status == status)
    if pipeline:
        query = query.where(_jobs.c.pipeline == pipeline)
    rows, next_cursor = split_page(list(conn.execute(keyset(query, Job, cursor=cursor, limit=limit))), limit)
    return _records(conn, rows), next_cursor


#: What an event stream reports a change of: ``(status, progress stage, progress fraction)`` per job.
ProgressKey = tuple[str, str, float]
_PROGRESS = select(_jobs.c.id, _jobs.c.status, _jobs.c.progress_stage, _jobs.c.progress_fraction).where(
    _jobs.c.id.in_(bindparam("job_ids", expanding=True))
)


def progress_key(status: str, stage: str, fraction: float) -> ProgressKey:
    """The key two snapshots of a job are compared by (fraction to 4 decimals, as the events show it)."""
    return status, stage, round(fraction, 4)


def progress(conn: Connection, job_ids: Sequence[str]) -> dict[str, ProgressKey]:
    """``{job id: progress key}`` of whichever of ``job_ids`` still exist, in one statement."""
    rows = conn.execute(_PROGRESS, {"job_ids": list(job_ids)})
    return {job_id: progress_key(status, stage, fraction) for job_id, status, stage, fraction in rows}
