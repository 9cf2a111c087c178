"""STOW-RS ``POST /v1/dicomweb/studies``: PS3.18 answers, series validated as uploads, failures leave nothing."""

from __future__ import annotations

from pathlib import Path

import pydicom
from fastapi.testclient import TestClient
from pydicom.uid import generate_uid

from tests.pacs import stow
from tests.pacs.conftest import auth
from tests.pacs.series import study_files

REFERENCED, FAILED, SOP_INSTANCE, REASON, COMMENT = "00081199", "00081198", "00081155", "00081197", "00000902"


def _post(api: TestClient, files: list[Path], tenant: str = "alpha", path: str = "/v1/dicomweb/studies"):
    content, content_type = stow.body(files)
    return api.post(path, content=content, headers={**auth(tenant), "Content-Type": content_type})


def _uids(sequence: dict) -> set[str]:
    return {item[SOP_INSTANCE]["Value"][0] for item in sequence["Value"] if "Value" in item[SOP_INSTANCE]}


def _staged(api: TestClient) -> list[Path]:
    return [p for p in (api.app.state.store.root / "staging").rglob("*") if p.is_file()]


def test_a_study_becomes_one_image_record_per_series(api: TestClient, tmp_path: Path) -> None:
    study, series = study_files(tmp_path)
    files = series["CT"] + series["PT"]
    response = _post(api, files)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("application/dicom+json")
    body = response.json()
    assert _uids(body[REFERENCED]) == {pydicom.dcmread(f).SOPInstanceUID for f in files}
    assert FAILED not in body
    images = api.get("/v1/images", params={"study_instance_uid": study}, headers=auth("alpha")).json()["data"]
    assert sorted(i["modality"] for i in images) == ["CT", "PT"]
    assert all(i["size"] == [16, 16, 4] for i in images)
    assert api.get("/v1/images", headers=auth("beta")).json()["data"] == []
    assert _staged(api) == []


def test_a_failing_instance_is_listed_with_a_reason_and_leaves_nothing(api: TestClient, tmp_path: Path) -> None:
    _, series = study_files(tmp_path, modalities=("CT",))
    bad = tmp_path / "truncated.dcm"
    ds = pydicom.dcmread(series["CT"][0])
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.PixelData = ds.PixelData[:100]
    ds.save_as(bad, enforce_file_format=True)
    garbage = tmp_path / "garbage.dcm"
    garbage.write_bytes(b"not dicom at all" * 10)
    response = _post(api, [bad, garbage, *series["CT"]])
    assert response.status_code == 202, response.text
    body = response.json()
    assert _uids(body[REFERENCED]) == {pydicom.dcmread(f).SOPInstanceUID for f in series["CT"]}
    failed = body[FAILED]["Value"]
    assert len(failed) == 2 and all(item[REASON]["Value"][0] == 0xC000 for item in failed)
    assert all(item[COMMENT]["Value"][0] for item in failed)
    assert len(api.get("/v1/images", headers=auth("alpha")).json()["data"]) == 1
    assert _staged(api) == []


def test_a_series_failing_validation_stores_nothing(api: TestClient, tmp_path: Path) -> None:
    _, series = study_files(tmp_path, modalities=("CT",))
    files = series["CT"]
    duplicate = pydicom.dcmread(files[1])
    duplicate.ImagePositionPatient = pydicom.dcmread(files[0]).ImagePositionPatient
    duplicate.save_as(files[1], enforce_file_format=True)
    response = _post(api, files)
    assert response.status_code == 409
    assert len(response.json()[FAILED]["Value"]) == len(files)
    assert REFERENCED not in response.json()
    assert api.get("/v1/images", headers=auth("alpha")).json()["data"] == []
    assert _staged(api) == []


def test_stow_into_one_study_refuses_the_others(api: TestClient, tmp_path: Path) -> None:
    study, series = study_files(tmp_path / "a", modalities=("CT",))
    _, other = study_files(tmp_path / "b", modalities=("MR",))
    response = _post(api, series["CT"] + other["MR"], path=f"/v1/dicomweb/studies/{study}")
    assert response.status_code == 202
    failed = response.json()[FAILED]["Value"]
    assert {item[REASON]["Value"][0] for item in failed} == {0xA900}
    assert _uids(response.json()[FAILED]) == {pydicom.dcmread(f).SOPInstanceUID for f in other["MR"]}


def test_wrong_media_type_and_missing_key_are_problems(api: TestClient, tmp_path: Path) -> None:
    _, series = study_files(tmp_path, modalities=("CT",))
    content, content_type = stow.body(series["CT"])
    response = api.post(
        "/v1/dicomweb/studies",
        content=content,
        headers={**auth("alpha"), "Content-Type": content_type.replace("application/dicom", "application/dicom+xml")},
    )
    assert response.status_code == 415
    assert response.headers["content-type"].startswith("application/problem+json")
    assert api.post("/v1/dicomweb/studies", content=content, headers={"Content-Type": content_type}).status_code == 401
    broken = api.post(
        "/v1/dicomweb/studies",
        content=content[: len(content) // 2],
        headers={**auth("alpha"), "Content-Type": content_type},
    )
    assert broken.status_code == 400  # cut before its closing boundary
    assert api.get("/v1/images", headers=auth("alpha")).json()["data"] == []
    assert _staged(api) == []
