"""``/v1/jobs`` in-process: typed validation, problem bodies, idempotency, pagination, tenant isolation."""

from __future__ import annotations

import pytest

from tests.service.conftest import KEYS, add_image

PROBLEM = "application/problem+json"


def _problem(response, status: int, code: str | None = None) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(PROBLEM)
    body = response.json()
    assert body["status"] == status and body["type"].startswith("urn:registrar:problem:")
    if code is not None:
        assert body["type"].endswith(f":{code}"), body
    return body


def _pet_ct(client, **params) -> dict:
    return {
        "pipeline": "pet-ct",
        "inputs": {"fixed": add_image(client), "moving": add_image(client, modality="PT")},
        "params": params,
    }


def test_a_valid_job_is_queued_and_sent(app_client):
    response = app_client.post("/v1/jobs", json=_pet_ct(app_client, method="mi-slice"))
    assert response.status_code == 202, response.text
    job = response.json()
    assert job["status"] == "queued" and job["params"] == {"method": "mi-slice"}
    assert response.headers["location"] == f"/v1/jobs/{job['id']}"
    assert app_client.sent == [job["id"]]


def test_unknown_pipeline_names_the_pipeline_field(app_client):
    body = _problem(app_client.post("/v1/jobs", json={"pipeline": "ct-ct", "inputs": {}}), 422, "invalid-request")
    assert [e["field"] for e in body["errors"]] == ["pipeline"]


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"method": "mi-4d"}, "params.method"),
        ({"scale": [1, 1]}, "params.scale"),
        ({"fusion": {"alpha_ct": 3}}, "params.fusion.alpha_ct"),
        ({"no_such": 1}, "params.no_such"),
        (
            {"method": "landmarks", "landmarks": {"fixed_mm": [[0, 0], [9, 1]], "moving_mm": [[0, 0], [9, 1]]}},
            "params.landmarks",
        ),
        (
            {"landmarks": {"fixed_mm": [[0, 0], [1, 1], [2, 2]], "moving_mm": [[0, 0], [9, 1], [3, 7]]}},
            "params.landmarks",
        ),
        (
            {"landmarks": {"fixed_mm": [[0, 0], [9, 1], [3, 7]], "moving_mm": [[0, 0, 0], [9, 1, 0], [3, 7, 0]]}},
            "params.landmarks",
        ),
    ],
)
def test_bad_params_name_the_field_as_written(app_client, params, field):
    body = _problem(app_client.post("/v1/jobs", json=_pet_ct(app_client, **params)), 422, "invalid-params")
    assert any(e["field"].startswith(field) for e in body["errors"]), body["errors"]


def test_missing_and_extra_inputs(app_client):
    body = _problem(app_client.post("/v1/jobs", json={"pipeline": "pet-ct", "inputs": {"fixed": "x"}}), 422)
    assert [e["field"] for e in body["errors"]] == ["inputs.moving"]
    job = _pet_ct(app_client)
    job["inputs"]["extra"] = "y"
    assert any(e["field"] == "inputs.extra" for e in _problem(app_client.post("/v1/jobs", json=job), 422)["errors"])


def test_inputs_must_be_the_callers_images_of_the_right_kind(app_client):
    foreign = {
        "pipeline": "pet-ct",
        "inputs": {"fixed": add_image(app_client, tenant="beta"), "moving": add_image(app_client)},
    }
    assert (
        _problem(app_client.post("/v1/jobs", json=foreign), 422, "unknown-image")["errors"][0]["field"]
        == "inputs.fixed"
    )
    projection = {
        "pipeline": "pet-ct",
        "inputs": {"fixed": add_image(app_client), "moving": add_image(app_client, kind="projection")},
    }
    _problem(app_client.post("/v1/jobs", json=projection), 422, "wrong-image-kind")


def test_dsa_views_need_one_entry_per_view_and_a_geometry(app_client):
    mra, dsa = add_image(app_client, modality="MR"), add_image(app_client, kind="projection", modality="XA")
    job = {"pipeline": "dsa-mra", "inputs": {"mra": mra, "dsa": [dsa]}}
    body = _problem(app_client.post("/v1/jobs", json=job), 422, "missing-geometry")
    assert body["errors"][0]["field"] == "params.geometry[0]" and "(0018,1110)" in body["detail"]
    geometry = {"source_detector_mm": 1000, "pixel_spacing_mm": [0.3, 0.3]}
    two = {**job, "params": {"geometry": [geometry, geometry]}}
    assert _problem(app_client.post("/v1/jobs", json=two), 422)["errors"][0]["field"] == "params.geometry"
    ok = {**job, "params": {"geometry": [geometry]}}
    assert app_client.post("/v1/jobs", json=ok).status_code == 202


def test_idempotency_key_replays_or_conflicts(app_client):
    job = _pet_ct(app_client)
    first = app_client.post("/v1/jobs", json=job, headers={"Idempotency-Key": "k1"})
    again = app_client.post("/v1/jobs", json=job, headers={"Idempotency-Key": "k1"})
    assert first.status_code == again.status_code == 202 and first.json()["id"] == again.json()["id"]
    assert app_client.sent == [first.json()["id"]]  # the replay sends nothing
    other = {**job, "params": {"method": "mi-slice"}}
    _problem(app_client.post("/v1/jobs", json=other, headers={"Idempotency-Key": "k1"}), 409, "idempotency-conflict")


