"""The callback outbox: a row per final status to announce, written with that status, sent until delivered.

A writer of a final state calls :func:`add` in its own transaction, so a callback exists exactly when the
state does: a zombie attempt whose fenced finish failed adds none, a broker down at that moment loses none
(:func:`relay` sends it again later). A delivery first takes the row with :func:`take` (one sender at a time,
however many messages name it), then :func:`settle` records how it went.
"""

from __future__ import annotations

import uuid
from datetime import datetime, timedelta

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from service.store.db import changed
from service.store.models import CallbackOutbox, Delivery, utcnow


def add(session: Session, job_id: str, status: str, callback_url: str | None) -> None:
    """Queue the announcement of ``status`` when the job has a ``callback_url`` (in the caller's transaction)."""
    if callback_url:
        now = utcnow()
        session.add(
            CallbackOutbox(
                id=str(uuid.uuid4()), job_id=job_id, status=status, state="pending", next_at=now, sent_at=now
            )
        )


def pending(session: Session, job_ids: list[str]) -> list[str]:
    """Delivery ids still to send for ``job_ids`` (to send right after the commit that wrote them)."""
    if not job_ids:
        return []
    query = select(CallbackOutbox.id).where(CallbackOutbox.job_id.in_(job_ids), CallbackOutbox.state == "pending")
    return list(session.scalars(query))


def take(session: Session, delivery_id: str, *, lease_s: float) -> CallbackOutbox | None:
    """Take a due row for one attempt (None: delivered, failed, not due, or another sender has it for ``lease_s``)."""
    now = utcnow()
    res = session.execute(
        update(CallbackOutbox)
        .where(CallbackOutbox.id == delivery_id, CallbackOutbox.state == "pending", CallbackOutbox.next_at <= now)
        .values(attempts=CallbackOutbox.attempts + 1, next_at=now + timedelta(seconds=lease_s))
    )
    if changed(res) != 1:
        return None
    return session.get(CallbackOutbox, delivery_id, populate_existing=True)


def settle(session: Session, row: CallbackOutbox, record: Delivery, *, retry_at: datetime | None) -> None:
    """Record the attempt in the job's ``deliveries`` and the row's new state: delivered, failed, or retry."""
    record.attempt = row.attempts
    session.add(record)
    if record.delivered:
        values: dict = dict(state="delivered")
    elif retry_at is None:
        values = dict(state="failed")
    else:  # the retry message is sent with this countdown: the relay leaves the row to it until then
        values = dict(next_at=retry_at, sent_at=retry_at)
    session.execute(update(CallbackOutbox).where(CallbackOutbox.id == row.id).values(**values))


def relay(session: Session, *, lost_after_s: float) -> list[str]:
    """Pending rows due whose last message is ``lost_after_s`` old: marked sent now; returns their ids to send."""
    now = utcnow()
    lost_before = now - timedelta(seconds=lost_after_s)
    rows = session.execute(
        select(CallbackOutbox.id, CallbackOutbox.sent_at).where(
            CallbackOutbox.state == "pending", CallbackOutbox.next_at <= now, CallbackOutbox.sent_at < lost_before
        )
    ).all()
    sent = []
    for delivery_id, sent_at in rows:
        res = session.execute(
            update(CallbackOutbox)
            .where(CallbackOutbox.id == delivery_id, CallbackOutbox.sent_at == sent_at)
            .values(sent_at=now)
        )
        if changed(res) == 1:  # of several API replicas relaying at once, one sends
            sent.append(delivery_id)
    return sent
