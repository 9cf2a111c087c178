"""Restarts of what the service stands on: Redis loses its queue, PostgreSQL goes away mid-run, the API is
SIGKILLed mid-upload. Private PostgreSQL and Redis servers (tests.integration.servers) that these tests stop and
start; the machine's shared ones are never touched."""

from __future__ import annotations

import json
import re
import shutil
import signal
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis

from service.broker import QUEUE
from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.servers import PrivatePostgres, PrivateRedis
from tests.integration.stack import (
    SlowUpload,
    Stack,
    landmark_job,
    outage_answers,
    outage_problem,
    reset_dir,
    staging_folders,
    wait_final,
    wait_past_loading,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]

FAST_RESEND = {"REGISTRAR_REQUEUE_AFTER_S": "2"}  # a queued job's lost message is sent again after 2 s


@pytest.fixture(scope="module")
def servers() -> Iterator[tuple[PrivatePostgres, PrivateRedis]]:
    """A private PostgreSQL cluster and Redis server for this module (in /tmp, reachable by the postgres user)."""
    root = Path(tempfile.mkdtemp(prefix="registrar-restarts-"))
    root.chmod(0o755)
    pg = PrivatePostgres(root / "postgres")
    rd = PrivateRedis(root)
    try:
        yield pg, rd
    finally:
        rd.stop()
        pg.stop()
        shutil.rmtree(root, ignore_errors=True)


def _stack(tmp_path: Path, pg: PrivatePostgres, rd: PrivateRedis, **env: str) -> Stack:
    """An API (started) over a new database of ``pg`` and ``rd``'s emptied broker."""
    redis.Redis.from_url(rd.url).flushall()
    database = f"restarts_{uuid.uuid4().hex[:8]}"
    stack = Stack(
        data_dir=reset_dir(tmp_path / "s") / "data", broker_url=rd.url, database_url=pg.create(database), extra_env=env
    )
    stack.start_api()
    return stack


def _submit(client: httpx.Client, body: dict, n: int) -> list[str]:
    ids = []
    for _ in range(n):
        created = client.post("/v1/jobs", json=body)
        assert created.status_code == 202, created.text
        ids.append(created.json()["id"])
    return ids


def _assert_each_succeeded_once(stack: Stack, job_ids: list[str]) -> None:
    """Every job succeeded on its first attempt, with one artifact set (the one its result names)."""
    client = stack.client()
    for job_id in job_ids:
        job = wait_final(client, job_id, timeout_s=300)
        assert job["status"] == "succeeded", job
        assert job["attempts"] == 1, job
        sets = sorted(p.name for p in (stack.data_dir / "artifacts" / job_id).iterdir())
        assert sets == ["attempt-1"], (job_id, sets)
        listing = client.get(f"/v1/jobs/{job_id}/artifacts").json()["data"]
        assert sorted(a["name"] for a in listing) == sorted(job["result"]["artifacts"])


def test_redis_restart_with_50_jobs_queued(servers, tmp_path):
    """Redis restarts (nothing persisted) while 50 jobs wait in its queue with no worker: the reaper sends each
    job's message again from its database row, and each job runs exactly once."""
    pg, rd = servers
    stack = _stack(tmp_path, pg, rd, **FAST_RESEND)
    try:
        client = stack.client()
        job_ids = _submit(client, landmark_job(client, tmp_path, (32, 48, 48)), 50)
        queued = redis.Redis.from_url(rd.url).lrange(QUEUE, 0, -1)  # the reaper may have sent some again
        lost = {json.loads(message)["headers"]["id"] for message in queued}  # Celery task ids
        assert len(lost) >= 50
        rd.stop()
        rd.start()
        stack.start_worker()
        _assert_each_succeeded_once(stack, job_ids)
        ran = set(re.findall(r"registrar\.run_job\[([0-9a-f-]+)\] received", stack.log("worker")))
        assert len(ran) >= 50 and not ran & lost  # every job ran from a message the reaper sent after the restart
    finally:
        stack.stop()


