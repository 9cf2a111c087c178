"""Fast service fixtures: the FastAPI app in-process (``TestClient``) over SQLite in ``tmp_path``, no worker."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event
from sqlalchemy.orm import Session, sessionmaker

from service.config import Settings
from service.main import create_app
from service.store.db import make_engine, make_sessionmaker, upgrade
from service.store.models import Image, Job, utcnow

RESULT = {"transform": {"type": "rigid", "matrix": [[1.0, 0, 0, 2.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}
KEYS = {"alpha": "key-alpha-0123456789abcdefghijklmnop", "beta": "key-beta-9876543210abcdefghijklmnop"}


def make_settings(data_dir: Path, **overrides) -> Settings:
    values = dict(
        data_dir=data_dir, api_keys=",".join(f"{t}:{k}" for t, k in KEYS.items()), secret_key="test-secret", dev=False
    )
    return Settings(**(values | overrides))


@pytest.fixture
def factory(tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    """A migrated SQLite database in ``tmp_path``."""
    engine = make_engine(f"sqlite:///{tmp_path / 'store.db'}")
    upgrade(engine)
    yield make_sessionmaker(engine)
    engine.dispose()


@pytest.fixture
def app_client(tmp_path: Path) -> Iterator[TestClient]:
    """The API with its lifespan (migrations, embedded broker queue), the reaper off; tenant ``alpha``."""
    app = create_app(make_settings(tmp_path / "data"), run_reaper=False)
    sent: list[str] = []
    with TestClient(app, headers={"Authorization": f"Bearer {KEYS['alpha']}"}) as client:
        app.state.enqueue = sent.append  # no worker: record what would be sent
        client.sent = sent  # type: ignore[attr-defined]
        yield client


def add_image(
    client: TestClient, *, tenant: str = "alpha", kind: str = "volume", modality: str = "CT", meta: dict | None = None
) -> str:
    """An image row as an upload would leave it (no pixels: the API never reads them to create a job)."""
    image_id = str(uuid.uuid4())
    with client.app.state.sessionmaker() as session:
        session.add(
            Image(
                id=image_id,
                tenant=tenant,
                kind=kind,
                modality=modality,
                meta=meta or {},
                sha256="0" * 64,
                size_bytes=1,
                n_files=1,
                series_instance_uid=None,
            )
        )
        session.commit()
    return image_id


def add_job(session, *, tenant: str = "alpha", status: str = "succeeded", age_s: float = 0.0, **values) -> str:
    """A job row of ``tenant`` as a worker would leave it at ``status`` (``age_s`` seconds old); returns its id."""
    job_id = str(uuid.uuid4())
    now = utcnow() - timedelta(seconds=age_s)
    session.add(
        Job(
            id=job_id,
            tenant=tenant,
            pipeline="pet-ct",
            status=status,
            inputs={"fixed": "f", "moving": "m"},
            params={"method": "landmarks"},
            request_hash="0" * 64,
            max_attempts=3,
            attempts=1,
            result=RESULT,
            error={"type": "urn:registrar:problem:x", "title": "x", "status": 422, "detail": "d"},
            created_at=now,
            started_at=now,
            finished_at=now if status in ("succeeded", "failed") else None,
            updated_at=now,
            progress_stage=status,
            progress_fraction=0.5,
            **values,
        )
    )
    session.flush()
    return job_id


def statements(engine) -> list[str]:
    """The SQL of every statement ``engine`` executes from now on (appended as they run)."""
    seen: list[str] = []
    event.listen(engine, "before_cursor_execute", lambda *args: seen.append(args[2]))
    return seen
