"""The Celery app, configured from the one ``Settings`` object (service.config)."""

from __future__ import annotations

from celery import Celery
from kombu import Queue

from service.config import Settings


def make_celery(settings: Settings) -> Celery:
    """A Celery app for ``settings``: JSON, late acks, prefetch 1, hard time limit, recycled children.

    The embedded broker is kombu's SQLAlchemy transport on SQLite; its poll interval is set on the
    transport class (setting it through ``broker_transport_options`` crashes: HAZARDS.md).
    """
    if settings.embedded_broker:
        import kombu.transport.sqlalchemy

        kombu.transport.sqlalchemy.Transport.polling_interval = 0.1
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    app = Celery("registrar", set_as_current=True)
    app.conf.update(settings.celery_config())
    app.conf.registrar_settings = settings
    app.conf.imports = ("worker.tasks", "worker.pacs")
    return app


def declare_queue(app: Celery) -> None:
    """Create the job queue (for the embedded transport: its tables) before anything publishes to it.

    Two processes creating the SQLite transport's tables at the same moment can make the first
    publish fail; declaring once at API start-up, before workers are let in, avoids that race.
    """
    with app.connection_for_write() as conn:
        Queue(app.conf.task_default_queue, routing_key=app.conf.task_default_queue)(conn.default_channel).declare()
