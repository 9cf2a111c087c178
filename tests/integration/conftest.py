"""Fixtures: the real service stack (API + Celery worker processes) over the embedded broker and Redis."""

from __future__ import annotations

import uuid

import psycopg
import pytest
import redis

from tests.integration.stack import Stack, reset_dir

#: The session stacks' broker. A stack that lives beside them takes a Redis database of its own: two stacks
#: on one database consume each other's task messages (the other stack's worker claims nothing and drops them).
REDIS_URL = "redis://127.0.0.1:6379/7"
REDIS_SCALE_OUT_URL = "redis://127.0.0.1:6379/8"
REDIS_FAULT_URL = "redis://127.0.0.1:6379/9"
PG_ADMIN = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"


def _fresh_postgres() -> str:
    name = f"registrar_test_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return name


def _drop_postgres(name: str) -> None:
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _start(tmp_path_factory, flavour: str) -> tuple[Stack, str | None]:
    root = reset_dir(tmp_path_factory.mktemp(flavour))
    if flavour == "embedded":
        stack, database = Stack(data_dir=root / "data", broker_url="embedded"), None
    else:
        redis.Redis.from_url(REDIS_URL).flushdb()
        database = _fresh_postgres()
        stack = Stack(
            data_dir=root / "data",
            broker_url=REDIS_URL,
            database_url=f"postgresql+psycopg://postgres@127.0.0.1:5432/{database}",
        )
    stack.start_api()
    stack.start_worker()
    return stack, database


@pytest.fixture(scope="session", params=["embedded", "redis-postgres"])
def stack(request, tmp_path_factory):
    """The service over SQLite + embedded broker, then over PostgreSQL + Redis."""
    started, database = _start(tmp_path_factory, request.param)
    yield started
    started.stop()
    if database:
        _drop_postgres(database)


@pytest.fixture(scope="session")
def embedded_stack(tmp_path_factory):
    """One SQLite + embedded-broker stack for tests that inspect the data folder and database directly."""
    started, _ = _start(tmp_path_factory, "embedded")
    yield started
    started.stop()
