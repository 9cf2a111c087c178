"""Routing rules: a stable received study makes exactly one job per matching rule, roles by modality."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest
from fastapi.testclient import TestClient

from service.dicom.roles import AmbiguousStudy, assign_roles
from service.dicom.routing import image_candidate, stored_header
from service.main import create_app
from service.store.models import Image
from tests.pacs import dimse, stow
from tests.pacs.conftest import auth, make_settings
from tests.pacs.series import study_files
from tests.phantoms.dicom import write_xa

ROUTES = [
    {
        "name": "petct-scanner",
        "tenant": "alpha",
        "match": {"modalities": ["CT", "PT"], "calling_ae": "SCANNER"},
        "pipeline": "pet-ct",
        "params": {"method": "mi-slice"},
    },
    {
        "name": "petct-research",
        "tenant": "alpha",
        "match": {"modalities": ["CT", "PT"], "study_description_regex": "^RESEARCH"},
        "pipeline": "pet-ct",
    },
    {"name": "beta-petct", "tenant": "beta", "match": {"modalities": ["CT", "PT"]}, "pipeline": "pet-ct"},
    {"name": "dsa-mra", "tenant": "alpha", "match": {"modalities": ["MR", "XA"]}, "pipeline": "dsa-mra"},
]


@pytest.fixture
def api(tmp_path: Path):
    settings = make_settings(
        tmp_path / "data",
        dicom_port=0,
        dicom_peers="SCANNER:alpha,OTHER:alpha",
        dicom_stable_s=0.3,
        routes=json.dumps(ROUTES),
    )
    with TestClient(create_app(settings, run_reaper=False)) as client:
        yield client


def _jobs(api: TestClient, tenant: str = "alpha", want: int = 1, timeout_s: float = 30.0) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    while True:
        jobs = api.get("/v1/jobs", headers=auth(tenant)).json()["data"]
        if len(jobs) >= want or time.monotonic() > deadline:
            return jobs
        time.sleep(0.1)


def _ids(api: TestClient, study: str) -> dict[str, str]:
    images = api.get("/v1/images", params={"study_instance_uid": study}, headers=auth("alpha")).json()["data"]
    return {i["modality"]: i["id"] for i in images}


def test_a_study_from_the_scanner_routes_once(api: TestClient, tmp_path: Path) -> None:
    study, series = study_files(tmp_path)
    port = api.app.state.dicom_scp.port
    assert dimse.store(port, series["CT"] + series["PT"], calling="SCANNER") == [0] * 8
    jobs = _jobs(api)
    assert len(jobs) == 1
    job = jobs[0]
    assert job["route"] == "petct-scanner" and job["study_instance_uid"] == study
    assert job["inputs"] == {"fixed": _ids(api, study)["CT"], "moving": _ids(api, study)["PT"]}
    assert job["params"] == {"method": "mi-slice"}
    # the same study sent again: still one job for the rule
    assert dimse.store(port, series["PT"], calling="SCANNER") == [0] * 4
    time.sleep(1.5)
    assert len(_jobs(api, want=2, timeout_s=2)) == 1


def test_rules_match_calling_ae_and_description(api: TestClient, tmp_path: Path) -> None:
    study, series = study_files(tmp_path / "other")
    port = api.app.state.dicom_scp.port
    assert dimse.store(port, series["CT"] + series["PT"], calling="OTHER") == [0] * 8
    time.sleep(1.5)
    assert _jobs(api, want=1, timeout_s=2) == []  # not from SCANNER and not a research study
    research, files = study_files(tmp_path / "research")
    for path in files["CT"] + files["PT"]:
        ds = pydicom.dcmread(path)
        ds.StudyDescription = "RESEARCH PET/CT"
        ds.save_as(path, enforce_file_format=True)
    content, content_type = stow.body(files["CT"] + files["PT"])
    assert (
        api.post(
            "/v1/dicomweb/studies", content=content, headers={**auth("alpha"), "Content-Type": content_type}
        ).status_code
        == 200
    )
    jobs = _jobs(api)
    assert [(j["route"], j["study_instance_uid"]) for j in jobs] == [("petct-research", research)]
    assert _jobs(api, tenant="beta", want=0) == []


def test_an_ambiguous_study_routes_nowhere_and_roles_list_candidates(api: TestClient, tmp_path: Path) -> None:
    study, series = study_files(tmp_path, modalities=("CT", "CT", "PT"))
    assert (
        dimse.store(api.app.state.dicom_scp.port, [f for files in series.values() for f in files], calling="SCANNER")
        == [0] * 12
    )
    deadline = time.monotonic() + 30
    while len(api.get("/v1/images", headers=auth("alpha")).json()["data"]) < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0)
    assert _jobs(api, want=1, timeout_s=1) == []
    with api.app.state.sessionmaker() as session:
        images = session.query(Image).filter(Image.study_instance_uid == study).all()
    with pytest.raises(AmbiguousStudy) as caught:
        assign_roles("pet-ct", [image_candidate(i, stored_header(api.app.state.store, i)) for i in images])
    assert "2 CT series could be fixed" in caught.value.detail
    assert sorted(c["role"] for c in caught.value.candidates) == ["fixed", "fixed", "moving"]


def test_dsa_views_route_in_acquisition_order_whatever_order_they_arrive(api: TestClient, tmp_path: Path) -> None:
    """A dsa-mra rule's per-view params follow the views' SeriesDate/SeriesTime order, as for a study input
    from a PACS: the sender here stores the three views last first (and numbers them against their times)."""
    study, series = study_files(tmp_path, modalities=("MR",))
    views = [
        write_xa(
            np.full((16, 16), 100 * (index + 1), np.uint16),
            path=tmp_path / f"xa{index}.dcm",
            study_uid=study,
            series_number=3 - index,
            series_date="20260101",
            series_time=f"10{index:02d}00",
        )
        for index in range(3)
    ]
    port = api.app.state.dicom_scp.port
    assert dimse.store(port, series["MR"] + views[::-1], calling="SCANNER") == [0] * 7
    jobs = _jobs(api)
    assert [j["route"] for j in jobs] == ["dsa-mra"]
    images = api.get("/v1/images", params={"study_instance_uid": study}, headers=auth("alpha")).json()["data"]
    by_series = {i["series_instance_uid"]: i["id"] for i in images}
    acquired = [by_series[pydicom.dcmread(path).SeriesInstanceUID] for path in views]
    assert jobs[0]["inputs"] == {"mra": _ids(api, study)["MR"], "dsa": acquired}
