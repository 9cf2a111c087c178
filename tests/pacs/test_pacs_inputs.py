"""Job inputs from a PACS by reference: checked on the node at creation, retrieved by the worker before the job runs.

Against stand-ins at the edge (``FakeDicomWeb`` for QIDO-RS/WADO-RS, ``FakePacs`` for C-FIND/C-MOVE
into the service's own SCP): role assignment by modality, every problem the API and the worker
answer, and that a failed retrieval leaves no image, link or file behind.
"""

from __future__ import annotations

import json
from pathlib import Path

import pydicom
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.main import create_app
from service.problems import ProblemError
from service.store.models import Image, JobInput, ReceivedSeries
from tests.integration.stack import free_port
from tests.pacs import dimse
from tests.pacs.conftest import auth, make_settings, worker_context
from tests.pacs.fake_dicomweb import FakeDicomWeb
from tests.pacs.fake_pacs import FakePacs
from tests.pacs.series import study_files
from worker.pipelines.base import Progress
from worker.retrieve import retrieve_inputs


@pytest.fixture
def web():
    origin = FakeDicomWeb()
    yield origin
    origin.stop()


@pytest.fixture
def slow():
    origin = FakeDicomWeb()
    origin.delay_s = 2.0
    yield origin
    origin.stop()


@pytest.fixture
def api(tmp_path: Path, web: FakeDicomWeb, slow: FakeDicomWeb, pacs: FakePacs):
    nodes = [
        web.node("web", ["alpha"]),
        web.node("web-beta", ["beta"]),
        slow.node("slow", ["alpha"]),
        pacs.node("dimse", ["alpha"]),
        {"name": "dead", "tenants": ["alpha"], "dicomweb_url": f"http://127.0.0.1:{free_port()}"},
    ]
    settings = make_settings(
        tmp_path / "data",
        pacs_nodes=json.dumps(nodes),
        pacs_query_timeout_s=0.5,
        pacs_timeout_s=10,
        dicom_port=0,
        dicom_peers="SCANNER:alpha",
    )
    with TestClient(create_app(settings, run_reaper=False)) as client:
        pacs.move_destinations["REGISTRAR"] = ("127.0.0.1", client.app.state.dicom_scp.port)
        yield client


def _uid(files: list[Path]) -> str:
    return str(pydicom.dcmread(files[0], stop_before_pixels=True).SeriesInstanceUID)


def _relabel(files: list[Path], **values: str) -> list[Path]:
    """Rewrite header values of ``files`` (a series written as MR becomes an XA series to the node's queries)."""
    for path in files:
        ds = pydicom.dcmread(path)
        for keyword, value in values.items():
            setattr(ds, keyword, value)
        ds.save_as(path)
    return files


def _create(api: TestClient, inputs: dict, pipeline: str = "pet-ct", tenant: str = "alpha"):
    return api.post("/v1/jobs", json={"pipeline": pipeline, "inputs": inputs}, headers=auth(tenant))


def _counts(api: TestClient) -> tuple[int, int]:
    with api.app.state.sessionmaker() as session:
        return session.scalar(select(func.count(Image.id))), session.scalar(select(func.count(JobInput.job_id)))


