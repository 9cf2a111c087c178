"""OpenAPI links: which answer's id feeds which operation (an uploaded image → its reads, its delete and a job;
a created job → every job route). Clients and fuzzers (schemathesis's stateful phase) follow them to real ids."""

from __future__ import annotations

from typing import Any

ID = "$response.body#/id"  # both answers name their resource "id"

#: Operations that take a job id, and the parameters each link fills besides ``job_id``.
_JOB_OPERATIONS = (
    "get_job",
    "cancel_job",
    "job_events",
    "list_artifacts",
    "get_artifact",
    "export_job",
    "navigate",
    "list_slices",
    "get_slice",
)


def _image_links() -> dict[str, Any]:
    links: dict[str, Any] = {
        name: {"operationId": name, "parameters": {"image_id": ID}} for name in ("get_image", "delete_image")
    }
    links["create_pet_ct_job"] = {
        "operationId": "create_job",
        "description": "a PET/CT job registering the uploaded volume to itself",
        "requestBody": {"pipeline": "pet-ct", "inputs": {"fixed": ID, "moving": ID}},
    }
    return links


def _job_links() -> dict[str, Any]:
    return {name: {"operationId": name, "parameters": {"job_id": ID}} for name in _JOB_OPERATIONS}


def add_links(document: dict[str, Any]) -> dict[str, Any]:
    """``document`` with the links above on ``POST /v1/images`` (201) and ``POST /v1/jobs`` (202); in place."""
    paths = document["paths"]
    paths["/v1/images"]["post"]["responses"]["201"]["links"] = _image_links()
    paths["/v1/jobs"]["post"]["responses"]["202"]["links"] = _job_links()
    return document
