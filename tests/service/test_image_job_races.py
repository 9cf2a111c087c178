"""Deleting an image while a job that takes it is being created: a 409 or a 422, never a 500 or a job without inputs.

Each race is made deterministic by running the other request's step inside the first one's window (between its
check and its write), the way two API replicas interleave.
"""

from __future__ import annotations

import pytest
from sqlalchemy import select

from service.api.routes import jobs as job_routes
from service.store import images as image_rows
from service.store.models import Image, Job, JobInput
from tests.service.conftest import add_image


def _body(fixed: str, moving: str) -> dict:
    return {"pipeline": "pet-ct", "inputs": {"fixed": fixed, "moving": moving}, "params": {"method": "mi-slice"}}


def test_a_job_created_inside_a_delete_keeps_its_inputs_and_the_delete_is_409(app_client, monkeypatch):
    fixed, moving = add_image(app_client), add_image(app_client, modality="PT")
    checked = image_rows.in_use
    created: list[str] = []

    def in_use_then_a_job_arrives(session, image_id):
        answer = checked(session, image_id)
        if not created:  # the other replica's POST /v1/jobs commits between this check and the delete
            monkeypatch.setattr(image_rows, "in_use", checked)
            created.append(app_client.post("/v1/jobs", json=_body(fixed, moving)).json()["id"])
        return answer

    monkeypatch.setattr(image_rows, "in_use", in_use_then_a_job_arrives)
    response = app_client.delete(f"/v1/images/{fixed}")
    assert response.status_code == 409, response.text
    assert response.json()["type"].endswith(":image-in-use")
    with app_client.app.state.sessionmaker() as session:
        roles = set(session.scalars(select(JobInput.role).where(JobInput.job_id == created[0])))
        assert roles == {"fixed", "moving"}
        assert session.get(Image, fixed) is not None


def test_an_image_deleted_inside_a_job_creation_is_422_and_no_job_is_left(app_client, monkeypatch):
    fixed, moving = add_image(app_client), add_image(app_client, modality="PT")
    checked = job_routes._check_export

    def export_checked_then_the_image_goes(nodes, settings, tenant):
        checked(nodes, settings, tenant)
        # the other replica's DELETE /v1/images/{id} runs between the input check and the insert
        assert app_client.delete(f"/v1/images/{fixed}").status_code == 204

    monkeypatch.setattr(job_routes, "_check_export", export_checked_then_the_image_goes)
    response = app_client.post("/v1/jobs", json=_body(fixed, moving))
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["type"].endswith(":unknown-image") and [e["field"] for e in body["errors"]] == ["inputs.fixed"]
    with app_client.app.state.sessionmaker() as session:
        assert session.scalars(select(Job)).all() == []


@pytest.mark.parametrize("status", ["succeeded", "failed", "cancelled"])
def test_an_image_of_finished_jobs_only_is_deleted(app_client, status):
    fixed, moving = add_image(app_client), add_image(app_client, modality="PT")
    job_id = app_client.post("/v1/jobs", json=_body(fixed, moving)).json()["id"]
    with app_client.app.state.sessionmaker() as session:
        session.get(Job, job_id).status = status
        session.commit()
    assert app_client.delete(f"/v1/images/{fixed}").status_code == 204
    assert app_client.get(f"/v1/jobs/{job_id}").json()["inputs"]["fixed"] == fixed  # the id stays in the record
