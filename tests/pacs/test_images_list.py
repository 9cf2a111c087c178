"""``GET /v1/images``: newest first, cursor-paginated, filtered by study, series and modality, per tenant."""

from __future__ import annotations

from pathlib import Path

from tests.pacs.conftest import auth
from tests.pacs.series import study_files


def _upload(api, files: list[Path], tenant: str = "alpha") -> dict:
    parts = [("files", (p.name, p.read_bytes(), "application/dicom")) for p in files]
    response = api.post("/v1/images", files=parts, headers=auth(tenant))
    assert response.status_code == 201, response.text
    return response.json()


def test_list_filters_paginates_and_keeps_tenants_apart(api, tmp_path: Path) -> None:
    study_a, a = study_files(tmp_path / "a")
    study_b, b = study_files(tmp_path / "b", modalities=("CT",))
    ids = [_upload(api, a["CT"])["id"], _upload(api, a["PT"])["id"], _upload(api, b["CT"])["id"]]
    other = _upload(api, b["CT"], tenant="beta")

    page = api.get("/v1/images", headers=auth("alpha")).json()
    assert [i["id"] for i in page["data"]] == ids[::-1]  # newest first, beta's image not listed
    assert page["next_cursor"] is None
    record = page["data"][-1]
    assert record["study_instance_uid"] == study_a and record["series_instance_uid"]

    first = api.get("/v1/images", params={"limit": 2}, headers=auth("alpha")).json()
    second = api.get("/v1/images", params={"limit": 2, "cursor": first["next_cursor"]}, headers=auth("alpha")).json()
    assert [i["id"] for i in first["data"] + second["data"]] == ids[::-1]
    assert second["next_cursor"] is None

    by_study = api.get("/v1/images", params={"study_instance_uid": study_a}, headers=auth("alpha")).json()
    assert sorted(i["id"] for i in by_study["data"]) == sorted(ids[:2])
    by_modality = api.get("/v1/images", params={"modality": "CT"}, headers=auth("alpha")).json()
    assert sorted(i["id"] for i in by_modality["data"]) == sorted([ids[0], ids[2]])
    series = by_study["data"][0]["series_instance_uid"]
    by_series = api.get("/v1/images", params={"series_instance_uid": series}, headers=auth("alpha")).json()
    assert [i["series_instance_uid"] for i in by_series["data"]] == [series]
    assert (
        api.get("/v1/images", params={"study_instance_uid": study_b}, headers=auth("beta")).json()["data"][0]["id"]
        == other["id"]
    )


def test_list_refuses_a_foreign_cursor_and_needs_a_key(api) -> None:
    response = api.get("/v1/images", params={"cursor": "not-a-cursor"}, headers=auth("alpha"))
    assert response.status_code == 422
    assert response.headers["content-type"].startswith("application/problem+json")
    assert response.json()["errors"][0]["field"] == "cursor"
    assert api.get("/v1/images").status_code == 401
