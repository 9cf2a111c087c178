"""Engine and sessions: SQLite (WAL, busy timeout) by default, PostgreSQL by URL; schema by Alembic."""

from __future__ import annotations

import fcntl
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, cast

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import CursorResult, Engine, Result, create_engine, event, text
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS = Path(__file__).resolve().parent.parent / "migrations"


def make_engine(url: str, *, pool_size: int = 5) -> Engine:
    """An engine for ``url`` holding up to ``pool_size`` (+ a few overflow) pooled connections.

    SQLite connections get WAL, a 30 s busy timeout and foreign keys. The API passes a pool at
    least as large as its thread pool, with twice that as overflow: a request thread waiting for a connection held by a
    session whose teardown waits for a thread otherwise stalls every request (measured: 100
    concurrent GETs against 40 threads and 15 connections timed out for minutes).
    """
    pool = {"pool_size": pool_size, "max_overflow": 2 * pool_size, "pool_timeout": 30}
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, **pool)

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True, **pool)


def changed(result: Result[Any]) -> int:
    """The rows an UPDATE or DELETE ``result`` changed (its ``rowcount``, typed)."""
    return cast("CursorResult[Any]", result).rowcount


def database_unreachable(exc: DBAPIError) -> bool:
    """Whether ``exc`` says the database could not be reached or dropped the connection (it is down, restarting,
    or refusing connections), not that a statement was wrong: an ``OperationalError``, or a connection SQLAlchemy
    invalidated."""
    return exc.connection_invalidated or isinstance(exc, OperationalError)


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session committed on success and rolled back on error."""
    session = factory()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()


def _alembic_config(engine: Engine) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["connection_engine"] = engine
    return cfg


def head_revision() -> str | None:
    """The newest Alembic revision of the migrations shipped with this code."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    return ScriptDirectory.from_config(cfg).get_current_head()


def upgrade(engine: Engine) -> None:
    """Bring the schema to the newest Alembic revision, one process at a time.

    Every API process migrates at start, and several start together (``REGISTRAR_API_WORKERS``,
    replicas of a deployment). Unserialised, two of them created ``alembic_version`` on an empty
    PostgreSQL database at once and one failed its start (``UniqueViolation`` on ``pg_type``), which
    stopped ``registrar serve`` altogether. The others wait for the lock and then find the schema
    at head.
    """
    with _migration_lock(engine):
        command.upgrade(_alembic_config(engine), "head")


#: PostgreSQL advisory lock key held while one process migrates (any constant; "regi" in ASCII).
_MIGRATION_LOCK_KEY = 0x72656769


@contextmanager
def _migration_lock(engine: Engine) -> Iterator[None]:
    """Hold the database's migration lock: a session advisory lock (PostgreSQL) or an flock beside the file (SQLite)."""
    if engine.dialect.name == "postgresql":
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.execute(text("SELECT pg_advisory_lock(:key)"), {"key": _MIGRATION_LOCK_KEY})
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:key)"), {"key": _MIGRATION_LOCK_KEY})
        return
    database = engine.url.database
    if engine.dialect.name != "sqlite" or not database or database == ":memory:":
        yield  # an in-memory database is one process's own
        return
    with open(f"{database}.migrate-lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def wait_for_schema(engine: Engine, *, timeout_s: float = 60.0) -> None:
    """Block until the database is at the newest revision (workers wait for the API to migrate)."""
    head = head_revision()
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with engine.connect() as conn:
                if MigrationContext.configure(conn).get_current_revision() == head:
                    return
        except Exception:  # noqa: BLE001 - the database may not exist yet
            pass
        if time.monotonic() > deadline:
            msg = f"database schema is not at revision {head} after {timeout_s:.0f} s; run `registrar serve` or migrate"
            raise RuntimeError(msg)
        time.sleep(0.5)


def ping(engine: Engine) -> None:
    with engine.connect() as conn:
        conn.execute(text("SELECT 1"))
