"""The worker process: the Celery app with the worker's tasks, and ``python -m worker`` (``registrar worker``)."""

from __future__ import annotations

import argparse
import os
import sys

from celery import Celery

from service.broker import QUEUE, make_celery
from service.config import Settings, load_settings
from service.logs import configure_logging
from service.store import ready_markers
from service.store.db import make_engine, wait_for_schema


def make_worker_celery(settings: Settings) -> Celery:
    """The shared Celery app (``service.broker``) with ``worker.tasks`` registered on it."""
    return make_celery(settings, task_modules=("worker.tasks", "worker.pacs"))


def main(argv: list[str] | None = None) -> None:
    """A Celery worker: ``--concurrency`` processes, each running one registration at a time."""
    parser = argparse.ArgumentParser(prog="registrar worker", description=main.__doc__)
    parser.add_argument("--concurrency", type=int)
    parser.add_argument("--loglevel", default="INFO")
    args = parser.parse_args(argv)
    configure_logging()
    settings = load_settings()
    concurrency = args.concurrency or settings.worker_concurrency
    # Thread count is sticky per process in elastix: set it once, for every pool child (docs/hazards.md).
    # numba's parallel kernels (the pet-ct B-spline resampling) get the same share of the cores.
    threads = str(max(1, (os.cpu_count() or 1) // concurrency))
    os.environ.setdefault("ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS", threads)
    os.environ.setdefault("NUMBA_NUM_THREADS", threads)
    settings.ensure_dirs()
    ready_markers.remove_dead_markers(settings.workers_dir)  # a restarted container's host name and pids recur
    wait_for_schema(make_engine(settings.resolved_database_url))
    app = make_worker_celery(settings)
    app.worker_main(
        [
            "worker",
            "--loglevel",
            args.loglevel,
            "-Q",
            QUEUE,
            "--concurrency",
            str(concurrency),
            "--without-gossip",
            "--without-mingle",
        ]
    )


if __name__ == "__main__":
    main(sys.argv[1:])
