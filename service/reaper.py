"""The reaper: re-queues jobs whose worker died or whose message was lost, and fails them past their cap."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.problems import problem
from service.store import jobs as job_rows
from service.store.db import session_scope

log = logging.getLogger("registrar.reaper")


def reap_once(factory: sessionmaker[Session], settings: Settings, enqueue: Callable[[str], None],
              notify: Callable[[str], None]) -> job_rows.ReapPlan:
    """One pass; ``enqueue`` sends a run message, ``notify`` a callback for a job that reached a final state."""
    with session_scope(factory) as session:
        plan = job_rows.reap(session, heartbeat_timeout_s=settings.heartbeat_timeout_s,
                             requeue_after_s=settings.requeue_after_s)
    for job_id in plan.exhausted:
        error = problem(500, "attempts-exhausted",
                        f"the job's worker was lost on each of its {settings.job_max_attempts} attempts")
        with session_scope(factory) as session:
            failed = job_rows.fail_unclaimable(session, job_id, error)
        if failed:
            log.warning("job %s failed: attempts exhausted", job_id)
            notify(job_id)
    for job_id in plan.cancelled:
        notify(job_id)
    for job_id in plan.requeue:
        log.warning("job %s re-queued (worker lost or message lost)", job_id)
        enqueue(job_id)
    return plan


class Reaper(threading.Thread):
    """Runs :func:`reap_once` every ``reaper_interval_s`` in the API process (safe with many replicas)."""

    def __init__(self, factory, settings: Settings, enqueue, notify) -> None:
        super().__init__(daemon=True, name="reaper")
        self.args = (factory, settings, enqueue, notify)
        self.interval = settings.reaper_interval_s
        self.stopped = threading.Event()

    def run(self) -> None:
        while not self.stopped.wait(self.interval):
            try:
                reap_once(*self.args)
            except Exception:  # noqa: BLE001 - the next pass tries again
                log.exception("reaper pass failed")
