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
    return {"pipeline": "pet-ct", "inputs": {"fixed": add_image(client), "moving": add_image(client, modality="PT")},
            "params": params}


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


@pytest.mark.parametrize(("params", "field"), [
    ({"method": "mi-4d"}, "params.method"),
    ({"scale": [1, 1]}, "params.scale"),
    ({"fusion": {"alpha_ct": 3}}, "params.fusion.alpha_ct"),
    ({"no_such": 1}, "params.no_such"),
])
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
    foreign = {"pipeline": "pet-ct", "inputs": {"fixed": add_image(app_client, tenant="beta"),
                                                "moving": add_image(app_client)}}
    assert _problem(app_client.post("/v1/jobs", json=foreign), 422, "unknown-image")["errors"][0]["field"] == "inputs.fixed"
    projection = {"pipeline": "pet-ct", "inputs": {"fixed": add_image(app_client),
                                                   "moving": add_image(app_client, kind="projection")}}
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


def test_cancel_a_queued_job_then_again_is_409(app_client):
    job_id = app_client.post("/v1/jobs", json=_pet_ct(app_client)).json()["id"]
    assert app_client.delete(f"/v1/jobs/{job_id}").json()["status"] == "cancelled"
    _problem(app_client.delete(f"/v1/jobs/{job_id}"), 409, "job-finished")
