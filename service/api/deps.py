"""Dependencies: settings, database session, artifact store, the calling tenant."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.orm import Session

from service.config import Settings
from service.problems import ProblemError
from service.store.artifacts import ArtifactStore
from service.store.db import session_scope


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> ArtifactStore:
    return request.app.state.store


async def get_session(request: Request) -> AsyncIterator[Session]:
    """The request's session, committed (or rolled back) and closed when the response is done.

    An async dependency on purpose: its teardown runs on the event loop, not on the thread pool, so
    a finished request returns its connection at once. As a sync generator its teardown queued for
    a pool thread behind requests waiting for connections — 100 concurrent GETs stalled into 30 s
    pool timeouts and 500s (measured with benchmarks/uploads.py).
    """
    with session_scope(request.app.state.sessionmaker) as session:
        yield session


async def current_tenant(request: Request) -> str:
    """The tenant of the request's API key (``401`` without one). Async on purpose: a digest and a dict
    lookup run on the event loop, where a sync dependency cost every request a thread-pool hop."""
    header = request.headers.get("authorization", "")
    scheme, _, key = header.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise ProblemError(
            401, "unauthorized", "send Authorization: Bearer <key>", headers={"WWW-Authenticate": "Bearer"}
        )
    tenant = request.app.state.keyring.tenant_for(key.strip())
    if tenant is None:
        raise ProblemError(401, "unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})
    return tenant


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]
TenantDep = Annotated[str, Depends(current_tenant)]
