"""The Alembic chain builds exactly the schema the ORM models declare (no model change without its migration),
and processes that start together migrate one at a time."""

from __future__ import annotations

import multiprocessing
import time
import uuid

import psycopg
import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from service.store.db import head_revision, make_engine, upgrade
from service.store.models import Base

PG_ADMIN = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"


def test_the_migrations_produce_the_models_schema(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'schema.db'}")
    upgrade(engine)
    with engine.connect() as conn:
        context = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": False})
        differences = compare_metadata(context, Base.metadata)
    engine.dispose()
    assert differences == []


def _upgrade_at(url: str, start: float) -> None:
    """One API process's start: wait for the common instant, then migrate ``url`` (runs in a fresh process)."""
    engine = make_engine(url)
    time.sleep(max(0.0, start - time.time()))
    upgrade(engine)
    engine.dispose()


def _head_after_concurrent_upgrades(url: str, processes: int = 4) -> str | None:
    context = multiprocessing.get_context("spawn")
    start = time.time() + 3.0  # after every process has imported the service
    procs = [context.Process(target=_upgrade_at, args=(url, start)) for _ in range(processes)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=120)
    assert [proc.exitcode for proc in procs] == [0] * processes  # no process failed its start
    engine = make_engine(url)
    with engine.connect() as conn:
        revision = MigrationContext.configure(conn).get_current_revision()
    engine.dispose()
    return revision


@pytest.mark.slow
@pytest.mark.parametrize("flavour", ["postgresql", "sqlite"])
def test_processes_starting_together_on_an_empty_database_all_migrate_it(tmp_path, flavour):
    """``REGISTRAR_API_WORKERS`` > 1 or several replicas: every process migrates at start, one at a time.

    Without the lock two PostgreSQL migrations created ``alembic_version`` at once and one process's
    start failed (``UniqueViolation`` on ``pg_type``), taking the whole ``registrar serve`` down.
    """
    head = head_revision()
    if flavour == "sqlite":
        assert _head_after_concurrent_upgrades(f"sqlite:///{tmp_path / 'fresh.db'}") == head
        return
    name = f"registrar_test_{uuid.uuid4().hex[:8]}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        assert _head_after_concurrent_upgrades(f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}") == head
    finally:
        with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
