"""The viewer's page and endpoints in-process (no worker): headers of the static files, problems for wrong jobs."""

from __future__ import annotations

import uuid

import numpy as np
import pytest
import SimpleITK as sitk
from sqlalchemy import delete

from service.api.routes.ui import UI_DIR
from service.store.models import Job, JobInput
from tests.service.conftest import add_image
from worker.imaging.carm import make_geometry, pose_from_positioner, projection_matrix
from worker.imaging.fusion import PLANES
from worker.imaging.slices import LAYERS


def test_the_page_carries_a_strict_policy_and_no_cookie(app_client):
    page = app_client.get("/ui/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert "img-src 'self' blob:" in csp and "frame-ancestors 'none'" in csp
    assert page.headers["x-content-type-options"] == "nosniff"
    assert "set-cookie" not in page.headers
    assert '<script type="module" src="app.js"></script>' in page.text
    assert app_client.get("/ui", follow_redirects=False).headers["location"] == "/ui/"


@pytest.mark.parametrize(
    "name", sorted(p.name for p in UI_DIR.iterdir() if p.suffix in (".js", ".css", ".html", ".svg"))
)
def test_every_shipped_file_is_served_with_its_type_and_loads_nothing_from_elsewhere(app_client, name):
    response = app_client.get(f"/ui/{name}")
    assert response.status_code == 200
    expected = {".js": "text/javascript", ".css": "text/css", ".html": "text/html", ".svg": "image/svg+xml"}
    assert response.headers["content-type"].startswith(expected[name[name.rindex(".") :]])
    assert response.headers["content-security-policy"].startswith("default-src 'self'")
    assert "http://" not in response.text.replace("http://www.w3.org/2000/svg", "") and "https://" not in response.text
    assert "document.cookie" not in response.text and "localStorage" not in response.text
    assert "innerHTML" not in response.text and "eval(" not in response.text


@pytest.mark.parametrize(
    "path", ["/ui/../service/main.py", "/ui/%2e%2e/main.py", "/ui/nothing.js", "/ui/ui.py", "/ui/sub/app.js"]
)
def test_nothing_else_is_served_under_ui(app_client, path):
    assert app_client.get(path).status_code == 404


def test_viewer_endpoints_answer_problems_for_unknown_jobs(app_client):
    for response in (
        app_client.get("/v1/jobs/nope/slices"),
        app_client.get("/v1/jobs/nope/slices/axial/0"),
        app_client.post("/v1/jobs/nope/navigate", json={"view": 0, "point_px": [1, 2]}),
    ):
        assert response.status_code == 404
        assert response.headers["content-type"].startswith("application/problem+json")
    assert app_client.get("/v1/jobs/nope/slices/oblique/0").status_code == 422
    bad = app_client.post(
        "/v1/jobs/nope/navigate",
        content='{"view": 0, "point_px": [1, NaN]}',
        headers={"Content-Type": "application/json"},
    )
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"].startswith("point_px")


def test_the_slice_parameters_offer_exactly_the_planes_and_layers_rendered(app_client):
    parameters = app_client.get("/openapi.json").json()["paths"]["/v1/jobs/{job_id}/slices/{plane}/{index}"]["get"]
    enums = {p["name"]: p["schema"].get("enum") for p in parameters["parameters"]}
    assert enums["plane"] == list(PLANES) and enums["layer"] == list(LAYERS)


# -- navigation in-process, on a synthetic succeeded job: a bright ball seen by one or three views -----------

BALL_MM = np.array([4.0, -6.0, 10.0])  # LPS


def _succeeded_dsa_job(client, n_views: int) -> str:
    """A dsa-mra job row as a worker leaves it: an MRA (a bright ball in noise) and ``n_views`` views' matrices."""
    store, job_id = client.app.state.store, str(uuid.uuid4())
    grid = sitk.Image([32, 32, 24], sitk.sitkFloat32)
    grid.SetSpacing([2.0, 2.0, 2.0])
    grid.SetOrigin([-31.0, -31.0, -23.0])
    z, y, x = np.indices((24, 32, 32))
    points = np.stack([x, y, z], axis=-1) * 2.0 + np.array(grid.GetOrigin())
    ball = np.exp(-np.sum((points - BALL_MM) ** 2, axis=-1) / (2 * 2.5**2))
    volume = sitk.GetImageFromArray((100 * ball + np.random.default_rng(0).normal(0, 2, ball.shape)).astype(np.float32))
    volume.CopyInformation(grid)
    mra = add_image(client, meta={"size": [32, 32, 24]})
    store.image_dir(mra).mkdir(parents=True)
    sitk.WriteImage(volume, str(store.image_path(mra)))
    views, links = [], {"mra": mra}
    for k, angle in enumerate((0.0, 80.0, 40.0)[:n_views]):
        geometry = make_geometry(source_detector_mm=1000.0, pixel_spacing_mm=(0.5, 0.5), shape=(200, 240))
        transform = pose_from_positioner(
            primary_deg=angle, secondary_deg=10.0 * k, source_patient_mm=700.0, isocenter_lps=np.zeros(3)
        )
        views.append(
            {
                "transform": transform.tolist(),
                "projection_matrix": projection_matrix(geometry=geometry, transform=transform).tolist(),
            }
        )
        links[f"dsa[{k}]"] = add_image(client, kind="projection", modality="XA", meta={"size": [240, 200]})
    with client.app.state.sessionmaker() as session:
        session.add(
            Job(
                id=job_id,
                tenant="alpha",
                pipeline="dsa-mra",
                status="succeeded",
                inputs={},
                params={},
                request_hash="0" * 64,
                max_attempts=1,
                result={"views": views, "report": {"parameters": {"mip_axis": 1}}},
            )
        )
        session.flush()
        session.add_all(JobInput(job_id=job_id, role=role, image_id=image_id) for role, image_id in links.items())
        session.commit()
    return job_id


def _pixel(projection, point):
    u, v, w = np.asarray(projection) @ np.r_[point, 1.0]
    return [u / w, v / w]


def test_navigation_finds_the_ball_from_one_view(app_client):
    job_id = _succeeded_dsa_job(app_client, 1)
    projection = app_client.get(f"/v1/jobs/{job_id}").json()["result"]["views"][0]["projection_matrix"]
    answer = app_client.post(f"/v1/jobs/{job_id}/navigate", json={"view": 0, "point_px": _pixel(projection, BALL_MM)})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["epipolar_lines"] == []
    assert np.linalg.norm(np.array(body["mra_point_mm"]) - BALL_MM) < 1.0  # half a voxel
    index = np.array(body["mra_point_index"])  # (i, j, k) of the 2 mm grid
    assert np.allclose(index * 2.0 + np.array([-31.0, -31.0, -23.0]), body["mra_point_mm"])
    assert np.allclose(body["mra_point_mip_px"], [index[0], index[2]])  # the MIP along y: rows z, columns x
    refused = app_client.post(f"/v1/jobs/{job_id}/navigate", json={"view": 0, "point_px": [1, 1], "match_px": [2, 2]})
    assert refused.status_code == 422 and refused.json()["errors"][0]["field"] == "match_view"


def test_navigation_between_three_views_lines_and_triangulation(app_client):
    job_id = _succeeded_dsa_job(app_client, 3)
    projections = [v["projection_matrix"] for v in app_client.get(f"/v1/jobs/{job_id}").json()["result"]["views"]]
    pixels = [_pixel(p, BALL_MM) for p in projections]
    body = app_client.post(f"/v1/jobs/{job_id}/navigate", json={"view": 1, "point_px": pixels[1]}).json()
    assert [line["view"] for line in body["epipolar_lines"]] == [0, 2]
    for line in body["epipolar_lines"]:
        u, v = pixels[line["view"]]
        assert abs(line["a"] * u + line["b"] * v + line["c"]) < 1e-6
    assert {p["view"] for p in body["mra_point_px"]} == {0, 1, 2}
    no_view = app_client.post(
        f"/v1/jobs/{job_id}/navigate", json={"view": 1, "point_px": pixels[1], "match_px": pixels[2]}
    )
    assert no_view.status_code == 422  # three views: match_view is needed
    matched = app_client.post(
        f"/v1/jobs/{job_id}/navigate", json={"view": 1, "point_px": pixels[1], "match_view": 2, "match_px": pixels[2]}
    ).json()
    assert np.allclose(matched["triangulated_mm"], BALL_MM, atol=1e-6) and max(matched["residual_px"]) < 1e-6
    with app_client.app.state.sessionmaker() as session:  # a deleted MRA: 410, not an answer from the cache
        session.execute(delete(JobInput).where(JobInput.job_id == job_id, JobInput.role == "mra"))
        session.commit()
    gone = app_client.post(f"/v1/jobs/{job_id}/navigate", json={"view": 0, "point_px": pixels[0]})
    assert gone.status_code == 410 and gone.json()["type"].endswith("input-deleted")
