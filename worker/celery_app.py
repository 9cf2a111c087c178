"""The Celery app, configured from the one ``Settings`` object (service.config)."""

from __future__ import annotations

from celery import Celery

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
    app.conf.imports = ("worker.tasks",)
    return app
