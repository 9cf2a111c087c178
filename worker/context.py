"""Per-process worker resources (engine, sessions, store, heartbeat process), built lazily after the pool forks."""

from __future__ import annotations

import os
import socket
import uuid
from dataclasses import dataclass

from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.store.artifacts import ArtifactStore
from service.store.db import make_engine, make_sessionmaker
from worker.heartbeat import HeartbeatProcess


@dataclass(frozen=True)
class WorkerContext:
    settings: Settings
    sessionmaker: sessionmaker[Session]
    store: ArtifactStore
    worker_id: str
    heartbeat: HeartbeatProcess  # this pool child's heartbeat process


_contexts: dict[int, WorkerContext] = {}


def context(settings: Settings) -> WorkerContext:
    """This process's context; a forked child builds its own engine and gets its own worker id."""
    pid = os.getpid()
    if pid not in _contexts:
        _contexts.clear()
        _contexts[pid] = WorkerContext(
            settings=settings,
            sessionmaker=make_sessionmaker(make_engine(settings.resolved_database_url)),
            store=ArtifactStore(settings.data_dir),
            worker_id=f"{socket.gethostname()}:{pid}:{uuid.uuid4().hex[:8]}",
            heartbeat=HeartbeatProcess(settings.resolved_database_url, settings.heartbeat_interval_s),
        )
    return _contexts[pid]