def test_postgres_restart_mid_run(servers, tmp_path):
    """PostgreSQL stops (``pg_ctl stop -m fast``) while a job runs and others wait: every route answers a 503
    problem meanwhile (liveness stays 200), and once it is back every job succeeds on its first attempt (the
    running job's writes wait the outage out; the heartbeat timeout, 30 s here, bounds how long)."""
    pg, rd = servers
    stack = _stack(tmp_path, pg, rd, REGISTRAR_HEARTBEAT_TIMEOUT_S="30", **FAST_RESEND)
    try:
        client = stack.client()
        stack.start_worker()
        body = landmark_job(client, tmp_path, (80, 160, 160))  # a job resamples and fuses for a second or more
        job_ids = _submit(client, body, 4)
        wait_past_loading(client, job_ids[0])
        pg.stop()
        try:
            answers = []
            for _ in range(6):  # about 3 s down: several of the running job's heartbeats and progress writes
                answers += outage_answers(client, job_ids[-1], body)
                time.sleep(0.5)
            assert client.get("/healthz").status_code == 200
        finally:
            pg.start()
        for route, response in answers:
            assert outage_problem(route, response), (route, response.status_code, response.text)
        deadline = time.monotonic() + 60
        while client.get("/readyz").status_code != 200:
            assert time.monotonic() < deadline, "API not ready after the restart"
            time.sleep(0.2)
        assert client.get(f"/v1/jobs/{job_ids[-1]}").status_code == 200
        _assert_each_succeeded_once(stack, job_ids)
        assert "database unreachable" in stack.log("worker"), "the outage reached the running job's writes"
    finally:
        stack.stop()


def _wait(condition, what: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def test_api_sigkill_mid_upload_sweeps_staging_at_start(tmp_path):
    """Two API processes share a data folder; each has an upload half received. One is SIGKILLed and started
    again: its start removes the dead upload's staging folder and leaves the live one of the other API, which
    then completes. No image row was left by the killed upload, and a new upload works."""
    data = reset_dir(tmp_path / "s") / "data"
    pair = pet_ct_pair(np.random.default_rng(5), ct_shape=(64, 128, 128))
    path = write_nifti(pair.ct, tmp_path / "ct.nii")  # 4 MiB uncompressed: several 1 MiB staging writes
    first = 3 << 20
    victim, survivor = Stack(data_dir=data, broker_url="embedded"), Stack(data_dir=data, broker_url="embedded")
    victim.start_api()
    survivor.start_api()
    try:
        headers = dict(victim.client().headers)
        doomed = SlowUpload(victim.base_url, headers, path, first)
        live = SlowUpload(survivor.base_url, headers, path, first)
        doomed.start()
        live.start()
        _wait(
            lambda: len(staging_folders(data)) == 2 and all(any(p.iterdir()) for p in staging_folders(data)),
            "both staged",
        )
        before = staging_folders(data)
        assert victim.api is not None
        victim.api.send_signal(signal.SIGKILL)
        victim.api.wait(timeout=10)
        doomed.go.set()  # the rest of its body meets a closed connection
        doomed.join(timeout=30)
        assert doomed.response is None and doomed.error is not None  # the connection died with the process
        assert staging_folders(data) == before  # a killed process removes nothing
        victim.start_api()
        (kept,) = staging_folders(data)  # the dead upload's folder went, the live one stayed
        assert kept in before
        assert victim.client().get("/v1/images").json()["data"] == []
        live.go.set()
        live.join(timeout=60)
        assert live.response is not None and live.response.status_code == 201, (live.error, live.response)
        fresh = victim.client().post("/v1/images", files=[("files", (path.name, path.read_bytes()))])
        assert fresh.status_code == 201, fresh.text
        listed = {image["id"] for image in victim.client().get("/v1/images").json()["data"]}
        assert listed == {live.response.json()["id"], fresh.json()["id"]}
        assert staging_folders(data) == []
        assert "removed 1 staging folders" in victim.log("api")
    finally:
        victim.stop()
        survivor.stop()
