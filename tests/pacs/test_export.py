"""Export of a succeeded job's DICOM outputs to PACS nodes: recorded per node, retried, re-requested."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from fastapi.testclient import TestClient
from sqlalchemy import update

from service.main import create_app
from service.store.models import ArtifactRow, Job, JobInput
from tests.integration.stack import free_port
from tests.pacs import stow
from tests.pacs.conftest import auth, make_settings, worker_context
from tests.pacs.fake_pacs import FakePacs
from tests.pacs.series import study_files
from worker.imaging import dicom_out
from worker.pacs import dicom_outputs, export_job


@pytest.fixture
def api(tmp_path: Path, pacs: FakePacs):
    nodes = [
        pacs.node("archive", ["alpha"]),
        pacs.node("beta-archive", ["beta"]),
        {"name": "dead", "tenants": ["alpha"], "ae_title": "DEAD", "host": "127.0.0.1", "port": free_port()},
    ]
    settings = make_settings(tmp_path / "data", pacs_nodes=json.dumps(nodes), callback_max_attempts=2, pacs_timeout_s=5)
    with TestClient(create_app(settings, run_reaper=False)) as client:
        yield client


def _inputs(api: TestClient, tmp_path: Path) -> tuple[str, dict[str, str]]:
    study, series = study_files(tmp_path, slices=5)
    content, content_type = stow.body(series["CT"] + series["PT"])
    assert (
        api.post(
            "/v1/dicomweb/studies", content=content, headers={**auth("alpha"), "Content-Type": content_type}
        ).status_code
        == 200
    )
    images = api.get("/v1/images", params={"study_instance_uid": study}, headers=auth("alpha")).json()["data"]
    return study, {i["modality"]: i["id"] for i in images}


def _succeed(api: TestClient, job_id: str, ids: dict[str, str], tmp_path: Path) -> None:
    """What the worker does for a pet-ct job on DICOM inputs: its DICOM outputs stored, the job succeeded."""
    store = api.app.state.store
    ct_files, pt_files = store.image_dicom_files(ids["CT"]), store.image_dicom_files(ids["PT"])
    ct = sitk.ReadImage(str(store.image_path(ids["CT"])), sitk.sitkFloat32)
    out = tmp_path / "out"
    out.mkdir()
    files = [
        dicom_out.write_spatial_registration(
            fixed_files=ct_files,
            moving_files=pt_files,
            matrix=np.eye(4),
            transform_type="rigid",
            path=out / "registration.dcm",
        ),
        dicom_out.write_pet_series_zip(
            pet_on_ct=ct, fixed_files=ct_files, moving_files=pt_files, path=out / "pet_on_ct_dicom.zip"
        ),
        dicom_out.write_secondary_capture(
            rgb=np.zeros((8, 8, 3), np.uint8),
            fixed_files=ct_files,
            path=out / "fusion_montage_sc.dcm",
            description="fusion",
        ),
    ]
    stored = store.put_job_artifacts(job_id, 1, [(f.name, f, "application/dicom") for f in files])
    with api.app.state.sessionmaker() as session:
        session.add_all(
            ArtifactRow(job_id=job_id, name=f.name, media_type=f.media_type, size_bytes=f.size_bytes, sha256=f.sha256)
            for f in stored
        )
        session.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(status="succeeded", result={"artifacts": [f.name for f in stored]}, artifact_attempt=1)
        )
        session.commit()


def _job(api: TestClient, job_id: str) -> dict:
    return api.get(f"/v1/jobs/{job_id}", headers=auth("alpha")).json()


def test_outputs_reach_the_node_in_the_inputs_study_and_failures_are_retried(api, pacs, tmp_path: Path) -> None:
    study, ids = _inputs(api, tmp_path)
    body = {"pipeline": "pet-ct", "inputs": {"fixed": ids["CT"], "moving": ids["PT"]}, "export": ["archive", "dead"]}
    created = api.post("/v1/jobs", json=body, headers=auth("alpha"))
    assert created.status_code == 202, created.text
    job_id = created.json()["id"]
    assert {e["node"]: e["status"] for e in created.json()["exports"]} == {"archive": "pending", "dead": "pending"}
    _succeed(api, job_id, ids, tmp_path)
    ctx = worker_context(api)

    assert export_job(ctx, job_id) == ["dead"]  # the dead node is retried
    exports = {e["node"]: e for e in _job(api, job_id)["exports"]}
    assert exports["archive"]["status"] == "sent" and exports["archive"]["attempts"] == 1
    assert sorted(exports["archive"]["sop_instance_uids"]) == sorted(pacs.received)
    assert len(pacs.received) == 1 + 5 + 1  # REG, the PT series on the CT grid (5 slices), the Secondary Capture
    assert {ds.StudyInstanceUID for ds in pacs.received.values()} == {study}
    assert {ds.Modality for ds in pacs.received.values()} == {"REG", "PT", "OT"}
    assert exports["dead"]["status"] == "retrying" and "refused or unreachable" in exports["dead"]["error"]

    assert export_job(ctx, job_id, ["dead"]) == []  # the second attempt is the last (callback_max_attempts=2)
    assert {e["node"]: e["status"] for e in _job(api, job_id)["exports"]} == {"archive": "sent", "dead": "failed"}

    again = api.post(f"/v1/jobs/{job_id}/export", json={}, headers=auth("alpha"))
    assert again.status_code == 202
    assert {e["node"]: (e["status"], e["attempts"]) for e in again.json()["exports"]} == {
        "archive": ("sent", 1),
        "dead": ("pending", 2),
    }


def test_export_nodes_are_checked_per_tenant(api, tmp_path: Path) -> None:
    _, ids = _inputs(api, tmp_path)
    body = {"pipeline": "pet-ct", "inputs": {"fixed": ids["CT"], "moving": ids["PT"]}}
    for nodes in (["nowhere"], ["beta-archive"]):  # unknown, and another tenant's: the same answer
        response = api.post("/v1/jobs", json={**body, "export": nodes}, headers=auth("alpha"))
        assert response.status_code == 422
        assert response.json()["errors"][0]["field"] == "export[0]"
    job_id = api.post("/v1/jobs", json=body, headers=auth("alpha")).json()["id"]
    assert api.post(f"/v1/jobs/{job_id}/export", json={}, headers=auth("alpha")).status_code == 409  # not succeeded
    assert api.post(f"/v1/jobs/{job_id}/export", json={}, headers=auth("beta")).status_code == 404


def test_dsa_mra_overlays_become_secondary_captures_in_the_mra_study(api, tmp_path: Path) -> None:
    from PIL import Image as PilImage

    from tests.imaging.test_dicom_conformance import LATERALITY_QUIRK, dciodvfy_errors

    study, series = study_files(tmp_path, modalities=("MR",))
    content, content_type = stow.body(series["MR"])
    assert (
        api.post(
            "/v1/dicomweb/studies", content=content, headers={**auth("alpha"), "Content-Type": content_type}
        ).status_code
        == 200
    )
    mra = api.get("/v1/images", headers=auth("alpha")).json()["data"][0]["id"]
    with api.app.state.sessionmaker() as session:
        session.add(
            Job(
                id="dsa-job",
                tenant="alpha",
                pipeline="dsa-mra",
                status="succeeded",
                inputs={"mra": mra, "dsa": ["x"]},
                params={},
                request_hash="h",
                max_attempts=1,
                result={"artifacts": ["virtual_dsa_overlay_0.png", "vessel_contour_0.png", "annealing.png"]},
                artifact_attempt=1,
            )
        )
        session.flush()
        session.add(JobInput(job_id="dsa-job", role="mra", image_id=mra))  # as every job links its inputs
        session.commit()
    pngs = []
    for name in ("virtual_dsa_overlay_0.png", "vessel_contour_0.png", "annealing.png"):
        PilImage.fromarray(np.full((12, 20, 3), 80, np.uint8)).save(tmp_path / name)
        pngs.append((name, tmp_path / name, "image/png"))
    api.app.state.store.put_job_artifacts("dsa-job", 1, pngs)
    with api.app.state.sessionmaker() as session:
        job = session.get(Job, "dsa-job")
        out = tmp_path / "sc"
        out.mkdir()
        files = dicom_outputs(worker_context(api), job, out)
    assert sorted(f.name for f in files) == ["vessel_contour_0.dcm", "virtual_dsa_overlay_0.dcm"]  # overlays only
    written = [pydicom.dcmread(path) for path in files]
    assert len({ds.SeriesInstanceUID for ds in written}) == 1  # one series of the job's overlays
    assert sorted(ds.InstanceNumber for ds in written) == [1, 2]
    assert sorted(ds.ImageComments for ds in written) == ["vessel_contour_0", "virtual_dsa_overlay_0"]
    with api.app.state.sessionmaker() as session:  # a second export (a retry) sends the same instances again
        again = tmp_path / "again"
        again.mkdir()
        repeated = [
            pydicom.dcmread(path) for path in dicom_outputs(worker_context(api), session.get(Job, "dsa-job"), again)
        ]
    assert [(ds.SeriesInstanceUID, ds.SOPInstanceUID) for ds in repeated] == [
        (ds.SeriesInstanceUID, ds.SOPInstanceUID) for ds in written
    ]
    for path, ds in zip(files, written, strict=True):
        assert ds.StudyInstanceUID == study and ds.PhotometricInterpretation == "RGB"
        assert ds.SeriesInstanceUID not in {pydicom.dcmread(f).SeriesInstanceUID for f in series["MR"][:1]}
        if shutil.which("dciodvfy"):
            assert dciodvfy_errors(path) <= dciodvfy_errors(series["MR"][0]) | {LATERALITY_QUIRK}
