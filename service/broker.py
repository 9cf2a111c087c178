"""The broker side both processes share: a Celery app built from ``Settings`` and the task names.

The API sends tasks **by name** through a Celery client of its own and never imports the worker's
task modules; the worker builds the same app and registers its tasks (``worker.tasks``) on it.
Messages carry only ``{"job_id": …}``: pixels never travel through the broker.
"""

from __future__ import annotations

import logging

from celery import Celery
from kombu import Queue

from service.config import Settings
from service.schemas import RunJob

RUN_JOB = "registrar.run_job"
DELIVER_CALLBACK = "registrar.deliver_callback"
EXPORT_RESULTS = "registrar.export_results"
QUEUE = "registrar"

log = logging.getLogger("registrar.broker")


def make_celery(settings: Settings, *, task_modules: tuple[str, ...] = ()) -> Celery:
    """A Celery app for ``settings``: JSON, late acks, prefetch 1, hard time limit, recycled children.

    ``task_modules`` are imported by the worker when it starts (``("worker.tasks",)``); the API
    passes none. The embedded broker is kombu's SQLAlchemy transport on SQLite; its poll interval
    is set on the transport class (setting it through ``broker_transport_options`` crashes kombu).
    """
    if settings.embedded_broker:
        import kombu.transport.sqlalchemy  # noqa: PLC0415 - only the embedded transport needs it

        kombu.transport.sqlalchemy.Transport.polling_interval = 0.1
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    app = Celery("registrar", set_as_current=True)
    app.conf.update(settings.celery_config())
    app.conf.registrar_settings = settings
    app.conf.imports = task_modules
    return app


def declare_queue(app: Celery) -> None:
    """Create the job queue (for the embedded transport: its tables) before anything publishes to it.

    Two processes creating the SQLite transport's tables at the same moment can make the first
    publish fail; declaring once at API start-up, before workers are let in, avoids that race.
    """
    with app.connection_for_write() as conn:
        Queue(app.conf.task_default_queue, routing_key=app.conf.task_default_queue)(conn.default_channel).declare()


def send_run(app: Celery, job_id: str) -> None:
    """Send the run message for ``job_id`` (API and reaper); the broker connection retries briefly."""
    app.send_task(
        RUN_JOB,
        kwargs=RunJob(job_id=job_id).model_dump(),
        queue=QUEUE,
        retry=True,
        retry_policy={"max_retries": 3, "interval_start": 0.2, "interval_step": 0.5},
    )


def send_callback(app: Celery, delivery_id: str, *, countdown: float | None = None) -> None:
    """Queue an attempt at the outbox row ``delivery_id`` (after ``countdown`` seconds)."""
    app.send_task(DELIVER_CALLBACK, kwargs={"delivery_id": delivery_id}, queue=QUEUE, countdown=countdown)


def send_callbacks(app: Celery, delivery_ids: list[str]) -> None:
    """Best effort, right after the commit that wrote them: a message lost here is sent again by the relay."""
    for delivery_id in delivery_ids:
        try:
            send_callback(app, delivery_id)
        except Exception:
            log.warning("could not queue callback %s; the relay will", delivery_id, exc_info=True)


def send_export(app: Celery, job_id: str, nodes: list[str] | None) -> None:
    """Queue sending ``job_id``'s DICOM outputs to the PACS ``nodes`` (None: every node the job names)."""
    app.send_task(EXPORT_RESULTS, kwargs={"job_id": job_id, "nodes": nodes}, queue=QUEUE)
