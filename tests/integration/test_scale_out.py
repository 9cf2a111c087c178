"""Scale-out as deployed: two API processes and two workers over one PostgreSQL, one Redis and one data folder.

Jobs created through either API are run once each by whichever worker takes them; every record and
artifact is the same through both APIs; the workers share the load.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
import psycopg
import pytest
import redis

from tests.integration.conftest import PG_ADMIN, REDIS_SCALE_OUT_URL, _drop_postgres, _fresh_postgres
from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.stack import Stack, reset_dir, wait_final
from tests.integration.test_landmarks_job import landmark_params, upload

pytestmark = pytest.mark.integration

JOBS = 8


def _wait_warm(folder: Path, *, count: int, timeout_s: float = 900) -> None:
    """Until ``count`` worker pool processes left their readiness marker (kernels compiled or loaded)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if len(list(folder.glob("*.ready"))) >= count:
            return
        time.sleep(0.5)
    raise TimeoutError(f"fewer than {count} warm workers after {timeout_s} s")


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    root = reset_dir(tmp_path_factory.mktemp("scale-out"))
    redis.Redis.from_url(REDIS_SCALE_OUT_URL).flushdb()
    database = _fresh_postgres()
    url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{database}"
    # Same data folder, database and broker; each API its own port and log file.
    first = Stack(data_dir=root / "data", broker_url=REDIS_SCALE_OUT_URL, database_url=url)
    second = Stack(data_dir=root / "data", broker_url=REDIS_SCALE_OUT_URL, database_url=url)
    try:
        first.start_api()
        second.start_api()
        first.start_worker()
        first.start_worker()
        _wait_warm(root / "data" / "workers", count=2)
        yield first, second, database
    finally:
        first.stop()
        second.stop()
        _drop_postgres(database)


def test_jobs_from_two_apis_run_once_each_on_two_workers(replicas, tmp_path):
    first, second, database = replicas
    pair = pet_ct_pair(np.random.default_rng(11))
    a, b = first.client(), second.client()
    ct = upload(a, [write_nifti(pair.ct, tmp_path / "ct.nii.gz")])
    pet = upload(b, [write_nifti(pair.pet, tmp_path / "pet.nii.gz")])
    assert ct.status_code == 201 and pet.status_code == 201, (ct.text, pet.text)
    # An image uploaded through one API is the same record through the other.
    assert b.get(f"/v1/images/{ct.json()['id']}").json() == ct.json()

    body = {
        "pipeline": "pet-ct",
        "inputs": {"fixed": ct.json()["id"], "moving": pet.json()["id"]},
        "params": landmark_params(pair),
    }
    created = [(a if k % 2 else b).post("/v1/jobs", json=body) for k in range(JOBS)]
    assert all(r.status_code == 202 for r in created), [r.text for r in created]
    ids = [r.json()["id"] for r in created]

    finals = [wait_final(a, job_id, timeout_s=600) for job_id in ids]
    assert [job["status"] for job in finals] == ["succeeded"] * JOBS, [job.get("error") for job in finals]
    assert all(job["attempts"] == 1 for job in finals)
    matrices = {str(np.round(job["result"]["transform"]["matrix"], 9).tolist()) for job in finals}
    assert len(matrices) == 1  # the same inputs, the same answer, whichever worker ran it

    for job_id in ids:
        assert a.get(f"/v1/jobs/{job_id}").json() == b.get(f"/v1/jobs/{job_id}").json()
        listed = {item["name"]: item["sha256"] for item in b.get(f"/v1/jobs/{job_id}/artifacts").json()["data"]}
        body_a = a.get(f"/v1/jobs/{job_id}/artifacts/transform.json")
        assert body_a.status_code == 200
        assert hashlib.sha256(body_a.content).hexdigest() == listed["transform.json"]
    assert {job["id"] for job in a.get("/v1/jobs", params={"limit": 50}).json()["data"]} >= set(ids)

    # Both workers took jobs: the claims name two different worker ids, each job claimed once.
    with psycopg.connect(PG_ADMIN.replace("dbname=postgres", f"dbname={database}")) as conn:
        rows = conn.execute("SELECT worker_id, attempts FROM jobs WHERE id = ANY(%s)", (ids,)).fetchall()
    assert len({worker for worker, _ in rows}) >= 2, rows
    assert {attempts for _, attempts in rows} == {1}