def _problem(response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    body = response.json()
    assert body["type"] == f"urn:registrar:problem:{code}", body
    return body


def _leftovers(api: TestClient) -> list[Path]:
    """Files in the store's images and staging folders."""
    root = api.app.state.store.root
    return [p for folder in ("images", "staging") for p in (root / folder).rglob("*") if p.is_file()]


def test_a_study_by_uid_fills_the_roles_and_the_worker_retrieves_them_like_an_upload(api, web, tmp_path) -> None:
    study, series = study_files(tmp_path)
    ct, pt = web.add(series["CT"]), web.add(series["PT"])
    created = _create(api, {"study": {"pacs": "web", "study_instance_uid": study}})
    assert created.status_code == 202, created.text
    job = created.json()
    assert job["inputs"] == {
        "fixed": {"pacs": "web", "series_instance_uid": ct, "study_instance_uid": study, "modality": "CT"},
        "moving": {"pacs": "web", "series_instance_uid": pt, "study_instance_uid": study, "modality": "PT"},
    }
    assert job["study_instance_uid"] == study
    assert _counts(api) == (0, 0)  # nothing retrieved yet: the worker does that

    progress = Progress()
    assert retrieve_inputs(worker_context(api), job["id"], progress) == 2
    assert "retrieving" in progress.stage_seconds
    assert retrieve_inputs(worker_context(api), job["id"], Progress()) == 0  # a redelivered job retrieves nothing again
    with api.app.state.sessionmaker() as session:
        links = {link.role: session.get(Image, link.image_id) for link in session.scalars(select(JobInput))}
    assert {role: image.series_instance_uid for role, image in links.items()} == {"fixed": ct, "moving": pt}
    # the same ingest as an upload: the same files uploaded give the same image digest, kind and size
    upload = api.post(
        "/v1/images",
        files=[("files", (f"{i}.dcm", f.read_bytes())) for i, f in enumerate(series["PT"])],
        headers=auth("alpha"),
    ).json()
    assert (links["moving"].sha256, links["moving"].kind, links["moving"].meta["size"]) == (
        upload["sha256"],
        upload["kind"],
        upload["size"],
    )
    assert links["moving"].tenant == "alpha" and api.app.state.store.image_dicom_files(links["moving"].id)
    assert not [p for p in _leftovers(api) if "staging" in p.parts]


def test_an_ambiguous_study_is_a_422_listing_every_candidate(api, web, tmp_path) -> None:
    study, series = study_files(tmp_path, modalities=("CT", "CT", "PT"))
    for files in series.values():
        web.add(files)
    body = _problem(_create(api, {"study": {"pacs": "web", "study_instance_uid": study}}), 422, "ambiguous-study")
    assert "2 CT series could be fixed" in body["detail"]
    candidates = sorted((e["role"], e["series_instance_uid"]) for e in body["errors"])
    assert candidates == sorted(
        [("fixed", _uid(series["CT"])), ("fixed", _uid(series["CT#1"])), ("moving", _uid(series["PT"]))]
    )
    for entry in body["errors"]:
        assert set(entry) >= {"field", "role", "series_instance_uid", "modality", "number", "description", "instances"}
        assert entry["instances"] == 4
    assert _counts(api) == (0, 0)


def test_dsa_views_come_in_acquisition_order(api, web, tmp_path) -> None:
    study, series = study_files(tmp_path, modalities=("MR", "MR", "MR"), slices=1)
    _relabel(series["MR#1"], Modality="XA", SeriesTime="101500")
    _relabel(series["MR#2"], Modality="XA", SeriesTime="093000")  # the second X-ray series was acquired first
    for files in series.values():
        web.add(files)
    created = _create(api, {"study": {"pacs": "web", "study_instance_uid": study}}, pipeline="dsa-mra")
    assert created.status_code == 202, created.text
    inputs = created.json()["inputs"]
    assert inputs["mra"]["series_instance_uid"] == _uid(series["MR"])
    assert [v["series_instance_uid"] for v in inputs["dsa"]] == [_uid(series["MR#2"]), _uid(series["MR#1"])]


def test_bad_references_are_problems_naming_the_field(api, web, tmp_path) -> None:
    study, series = study_files(tmp_path, modalities=("CT", "MR"))
    ct, xa = web.add(series["CT"]), web.add(_relabel(series["MR"], Modality="XA"))
    cases = [
        ({"pacs": "nowhere", "series_instance_uid": ct}, 422, "unknown-pacs-node", "inputs.fixed.pacs"),
        ({"pacs": "web-beta", "series_instance_uid": ct}, 422, "unknown-pacs-node", "inputs.fixed.pacs"),
        ({"pacs": "web", "series_instance_uid": "1.2.3.4"}, 422, "unknown-series", "inputs.fixed.series_instance_uid"),
        ({"pacs": "web", "series_instance_uid": xa}, 422, "wrong-image-kind", "inputs.fixed"),
        ({"pacs": "dead", "series_instance_uid": ct}, 502, "pacs-unreachable", None),
        ({"pacs": "slow", "series_instance_uid": ct}, 504, "pacs-timeout", None),
    ]
    for fixed, status, code, field in cases:
        body = _problem(
            _create(api, {"fixed": fixed, "moving": {"pacs": "web", "series_instance_uid": ct}}), status, code
        )
        if field is not None:
            assert [e["field"] for e in body["errors"]] == [field], body
    body = _problem(_create(api, {"study": {"pacs": "web", "study_instance_uid": "1.2.3"}}), 422, "unknown-study")
    assert [e["field"] for e in body["errors"]] == ["inputs.study.study_instance_uid"]
    foreign = _create(api, {"study": {"pacs": "web", "study_instance_uid": study}}, tenant="beta")
    assert _problem(foreign, 422, "unknown-pacs-node")["errors"][0]["field"] == "inputs.study.pacs"
    # malformed references are request validation errors naming the field as written
    body = _problem(_create(api, {"fixed": {"pacs": "web"}, "moving": "x"}), 422, "invalid-request")
    assert [e["field"] for e in body["errors"]] == ["inputs.fixed.series_instance_uid"]
    body = _problem(_create(api, {"study": {"pacs": "web", "study_instance_uid": "not a uid"}}), 422, "invalid-request")
    assert [e["field"] for e in body["errors"]] == ["inputs.study.study_instance_uid"]
    assert _counts(api) == (0, 0)


def test_a_dimse_only_node_is_queried_by_c_find_and_retrieved_by_c_move_into_the_scp(api, pacs, tmp_path) -> None:
    study, series = study_files(tmp_path)
    ct, pt = pacs.add(series["CT"]), pacs.add(series["PT"])
    created = _create(api, {"study": {"pacs": "dimse", "study_instance_uid": study}})
    assert created.status_code == 202, created.text
    job = created.json()
    assert (job["inputs"]["fixed"]["series_instance_uid"], job["inputs"]["moving"]["series_instance_uid"]) == (ct, pt)
    assert retrieve_inputs(worker_context(api), job["id"], Progress()) == 2
    with api.app.state.sessionmaker() as session:
        images = {i.series_instance_uid: i for i in session.scalars(select(Image))}
        assert session.scalar(select(func.count(ReceivedSeries.id))) == 0  # landed for the job, not received
    assert set(images) == {ct, pt} and images[ct].meta["size"][2] == 4
    assert not list((api.app.state.store.root / "staging" / "retrieve").rglob("*.dcm"))


def test_instances_a_node_sends_unasked_are_refused(api, pacs, tmp_path) -> None:
    _, series = study_files(tmp_path)
    assert dimse.store(api.app.state.dicom_scp.port, series["CT"][:1], calling=pacs.ae_title) == [0xC000]
    with api.app.state.sessionmaker() as session:
        assert session.scalar(select(func.count(ReceivedSeries.id))) == 0


@pytest.mark.parametrize("node", ["web", "dimse"])
def test_a_retrieval_over_the_upload_limit_fails_with_413_and_leaves_nothing(api, web, pacs, tmp_path, node) -> None:
    study, series = study_files(tmp_path)
    for files in series.values():
        (web if node == "web" else pacs).add(files)
    job = _create(api, {"study": {"pacs": node, "study_instance_uid": study}}).json()
    limit = sum(f.stat().st_size for f in series["CT"]) - 1
    api.app.state.dicom_scp.settings = api.app.state.settings.model_copy(update={"max_upload_bytes": limit})
    with pytest.raises(ProblemError) as caught:
        retrieve_inputs(worker_context(api, max_upload_bytes=limit), job["id"], Progress())
    assert (caught.value.status, caught.value.body["type"]) == (413, "urn:registrar:problem:too-large")
    assert _counts(api) == (0, 0)
    assert _leftovers(api) == []


def test_a_node_down_at_retrieval_fails_with_502_and_leaves_nothing(api, web, tmp_path) -> None:
    study, series = study_files(tmp_path)
    for files in series.values():
        web.add(files)
    job = _create(api, {"study": {"pacs": "web", "study_instance_uid": study}}).json()
    web.stop()
    with pytest.raises(ProblemError) as caught:
        retrieve_inputs(worker_context(api), job["id"], Progress())
    assert (caught.value.status, caught.value.body["type"]) == (502, "urn:registrar:problem:pacs-unreachable")
    assert _counts(api) == (0, 0) and _leftovers(api) == []


def test_a_dimse_only_node_needs_the_scp_to_retrieve_into(tmp_path, pacs) -> None:
    settings = make_settings(tmp_path / "data", pacs_nodes=json.dumps([pacs.node("dimse", ["alpha"])]))
    with TestClient(create_app(settings, run_reaper=False)) as client:
        created = _create(client, {"study": {"pacs": "dimse", "study_instance_uid": "1.2.3"}})
        body = _problem(created, 422, "pacs-retrieve-unavailable")
        assert body["errors"][0]["field"] == "inputs.study.pacs"
