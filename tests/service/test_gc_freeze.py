"""The API process moves what it built at start out of the garbage collector's sight (``gc.freeze``), so a full
collection walks only what requests made since (full collections of 60–131 ms stalled every request before)."""

from __future__ import annotations

import gc

from fastapi.testclient import TestClient

from service.main import create_app
from tests.service.conftest import make_settings


def test_the_started_api_has_frozen_its_start_up_objects(tmp_path):
    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    with TestClient(create_app(make_settings(tmp_path / "data"), run_reaper=False)) as client:
        assert client.get("/healthz").status_code == 200
        assert gc.get_freeze_count() > 10_000  # the imported modules, the app, its routes and models
    gc.unfreeze()
