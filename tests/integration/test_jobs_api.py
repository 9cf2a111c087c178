"""The jobs API over HTTP: validation, idempotency, pagination, cancel, callbacks, health, metrics, tenants."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pytest

from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.stack import Stack, free_port, reset_dir, wait_final

pytestmark = pytest.mark.integration


def upload_pair(client, seed: int, folder) -> tuple:
    """A landmark CT/PET phantom pair uploaded as NIfTI; returns (pair, {"ct": id, "pet": id})."""
    pair = pet_ct_pair(np.random.default_rng(seed))
    ids = {}
    for name, image in (("ct", pair.ct), ("pet", pair.pet)):
        path = write_nifti(image, folder / f"{name}.nii.gz")
        response = client.post("/v1/images", files=[("files", (path.name, path.read_bytes(), "application/gzip"))])
        assert response.status_code == 201, response.text
        ids[name] = response.json()["id"]
    return pair, ids


@pytest.fixture(scope="module")
def images(embedded_stack, tmp_path_factory):
    return upload_pair(embedded_stack.client(), 3, tmp_path_factory.mktemp("jobs-api"))


def job_body(pair, ids, **extra):
    return {
        "pipeline": "pet-ct",
        "inputs": {"fixed": ids["ct"], "moving": ids["pet"]},
        "params": {
            "method": "landmarks",
            "landmarks": {"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()},
        },
        **extra,
    }


def assert_problem(response, status, code=None):
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json"
    body = response.json()
    assert body["status"] == status and body["title"] and "detail" in body
    if code:
        assert body["type"] == f"urn:registrar:problem:{code}", body
    return body


def test_framework_errors_are_problems(embedded_stack):
    client = embedded_stack.client()
    assert_problem(client.get("/v1/nothing-here"), 404, "not-found")
    assert_problem(client.put("/v1/jobs"), 405, "method-not-allowed")
    body = assert_problem(client.post("/v1/jobs", json={"pipeline": "nope"}), 422, "invalid-request")
    assert any(e["field"].endswith("pipeline") for e in body["errors"])
    assert_problem(client.post("/v1/jobs", content=b"{not json", headers={"Content-Type": "application/json"}), 422)


def test_job_validation_names_the_field(embedded_stack, images):
    pair, ids = images
    client = embedded_stack.client()
    body = job_body(pair, ids)
    body["params"] = {"method": "landmarks"}
    problem = assert_problem(client.post("/v1/jobs", json=body), 422, "invalid-params")
    assert any(e["field"].startswith("params") for e in problem["errors"])
    missing = job_body(pair, ids)
    del missing["inputs"]["moving"]
    assert assert_problem(client.post("/v1/jobs", json=missing), 422)["errors"][0]["field"] == "inputs.moving"
    unknown = job_body(pair, ids)
    unknown["inputs"]["moving"] = "00000000-0000-0000-0000-000000000000"
    assert_problem(client.post("/v1/jobs", json=unknown), 422, "unknown-image")
    few = job_body(pair, ids)
    few["params"]["landmarks"] = {"fixed_mm": [[0, 0, 0]] * 3, "moving_mm": [[0, 0, 0]] * 3}
    assert_problem(client.post("/v1/jobs", json=few), 422, "invalid-params")
    wrong_kind = {"pipeline": "dsa-mra", "inputs": {"mra": ids["ct"], "dsa": [ids["pet"]]}, "params": {}}
    assert_problem(client.post("/v1/jobs", json=wrong_kind), 422, "wrong-image-kind")


def test_idempotency_key(embedded_stack, images):
    pair, ids = images
    client = embedded_stack.client()
    key = f"idem-{time.time_ns()}"
    first = client.post("/v1/jobs", json=job_body(pair, ids), headers={"Idempotency-Key": key})
    again = client.post("/v1/jobs", json=job_body(pair, ids), headers={"Idempotency-Key": key})
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    other = job_body(pair, ids)
    other["params"]["fusion"] = {"alpha_ct": 0.5, "alpha_pet": 0.5}
    assert_problem(client.post("/v1/jobs", json=other, headers={"Idempotency-Key": key}), 409, "idempotency-conflict")
    # another tenant may use the same key for its own job
    beta = embedded_stack.client("beta")
    assert beta.post("/v1/jobs", json=job_body(pair, ids), headers={"Idempotency-Key": key}).status_code == 422
    wait_final(client, first.json()["id"])


def test_listing_pagination_and_filters(embedded_stack, images):
    pair, ids = images
    client = embedded_stack.client()
    created = [client.post("/v1/jobs", json=job_body(pair, ids)).json()["id"] for _ in range(5)]
    for job_id in created:
        wait_final(client, job_id)
    seen, cursor = [], None
    while True:
        page = client.get("/v1/jobs", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        assert len(page["data"]) <= 2
        seen.extend(job["id"] for job in page["data"])
        cursor = page["next_cursor"]
        if not cursor:
            break
    assert len(seen) == len(set(seen))
    positions = [seen.index(j) for j in created]
    assert positions == sorted(positions, reverse=True), "newest first"
    succeeded = client.get("/v1/jobs", params={"status": "succeeded", "limit": 100}).json()["data"]
    assert succeeded and all(job["status"] == "succeeded" for job in succeeded)
    assert client.get("/v1/jobs", params={"pipeline": "dsa-mra"}).json()["data"] == []
    assert_problem(client.get("/v1/jobs", params={"cursor": "garbage"}), 422)
    assert_problem(client.get("/v1/jobs", params={"status": "exploded"}), 422)


def test_delete_image_after_its_job_finished(embedded_stack, images, tmp_path):
    pair, ids = images
    client = embedded_stack.client()
    path = write_nifti(pair.ct, tmp_path / "ct.nii.gz")
    ct = client.post("/v1/images", files=[("files", (path.name, path.read_bytes(), "application/gzip"))]).json()["id"]
    job = client.post("/v1/jobs", json=job_body(pair, {"ct": ct, "pet": ids["pet"]})).json()
    assert wait_final(client, job["id"])["status"] == "succeeded"
    assert client.delete(f"/v1/images/{ct}").status_code == 204
    assert_problem(client.get(f"/v1/images/{ct}"), 404, "not-found")
    assert not (embedded_stack.data_dir / "images" / ct).exists()
    assert client.get(f"/v1/jobs/{job['id']}").json()["status"] == "succeeded"
    assert (embedded_stack.data_dir / "artifacts" / job["id"]).is_dir()
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204  # retention: result and artifacts go
    assert_problem(client.get(f"/v1/jobs/{job['id']}/artifacts"), 404, "not-found")
    assert not (embedded_stack.data_dir / "artifacts" / job["id"]).exists()


def test_cancel_queued_job(tmp_path):
    """With no worker running, a queued job is cancelled at once and never runs."""
    stack = Stack(data_dir=reset_dir(tmp_path / "s") / "data", broker_url="embedded")
    stack.start_api()
    try:
        client = stack.client()
        pair, ids = upload_pair(client, 5, tmp_path)
        job = client.post("/v1/jobs", json=job_body(pair, ids)).json()
        assert job["status"] == "queued"
        assert_problem(client.delete(f"/v1/images/{ids['ct']}"), 409, "image-in-use")
        cancelled = client.delete(f"/v1/jobs/{job['id']}")
        assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelled"
        stack.start_worker()
        time.sleep(3)
        assert client.get(f"/v1/jobs/{job['id']}").json()["status"] == "cancelled"
        assert client.get(f"/v1/jobs/{job['id']}").json()["attempts"] == 0
        assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204  # a finished job is deleted
        assert_problem(client.get(f"/v1/jobs/{job['id']}"), 404, "not-found")
    finally:
        stack.stop()


class _Receiver(BaseHTTPRequestHandler):
    received: list = []
    fail_first = 0

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        cls = type(self)
        cls.received.append((dict(self.headers), body))
        status = 503 if len(cls.received) <= cls.fail_first else 200
        self.send_response(status)
        self.end_headers()

    def log_message(self, *args):
        pass


def test_signed_callback_with_retries(tmp_path):
    port = free_port()
    _Receiver.received, _Receiver.fail_first = [], 2
    server = HTTPServer(("127.0.0.1", port), _Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    stack = Stack(
        data_dir=reset_dir(tmp_path / "s") / "data",
        broker_url="embedded",
        extra_env={"REGISTRAR_CALLBACK_ALLOWED_HOSTS": f"127.0.0.1:{port}"},
    )
    stack.start_api()
    stack.start_worker()
    try:
        client = stack.client()
        pair, ids = upload_pair(client, 9, tmp_path)
        refused = client.post("/v1/jobs", json=job_body(pair, ids, callback_url="http://169.254.169.254/latest"))
        assert_problem(refused, 422, "callback-not-allowed")
        job = client.post("/v1/jobs", json=job_body(pair, ids, callback_url=f"http://127.0.0.1:{port}/hook")).json()
        assert wait_final(client, job["id"])["status"] == "succeeded"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(_Receiver.received) < 3:
            time.sleep(0.2)
        assert len(_Receiver.received) == 3, "two failures, then the delivery that succeeds"
        secret = client.get("/v1/callback-secret").json()["secret"]
        headers, body = _Receiver.received[-1]
        mac = hmac.new(secret.encode(), f"{headers['X-Registrar-Timestamp']}.".encode() + body, hashlib.sha256)
        assert headers["X-Registrar-Signature"] == f"sha256={mac.hexdigest()}"
        assert json.loads(body)["id"] == job["id"] and json.loads(body)["status"] == "succeeded"
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            deliveries = client.get(f"/v1/jobs/{job['id']}").json()["deliveries"]
            if len(deliveries) == 3:
                break
            time.sleep(0.2)
        assert [d["response_status"] for d in deliveries] == [503, 503, 200]
        assert [d["delivered"] for d in deliveries] == [False, False, True]
    finally:
        stack.stop()
        server.shutdown()


def test_health_ready_metrics(embedded_stack, images):
    import httpx

    pair, ids = images
    client = embedded_stack.client()
    wait_final(client, client.post("/v1/jobs", json=job_body(pair, ids)).json()["id"])
    base = embedded_stack.base_url
    assert httpx.get(f"{base}/healthz").json() == {"status": "ok"}
    ready = httpx.get(f"{base}/readyz").json()
    assert ready["checks"] == {"database": "ok", "broker": "ok", "storage": "ok"}
    metrics = httpx.get(f"{base}/metrics")
    assert metrics.status_code == 200
    text = metrics.text
    assert 'registrar_jobs{status="succeeded"}' in text
    assert "registrar_queue_depth" in text
    assert 'registrar_stage_duration_seconds_count{pipeline="pet-ct",stage="register"}' in text


def test_tenant_isolation(embedded_stack, images):
    pair, ids = images
    alpha, beta = embedded_stack.client("alpha"), embedded_stack.client("beta")
    job = alpha.post("/v1/jobs", json=job_body(pair, ids)).json()
    wait_final(alpha, job["id"])
    for method, path in [
        ("GET", f"/v1/images/{ids['ct']}"),
        ("DELETE", f"/v1/images/{ids['ct']}"),
        ("GET", f"/v1/jobs/{job['id']}"),
        ("DELETE", f"/v1/jobs/{job['id']}"),
        ("GET", f"/v1/jobs/{job['id']}/events"),
        ("GET", f"/v1/jobs/{job['id']}/artifacts"),
        ("GET", f"/v1/jobs/{job['id']}/artifacts/fusion_axial.png"),
    ]:
        assert_problem(beta.request(method, path), 404, "not-found")
    assert all(j["id"] != job["id"] for j in beta.get("/v1/jobs", params={"limit": 100}).json()["data"])
    assert_problem(beta.post("/v1/jobs", json=job_body(pair, ids)), 422, "unknown-image")
    assert alpha.get(f"/v1/images/{ids['ct']}").status_code == 200
    assert alpha.get(f"/v1/jobs/{job['id']}/artifacts/fusion_axial.png").status_code == 200
    assert alpha.get("/v1/callback-secret").json()["secret"] != beta.get("/v1/callback-secret").json()["secret"]


def test_many_concurrent_readers_all_get_answers(embedded_stack, images):
    """100 concurrent clients reading one job: every answer a 200 (a connection pool smaller than the
    API's thread pool used to stall them into 30 s pool timeouts and 500s)."""
    import asyncio

    import httpx

    pair, ids = images
    client = embedded_stack.client()
    job = client.post("/v1/jobs", json=job_body(pair, ids)).json()
    wait_final(client, job["id"])

    async def hammer() -> list[int]:
        limits = httpx.Limits(max_connections=100)
        async with httpx.AsyncClient(
            base_url=embedded_stack.base_url, headers=dict(client.headers), limits=limits, timeout=120
        ) as session:

            async def one(_: int) -> int:
                return (await session.get(f"/v1/jobs/{job['id']}")).status_code

            return await asyncio.gather(*(one(i) for i in range(600)))

    statuses = asyncio.run(hammer())
    assert statuses == [200] * 600