def test_pagination_is_newest_first_and_complete(app_client):
    ids = [app_client.post("/v1/jobs", json=_pet_ct(app_client)).json()["id"] for _ in range(5)]
    seen, cursor = [], None
    while True:
        page = app_client.get("/v1/jobs", params={"limit": 2, **({"cursor": cursor} if cursor else {})}).json()
        seen += [job["id"] for job in page["data"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == ids[::-1]
    _problem(app_client.get("/v1/jobs", params={"cursor": "not-a-cursor"}), 422)
    _problem(app_client.get("/v1/jobs", params={"limit": 0}), 422, "invalid-request")


def test_other_tenants_get_404_and_no_key_gets_401(app_client):
    job_id = app_client.post("/v1/jobs", json=_pet_ct(app_client)).json()["id"]
    beta = {"Authorization": f"Bearer {KEYS['beta']}"}
    _problem(app_client.get(f"/v1/jobs/{job_id}", headers=beta), 404, "not-found")
    _problem(app_client.delete(f"/v1/jobs/{job_id}", headers=beta), 404)
    assert app_client.get("/v1/jobs", headers=beta).json()["data"] == []
    response = app_client.get(f"/v1/jobs/{job_id}", headers={"Authorization": "Bearer wrong"})
    assert _problem(response, 401, "unauthorized") and response.headers["www-authenticate"] == "Bearer"


def test_delete_cancels_a_queued_job_then_deletes_the_finished_one(app_client):
    job_id = app_client.post("/v1/jobs", json=_pet_ct(app_client)).json()["id"]
    cancelled = app_client.delete(f"/v1/jobs/{job_id}")
    assert cancelled.status_code == 202 and cancelled.json()["status"] == "cancelled"
    assert app_client.delete(f"/v1/jobs/{job_id}").status_code == 204
    _problem(app_client.get(f"/v1/jobs/{job_id}"), 404, "not-found")
    assert app_client.get("/v1/jobs").json()["data"] == []


def test_active_jobs_per_tenant_are_capped_with_retry_after(tmp_path):
    from fastapi.testclient import TestClient

    from service.main import create_app
    from tests.service.conftest import make_settings

    app = create_app(make_settings(tmp_path / "data", max_active_jobs_per_tenant=2), run_reaper=False)
    with TestClient(app, headers={"Authorization": f"Bearer {KEYS['alpha']}"}) as client:
        app.state.enqueue = lambda job_id: None
        bodies = [_pet_ct(client) for _ in range(3)]
        assert [client.post("/v1/jobs", json=b).status_code for b in bodies[:2]] == [202, 202]
        response = client.post("/v1/jobs", json=bodies[2])
        assert _problem(response, 429, "too-many-jobs") and response.headers["retry-after"] == "30"
        beta = {"Authorization": f"Bearer {KEYS['beta']}"}
        other = {
            "pipeline": "pet-ct",
            "inputs": {"fixed": add_image(client, tenant="beta"), "moving": add_image(client, tenant="beta")},
        }
        assert client.post("/v1/jobs", json=other, headers=beta).status_code == 202  # per tenant


def test_json_bodies_are_size_limited(app_client):
    big = {"pipeline": "pet-ct", "inputs": {"fixed": "a", "moving": "b"}, "params": {"pad": "x" * (2 * 1024 * 1024)}}
    _problem(app_client.post("/v1/jobs", json=big), 413, "too-large")


def test_api_answers_carry_security_headers(app_client):
    response = app_client.get("/v1/jobs")
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["cache-control"] == "no-store"
    assert "default-src 'none'" in response.headers["content-security-policy"]
    assert app_client.get("/docs").status_code == 404  # its scripts come from a CDN: development only


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("http://x:99999/", "not a valid URL"),
        ("http://[::1", "not a valid URL"),
        ("ftp://127.0.0.1/", "http(s)"),
        ("http://127.0.0.1:6379/", "not in REGISTRAR_CALLBACK_ALLOWED_HOSTS"),
        ("http://user:pw@127.0.0.1/", "credentials"),
    ],
)
def test_bad_callback_urls_are_422(app_client, url, reason):
    body = _problem(app_client.post("/v1/jobs", json={**_pet_ct(app_client), "callback_url": url}), 422)
    assert body["errors"][0]["field"] == "callback_url" and reason in body["detail"]


def test_concurrent_posts_with_one_idempotency_key_make_one_job(app_client):
    from concurrent.futures import ThreadPoolExecutor

    body = _pet_ct(app_client)
    with ThreadPoolExecutor(8) as pool:
        responses = list(
            pool.map(lambda _: app_client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "race"}), range(16))
        )
    assert {r.status_code for r in responses} == {202}, [r.text for r in responses if r.status_code != 202]
    assert len({r.json()["id"] for r in responses}) == 1
    assert len(app_client.sent) == 1


def test_a_read_returns_a_stored_result_as_stored_even_one_an_older_worker_wrote(app_client):
    from service.store.models import Job

    stored = {
        "transform": {
            "type": "rigid",
            "matrix": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
        },
        "legacy_key": [1, 2],
    }  # no report: older shape
    with app_client.app.state.sessionmaker() as session:
        session.add(
            Job(
                id="00000000-0000-4000-8000-000000000001",
                tenant="alpha",
                pipeline="pet-ct",
                status="succeeded",
                inputs={},
                params={},
                request_hash="0" * 64,
                max_attempts=1,
                result=stored,
            )
        )
        session.commit()
    response = app_client.get("/v1/jobs/00000000-0000-4000-8000-000000000001")
    assert response.status_code == 200, response.text
    assert response.json()["result"] == stored
