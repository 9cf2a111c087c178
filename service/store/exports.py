"""Export rows: a job's DICOM outputs sent to PACS nodes, one row per (job, node), each attempt counted."""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service.store.models import ExportRow, utcnow

#: States a row may be (re)sent from.
SENDABLE = ("pending", "retrying", "failed")


def request(session: Session, job_id: str, nodes: list[str]) -> None:
    """Mark ``nodes`` pending for ``job_id`` (new rows, or rows sent before: their attempts keep counting)."""
    existing = {row.node: row for row in session.scalars(select(ExportRow).where(ExportRow.job_id == job_id))}
    for node in nodes:
        row = existing.get(node)
        if row is None:
            session.add(ExportRow(job_id=job_id, node=node, status="pending", attempts=0, sop_instance_uids=[]))
        else:
            row.status, row.error, row.updated_at = "pending", None, utcnow()
    session.flush()


def sendable(session: Session, job_id: str, nodes: list[str] | None = None) -> list[ExportRow]:
    """The job's rows waiting to be sent (only ``nodes`` when given)."""
    query = select(ExportRow).where(ExportRow.job_id == job_id, ExportRow.status.in_(SENDABLE))
    if nodes is not None:
        query = query.where(ExportRow.node.in_(nodes))
    return list(session.scalars(query.order_by(ExportRow.node)))


def claim(session: Session, job_id: str, node: str) -> bool:
    """Move a sendable row to ``sending``; False when another task took it first."""
    result = session.execute(
        update(ExportRow)
        .where(ExportRow.job_id == job_id, ExportRow.node == node, ExportRow.status.in_(SENDABLE))
        .values(status="sending", updated_at=utcnow())
    )
    return result.rowcount == 1


def record(session: Session, job_id: str, node: str, *, status: str, uids: list[str], error: str | None) -> None:
    """Write an attempt's outcome (``sent``, ``retrying`` or ``failed``) and count the attempt."""
    row = session.get(ExportRow, (job_id, node))
    row.status, row.error, row.updated_at = status, error, utcnow()
    row.attempts += 1
    if uids:
        row.sop_instance_uids = sorted(set(row.sop_instance_uids) | set(uids))
    session.flush()
