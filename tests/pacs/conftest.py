"""Fixtures: the API in-process (FastAPI TestClient with its lifespan: SQLite, embedded broker, real store)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.config import Settings
from service.main import create_app
from tests.integration.stack import KEYS
from tests.pacs.fake_pacs import FakePacs
from worker.context import WorkerContext
from worker.heartbeat import HeartbeatProcess


def auth(tenant: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {KEYS[tenant]}"}


def worker_context(api: TestClient, **settings) -> WorkerContext:
    """A worker's context on the API's database and store, with ``settings`` overridden (``worker.context.context``
    is cached per process). Its heartbeat process starts only when a job is run: retrieval and export never beat."""
    state = api.app.state
    worker_settings = state.settings.model_copy(update=settings)
    return WorkerContext(
        settings=worker_settings,
        sessionmaker=state.sessionmaker,
        store=state.store,
        worker_id="test",
        heartbeat=HeartbeatProcess(worker_settings.resolved_database_url, worker_settings.heartbeat_interval_s),
    )


def make_settings(data_dir: Path, **overrides) -> Settings:
    return Settings(
        data_dir=data_dir,
        api_keys=",".join(f"{tenant}:{key}" for tenant, key in KEYS.items()),
        secret_key="test-secret",
        **overrides,
    )


@pytest.fixture
def api(tmp_path: Path) -> Iterator[TestClient]:
    """The API over a fresh data folder; jobs are queued on the embedded broker but no worker runs."""
    app = create_app(make_settings(tmp_path / "data"), run_reaper=False)
    with TestClient(app) as client:
        yield client


@pytest.fixture
def pacs() -> Iterator[FakePacs]:
    """A stand-in PACS (storage, C-FIND and C-MOVE SCP) on an ephemeral port."""
    server = FakePacs()
    yield server
    server.stop()
