"""Job event streams (``GET /v1/jobs/{id}/events``) served from one poller per API process.

Every open stream used to poll its own job with two queries every 0.25 s. Now each API process has
one :class:`JobStreams`: its poller reads the progress of *every* watched job in one statement per
round (``REGISTRAR_HEARTBEAT_INTERVAL_S``, at most 0.25 s apart), and only the jobs whose progress
changed are read in full, once for all the streams that follow them. Streams wait on an
``asyncio.Event`` and cost no database work of their own.

Limits: ``REGISTRAR_SSE_MAX_STREAMS_PER_TENANT`` open streams per tenant and API process (more:
``429 too-many-streams`` with ``Retry-After``); a stream ends after ``REGISTRAR_SSE_MAX_DURATION_S``
seconds and the client reconnects with ``Last-Event-ID``: an event it already saw is not sent again,
and a job whose final event it saw answers ``204`` (which tells an ``EventSource`` to stop).
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any

from service.api.reads import ReadPool
from service.problems import ProblemError
from service.schemas import JobPublic
from service.store import job_reads
from service.store.jobs import FINAL

log = logging.getLogger("registrar.events")
#: Seconds between keep-alive comments on a quiet stream (proxies drop idle connections).
KEEPALIVE_S = 15.0
#: Seconds a client refused with ``429 too-many-streams`` waits before trying again.
RETRY_AFTER_S = 10


def event_id(record: dict[str, Any]) -> str:
    """The SSE id of a job snapshot: its status, fraction and stage (what a client may resume from)."""
    progress = record["progress"]
    return f"{record['status']}-{progress['fraction']:.4f}-{progress['stage']}"


@dataclass
class Watched:
    """One job followed by ``streams`` streams: its newest snapshot, and an event set when it changes."""

    key: job_reads.ProgressKey | None = None
    event_id: str | None = None
    payload: str | None = None  # the JobPublic JSON of the newest snapshot
    final: bool = False
    gone: bool = False  # deleted (or never there): its streams end
    streams: int = 0
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def update(self, record: dict[str, Any] | None) -> None:
        """Take a new snapshot (``None``: the job is gone) and wake the streams waiting on the old one."""
        if record is None:
            self.gone = True
        else:
            progress = record["progress"]
            self.key = job_reads.progress_key(record["status"], progress["stage"], progress["fraction"])
            self.event_id = event_id(record)
            self.payload = JobPublic.model_validate(record).model_dump_json()
            self.final = record["status"] in FINAL
        woken, self.changed = self.changed, asyncio.Event()
        woken.set()


class JobStreams:
    """The process's event streams: per-tenant counts, the watched jobs and the one poller that feeds them."""

    def __init__(self, reads: ReadPool, *, interval_s: float, max_per_tenant: int, max_duration_s: float) -> None:
        self.reads = reads
        self.interval_s = interval_s
        self.max_per_tenant = max_per_tenant
        self.max_duration_s = max_duration_s
        self.open_streams: Counter[str] = Counter()  # tenant -> open streams
        self.watched: dict[str, Watched] = {}
        self._busy = asyncio.Event()  # set while any job is watched

    def admit(self, tenant: str) -> None:
        """Count a new stream of ``tenant``; ``429 too-many-streams`` when it already has the most allowed."""
        if self.open_streams[tenant] >= self.max_per_tenant:
            raise ProblemError(
                429,
                "too-many-streams",
                f"{self.open_streams[tenant]} event streams are open for this tenant (the limit is "
                f"{self.max_per_tenant}); close one or poll GET /v1/jobs/{{id}}",
                headers={"Retry-After": str(RETRY_AFTER_S)},
            )
        self.open_streams[tenant] += 1

    def release(self, tenant: str, job_id: str | None) -> None:
        """The stream of ``tenant`` on ``job_id`` (``None``: it never started watching) has ended."""
        self.open_streams[tenant] -= 1
        if self.open_streams[tenant] <= 0:
            del self.open_streams[tenant]
        watched = self.watched.get(job_id) if job_id is not None else None
        if watched is not None:
            watched.streams -= 1
            if watched.streams <= 0:
                del self.watched[job_id]  # type: ignore[arg-type]
                if not self.watched:
                    self._busy.clear()

    async def watch(self, job_id: str) -> Watched:
        """Follow ``job_id`` (its ownership checked by the caller); a job nobody watched yet is read at once."""
        watched = self.watched.get(job_id)
        if watched is None:
            watched = self.watched[job_id] = Watched()
            self._busy.set()
            watched.streams += 1
            records = await self.reads.run(job_reads.many, [job_id])
            watched.update(records[0] if records else None)
        else:
            watched.streams += 1
            while watched.event_id is None and not watched.gone:  # its first read is still under way
                await watched.changed.wait()
        return watched

    async def poll_once(self) -> None:
        """One round: the progress of every watched job in one statement, then the changed ones in full."""
        ids = list(self.watched)
        if not ids:
            return
        keys = await self.reads.run(job_reads.progress, ids)
        changed = [
            job_id
            for job_id in ids
            if (watched := self.watched.get(job_id)) is not None
            and (watched.event_id is None or keys.get(job_id) != watched.key)
        ]
        if not changed:
            return
        records = {record["id"]: record for record in await self.reads.run(job_reads.many, changed)}
        for job_id in changed:
            if (watched := self.watched.get(job_id)) is not None:
                watched.update(records.get(job_id))

    async def run(self) -> None:
        """The poller: rounds every ``interval_s`` while any job is watched (cancel the task to stop it)."""
        while True:
            await self._busy.wait()
            try:
                await self.poll_once()
            except Exception:
                log.exception("event streams: polling the watched jobs failed; retrying")
            await asyncio.sleep(self.interval_s)

    async def stream(self, tenant: str, watched: Watched, job_id: str, last_event_id: str | None) -> AsyncIterator[str]:
        """The SSE text of one stream: an ``update`` per new snapshot, keep-alives, the end at a final status.

        Ends after ``max_duration_s`` too; releases its slot however it ends (a disconnect cancels it).
        """
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.max_duration_s
        sent = last_event_id
        try:
            while not watched.gone:
                changed = watched.changed  # taken first: a change while the event is being sent sets it
                if watched.event_id != sent:
                    sent, payload, final = watched.event_id, watched.payload, watched.final
                    yield f"id: {sent}\nevent: update\ndata: {payload}\n\n"
                    if final:
                        return
                remaining = deadline - loop.time()
                if remaining <= 0:
                    return
                try:
                    await asyncio.wait_for(changed.wait(), timeout=min(KEEPALIVE_S, remaining))
                except TimeoutError:
                    if loop.time() < deadline:
                        yield ": keep-alive\n\n"
        finally:
            self.release(tenant, job_id)
