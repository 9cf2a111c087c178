"""What schemathesis found (tests/integration/test_schemathesis.py), each fixed at its root and held here."""

from __future__ import annotations

from service.uploads import _staged_name


def test_a_405_allows_every_method_of_the_path(app_client):
    for path, allowed in (("/v1/images/x", "DELETE, GET"), ("/v1/jobs", "GET, POST"), ("/v1/jobs/x", "DELETE, GET")):
        response = app_client.options(path)
        assert response.status_code == 405
        assert response.headers["allow"] == allowed, path
        assert response.headers["content-type"] == "application/problem+json"


def test_a_body_that_is_not_utf8_is_a_422_naming_the_body(app_client):
    response = app_client.post(
        "/v1/jobs", content=b'{"pipeline": "\xff"}', headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 422
    body = response.json()
    assert body["type"] == "urn:registrar:problem:invalid-request"
    assert body["errors"] == [{"field": "body", "reason": "the body is not UTF-8 encoded JSON"}]


def test_json_nested_too_deeply_is_a_422_naming_the_body(app_client):
    depth = 100_000  # past the JSON decoder's recursion limit, well under the 1 MiB body limit
    response = app_client.post(
        "/v1/jobs", content=b"[" * depth + b"]" * depth, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 422
    assert response.json()["errors"] == [{"field": "body", "reason": "the JSON is nested too deeply"}]


def test_the_upload_form_declares_its_only_field_and_refuses_others(app_client):
    schema = app_client.get("/openapi.json").json()["paths"]["/v1/images"]["post"]["requestBody"]["content"]
    form = schema["multipart/form-data"]
    assert form["schema"]["additionalProperties"] is False and form["schema"]["properties"]["files"]["minItems"] == 1
    assert "application/gzip" in form["encoding"]["files"]["contentType"]
    response = app_client.post("/v1/images", files=[("notes", ("a.txt", b"hello", "application/octet-stream"))])
    assert response.status_code == 422 and response.json()["type"] == "urn:registrar:problem:unexpected-field"


def test_a_part_without_a_suffix_takes_its_format_from_its_media_type():
    assert _staged_name("files", 0, "application/gzip") == "00000.nii.gz"
    assert _staged_name("files", 1, "application/zip") == "00001.zip"
    assert _staged_name("scan.nii.gz", 2, "application/zip") == "00002.nii.gz"  # the name's suffix wins
    assert _staged_name("IM0001", 3, "application/octet-stream") == "00003"  # DICOM


def test_links_lead_from_an_image_to_a_job_and_from_a_job_to_its_routes(app_client):
    paths = app_client.get("/openapi.json").json()["paths"]
    image_links = paths["/v1/images"]["post"]["responses"]["201"]["links"]
    assert image_links["get_image"]["parameters"] == {"image_id": "$response.body#/id"}
    assert image_links["create_pet_ct_job"]["requestBody"]["inputs"]["fixed"] == "$response.body#/id"
    job_links = paths["/v1/jobs"]["post"]["responses"]["202"]["links"]
    operations = {op["operationId"] for methods in paths.values() for op in methods.values()}
    assert {link["operationId"] for link in job_links.values()} <= operations
    assert {"get_job", "cancel_job", "list_artifacts", "get_artifact", "navigate"} <= set(job_links)
