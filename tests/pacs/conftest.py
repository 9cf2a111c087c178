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


def auth(tenant: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {KEYS[tenant]}"}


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
