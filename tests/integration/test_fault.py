"""Kill the worker (main process and pool child, SIGKILL) mid-job: the DB-owned job still finishes, once."""

from __future__ import annotations

import hashlib
import io
import time

import numpy as np
import pytest
import redis
from PIL import Image as PILImage

from tests.integration.conftest import REDIS_FAULT_URL
from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.stack import Stack, reset_dir, wait_final, wait_past_loading

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def big_pair(tmp_path_factory):
    """Large enough (CT 320×320×160) that resampling and fusion take seconds: room to kill the worker."""
    pair = pet_ct_pair(np.random.default_rng(11), ct_shape=(160, 320, 320), ct_spacing=0.5, pet_spacing=1.0)
    folder = tmp_path_factory.mktemp("big")
    return pair, write_nifti(pair.ct, folder / "ct.nii.gz"), write_nifti(pair.pet, folder / "pet.nii.gz")


def _start(tmp_path, broker: str, **env) -> Stack:
    if broker != "embedded":
        redis.Redis.from_url(broker).flushdb()
    stack = Stack(data_dir=reset_dir(tmp_path / "s") / "data", broker_url=broker, extra_env=env)
    stack.start_api()
    return stack


def _submit(stack, big_pair) -> str:
    pair, ct_path, pet_path = big_pair
    client = stack.client()
    ids = [
        client.post("/v1/images", files=[("files", (p.name, p.read_bytes(), "application/gzip"))]).json()["id"]
        for p in (ct_path, pet_path)
    ]
    body = {
        "pipeline": "pet-ct",
        "inputs": {"fixed": ids[0], "moving": ids[1]},
        "params": {
            "method": "landmarks",
            "landmarks": {"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()},
        },
    }
    return client.post("/v1/jobs", json=body).json()["id"]


def _kill_while_running(stack, job_id) -> None:
    client = stack.client()
    wait_past_loading(client, job_id, timeout_s=120)
    killed = stack.kill_worker(stack.workers[-1])
    assert len(killed) >= 2, "main process and at least one pool child"
    assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "running"


@pytest.mark.parametrize("broker", ["embedded", REDIS_FAULT_URL], ids=["embedded", "redis"])
def test_job_survives_sigkill_of_worker(tmp_path, big_pair, broker):
    stack = _start(tmp_path, broker)
    try:
        stack.start_worker()
        job_id = _submit(stack, big_pair)
        _kill_while_running(stack, job_id)
        stack.start_worker()
        client = stack.client()
        job = wait_final(client, job_id, timeout_s=300)
        assert job["status"] == "succeeded", job
        assert 2 <= job["attempts"] <= 3
        matrix = np.array(job["result"]["transform"]["matrix"])
        assert np.abs(matrix - big_pair[0].matrix).max() < 1e-6
        listing = client.get(f"/v1/jobs/{job_id}/artifacts").json()["data"]
        assert {a["name"] for a in listing} == set(job["result"]["artifacts"])
        for artifact in listing:
            content = client.get(artifact["url"]).content
            assert hashlib.sha256(content).hexdigest() == artifact["sha256"], artifact["name"]
            if artifact["name"].endswith(".png"):
                PILImage.open(io.BytesIO(content)).load()
        assert not list((stack.data_dir / "work").glob(f"{job_id}/*")), "scratch directories cleaned"
    finally:
        stack.stop()


def test_attempt_cap_fails_the_job(tmp_path, big_pair):
    stack = _start(tmp_path, "embedded", REGISTRAR_JOB_MAX_ATTEMPTS="1")
    try:
        stack.start_worker()
        job_id = _submit(stack, big_pair)
        _kill_while_running(stack, job_id)
        stack.start_worker()
        job = wait_final(stack.client(), job_id, timeout_s=120)
        assert job["status"] == "failed"
        assert job["attempts"] == 1
        assert job["error"]["type"] == "urn:registrar:problem:attempts-exhausted"
    finally:
        stack.stop()


def test_cancel_running_job_stops_at_a_stage_boundary(tmp_path, big_pair):
    stack = _start(tmp_path, "embedded")
    try:
        stack.start_worker()
        client = stack.client()
        job_id = _submit(stack, big_pair)
        deadline = time.monotonic() + 120
        while client.get(f"/v1/jobs/{job_id}").json()["status"] != "running" and time.monotonic() < deadline:
            time.sleep(0.05)
        response = client.delete(f"/v1/jobs/{job_id}")
        assert response.status_code == 202
        job = wait_final(client, job_id, timeout_s=120)
        assert job["status"] == "cancelled", job
        assert job["result"] is None
        assert client.get(f"/v1/jobs/{job_id}/artifacts").json()["data"] == []
    finally:
        stack.stop()
