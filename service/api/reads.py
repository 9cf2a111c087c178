"""The API's read pool: database reads of the hot GET routes on threads of their own, off the event loop.

Sync routes (uploads, job creation, the viewer) run on anyio's thread pool (``REGISTRAR_API_THREADS``);
a read waiting there behind a slow upload or a viewer volume load would inherit their latency. The
reads of ``GET /v1/jobs``, ``GET /v1/jobs/{id}`` and the event streams' poller run on this pool of
``REGISTRAR_READ_THREADS`` threads instead, each taking a pooled connection for one short read.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any, TypeVar

from fastapi import Response
from pydantic import BaseModel
from sqlalchemy import Connection, Engine

T = TypeVar("T")


class ReadPool:
    """Runs ``read(connection, *args)`` on one of ``threads`` threads, each keeping one connection of ``engine``.

    A kept connection spares every read the pool's checkout, reset and (PostgreSQL) pre-ping. The
    connections are in autocommit: each statement reads its own snapshot and no transaction is held
    between reads, so a read costs one round trip to PostgreSQL where ``BEGIN``, the statement and
    ``ROLLBACK`` cost three (py-spy under ``hey -c 100``: the ``BEGIN`` and ``ROLLBACK`` took half the
    read threads' time). A read of several statements therefore sees each at a moment no earlier than
    the one before (see :mod:`service.store.job_reads`). A connection that failed (say, the database
    restarted) is dropped and the next read on that thread opens a new one.
    """

    def __init__(self, engine: Engine, threads: int) -> None:
        self.engine = engine
        self._local = threading.local()
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="registrar-read")

    def _connected(self, read: Callable[..., T], *args: Any) -> T:
        conn: Connection | None = getattr(self._local, "conn", None)
        if conn is None or conn.closed or conn.invalidated:
            conn = self._local.conn = self.engine.connect().execution_options(isolation_level="AUTOCOMMIT")
        try:
            return read(conn, *args)
        except BaseException:
            self._local.conn = None
            conn.close()
            raise

    async def run(self, read: Callable[..., T], *args: Any) -> T:
        """``read(connection, *args)`` on the pool; its exceptions are raised here."""
        return await asyncio.get_running_loop().run_in_executor(self._pool, partial(self._connected, read, *args))

    def close(self) -> None:
        """Stop the threads (their kept connections go with ``engine.dispose()``)."""
        self._pool.shutdown(wait=False, cancel_futures=True)


def json_answer(model: BaseModel, status_code: int = 200) -> Response:
    """``model`` as the JSON answer, serialized once by pydantic (FastAPI would validate it again first)."""
    return Response(model.model_dump_json(), status_code=status_code, media_type="application/json")
