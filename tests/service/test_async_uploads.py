"""``Prefer: respond-async`` on ``POST /v1/images``: 202 and a pending image that becomes what the synchronous
upload of the same files answers (the image record, or the problem), and what a pending image may not do."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from service.reaper import fail_abandoned_uploads
from service.store.artifacts import ArtifactStore
from service.store.models import Image
from service.uploads import StagedUpload, pending_image
from tests.service.conftest import add_image

ASYNC = {"Prefer": "respond-async, wait=0"}


def _settled(client, location: str) -> dict:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        record = client.get(location).json()
        if record["status"] != "pending":
            return record
        time.sleep(0.05)
    raise AssertionError(f"{location} still pending")


def _upload(client, name: str, content: bytes, headers: dict | None = None):
    return client.post("/v1/images", files=[("files", (name, content, "application/octet-stream"))], headers=headers)


def test_an_async_upload_becomes_the_image_the_synchronous_one_returns(app_client, tmp_path: Path):
    path = tmp_path / "ct.nii"
    sitk.WriteImage(
        sitk.GetImageFromArray(np.random.default_rng(3).normal(0, 1, (12, 14, 16)).astype(np.float32)), path
    )
    accepted = _upload(app_client, "ct.nii", path.read_bytes(), ASYNC)
    assert accepted.status_code == 202, accepted.text
    assert accepted.headers["preference-applied"] == "respond-async"
    pending = accepted.json()
    assert accepted.headers["location"] == f"/v1/images/{pending['id']}"
    assert pending["status"] == "pending" and pending["size"] is None and pending["error"] is None
    ready = _settled(app_client, accepted.headers["location"])
    synchronous = _upload(app_client, "ct.nii", path.read_bytes())
    assert synchronous.status_code == 201, synchronous.text
    same = {k: v for k, v in synchronous.json().items() if k not in ("id", "created_at")}
    assert {k: v for k, v in ready.items() if k not in ("id", "created_at")} == same
    assert ready["status"] == "ready" and ready["size"] == [16, 14, 12]
    assert list((app_client.app.state.settings.data_dir / "staging").iterdir()) == []


def test_an_async_upload_that_fails_validation_carries_the_synchronous_problem(app_client):
    content = b"this is not an image at all"
    accepted = _upload(app_client, "scan.nii", content, ASYNC)
    assert accepted.status_code == 202, accepted.text
    failed = _settled(app_client, accepted.headers["location"])
    refused = _upload(app_client, "scan.nii", content)
    assert refused.status_code in (400, 422), refused.text
    problem = {k: v for k, v in refused.json().items() if k != "instance"}
    assert failed["status"] == "failed" and failed["error"] == problem
    assert app_client.delete(accepted.headers["location"]).status_code == 204  # a failed image can go


def test_a_pending_image_is_no_job_input_and_cannot_be_deleted(app_client):
    moving = add_image(app_client, modality="PT")
    fixed = add_image(app_client)
    with app_client.app.state.sessionmaker() as session:
        session.get(Image, fixed).status = "pending"
        session.commit()
    body = {"pipeline": "pet-ct", "inputs": {"fixed": fixed, "moving": moving}, "params": {"method": "mi-slice"}}
    refused = app_client.post("/v1/jobs", json=body)
    assert refused.status_code == 422, refused.text
    assert refused.json()["type"].endswith(":image-not-ready")
    assert [e["field"] for e in refused.json()["errors"]] == ["inputs.fixed"]
    kept = app_client.delete(f"/v1/images/{fixed}")
    assert kept.status_code == 409 and kept.json()["type"].endswith(":image-pending")


def test_a_pending_image_whose_process_died_fails_and_a_live_one_stays_pending(app_client):
    state = app_client.app.state
    live_folder = ArtifactStore(state.settings.data_dir).new_staging_dir()  # another live process's upload
    dead_folder = state.settings.data_dir / "staging" / uuid.uuid4().hex  # its process died: nobody holds its lock
    dead_folder.mkdir()
    rows = {
        name: pending_image(StagedUpload(folder=folder), tenant="alpha")
        for name, folder in (
            ("live", live_folder),
            ("dead", dead_folder),
            ("swept", state.settings.data_dir / "staging" / uuid.uuid4().hex),
        )
    }
    with state.sessionmaker() as session:
        session.add_all(rows.values())
        session.commit()
    assert uuid.UUID(rows["live"].id).hex == live_folder.name  # the folder a pending image is known by

    assert sorted(fail_abandoned_uploads(state.sessionmaker, state.store)) == sorted(
        [rows["dead"].id, rows["swept"].id]
    )
    for name in ("dead", "swept"):
        record = app_client.get(f"/v1/images/{rows[name].id}").json()
        assert record["status"] == "failed", record
        assert record["error"]["status"] == 503 and record["error"]["type"].endswith(":ingest-interrupted")
    assert app_client.get(f"/v1/images/{rows['live'].id}").json()["status"] == "pending"
    assert fail_abandoned_uploads(state.sessionmaker, state.store) == []  # the live one again left alone
