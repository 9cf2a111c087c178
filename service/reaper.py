"""The reaper: re-queues jobs whose worker died or whose message was lost, fails them past their cap, and
purges what outlived ``REGISTRAR_RETENTION_DAYS``."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from datetime import timedelta

from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.problems import problem, time_limit_problem
from service.store import images as image_rows
from service.store import jobs as job_rows
from service.store import outbox
from service.store.artifacts import ArtifactStore
from service.store.db import session_scope
from service.store.models import utcnow

log = logging.getLogger("registrar.reaper")


def reap_once(
    factory: sessionmaker[Session],
    settings: Settings,
    enqueue: Callable[[str], None],
    notify: Callable[[str], None],
    store: ArtifactStore,
) -> job_rows.ReapPlan:
    """One pass; ``enqueue`` sends a run message, ``notify`` a callback (an outbox row's delivery id).

    The scratch directories of jobs this pass finalizes go too (their attempts' workers are dead). Callbacks
    still pending whose message is ``requeue_after_s`` old (lost, or the broker was down) are sent again.
    """
    with session_scope(factory) as session:
        plan = job_rows.reap(
            session,
            heartbeat_timeout_s=settings.heartbeat_timeout_s,
            requeue_after_s=settings.requeue_after_s,
            time_limit_error=time_limit_problem(settings.job_time_limit_s),
        )
    finalized = list(plan.finalized)
    for job_id in plan.exhausted:
        error = problem(
            500, "attempts-exhausted", f"the job's worker was lost on each of its {settings.job_max_attempts} attempts"
        )
        with session_scope(factory) as session:
            failed = job_rows.fail_unclaimable(session, job_id, error, stale_before=plan.stale_before)
        if failed:
            log.warning("job %s failed: attempts exhausted", job_id)
            finalized.append(job_id)
    for job_id in plan.timed_out:
        log.warning("job %s failed: killed by its hard time limit", job_id)
    for job_id in finalized:
        store.delete_work(job_id)
    with session_scope(factory) as session:
        due = outbox.pending(session, finalized) + outbox.relay(session, lost_after_s=settings.requeue_after_s)
    for delivery_id in dict.fromkeys(due):
        notify(delivery_id)
    for job_id in plan.requeue:
        log.warning("job %s re-queued (worker lost or message lost)", job_id)
        enqueue(job_id)
    return plan


def purge_expired(factory: sessionmaker[Session], store: ArtifactStore, settings: Settings) -> int:
    """Delete finished jobs, unused images and failed received series older than ``retention_days``, rows and
    files; returns how many jobs and images went."""
    if settings.retention_days is None:
        return 0
    cutoff = utcnow() - timedelta(days=settings.retention_days)
    with session_scope(factory) as session:
        job_ids = job_rows.finished_before(session, cutoff)
        for job_id in job_ids:
            job = job_rows.by_id(session, job_id)
            if job is not None:
                job_rows.delete(session, job)
        images = image_rows.created_before(session, cutoff)
        image_ids = [image.id for image in images]
        for image in images:
            image_rows.delete(session, image)
        failed_series = image_rows.delete_failed_series_before(session, cutoff)
    for job_id in job_ids:  # files go once the rows are gone: a reader never finds a row without its files
        store.delete_job(job_id)
    for image_id in image_ids:
        store.delete_image(image_id)
    if job_ids or image_ids or failed_series:
        log.info(
            "retention: purged %d jobs, %d images and %d failed received series",
            len(job_ids),
            len(image_ids),
            failed_series,
        )
    return len(job_ids) + len(image_ids)


def fail_abandoned_uploads(factory: sessionmaker[Session], store: ArtifactStore) -> list[str]:
    """Fail the ``Prefer: respond-async`` uploads whose API process died before they settled; returns their ids.

    Run when an API process starts and on every reaper pass (a replica that died may never start again).
    """
    error = problem(
        503, "ingest-interrupted", "the service stopped before this upload was validated; upload the image again"
    )
    abandoned = image_rows.fail_abandoned(factory, store, error)
    for image_id in abandoned:
        log.warning("image %s failed: its upload's process died before it was validated", image_id)
    return abandoned


class Reaper(threading.Thread):
    """Runs :func:`reap_once` every ``reaper_interval_s`` in the API process (safe with many replicas)."""

    def __init__(self, factory, settings: Settings, enqueue, notify, store: ArtifactStore) -> None:
        super().__init__(daemon=True, name="reaper")
        self.args = (factory, settings, enqueue, notify, store)
        self.store = store
        self.interval = settings.reaper_interval_s
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.interval):
            try:
                reap_once(*self.args)
                fail_abandoned_uploads(self.args[0], self.store)
                purge_expired(self.args[0], self.store, self.args[1])
            except Exception:
                log.exception("reaper pass failed")
