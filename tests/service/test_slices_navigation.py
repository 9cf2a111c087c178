"""The viewer's API against phantom truth: slices of a real pet-ct job, navigation of a real two-view dsa-mra job.

Runs the real stack (API and worker processes, embedded broker) with real jobs on the phantoms of
tests/phantoms (shared with the browser tests, see tests/integration/viewer_jobs.py).
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image

from tests.integration.stack import wait_final
from tests.integration.viewer_jobs import stop_shared, viewer_jobs
from worker.imaging import fusion

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def jobs(tmp_path_factory):
    yield viewer_jobs(tmp_path_factory)
    stop_shared()


@pytest.fixture
def client(jobs):
    with jobs.stack.client("alpha") as c:
        yield c


def _png(response) -> np.ndarray:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    return np.asarray(Image.open(io.BytesIO(response.content)))


def _nifti(image: sitk.Image) -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "image.nii.gz"
        sitk.WriteImage(image, str(path))
        return path.read_bytes()


def _problem(response, status: int) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    return response.json()


# -- slices -----------------------------------------------------------------------------------------


def test_slice_list_counts_the_ct_grid(jobs, client):
    assert jobs.pet_job["status"] == "succeeded", jobs.pet_job
    info = client.get(f"/v1/jobs/{jobs.pet_job['id']}/slices").json()
    size = jobs.pet_case.ct.GetSize()  # (x, y, z), identity direction
    assert {p: info["planes"][p]["count"] for p in ("axial", "coronal", "sagittal")} == {
        "axial": size[2],
        "coronal": size[1],
        "sagittal": size[0],
    }
    assert info["layers"] == ["fused", "fixed", "moving", "checkerboard"]
    centre = jobs.pet_job["result"]["report"]["fusion"]["slices"]
    assert all(info["planes"][p]["centre"] == centre[p] for p in centre)


def test_centre_slices_equal_the_jobs_own_fusion_pngs(jobs, client):
    job = jobs.pet_job
    for plane, index in job["result"]["report"]["fusion"]["slices"].items():
        browsed = _png(client.get(f"/v1/jobs/{job['id']}/slices/{plane}/{index}"))
        stored = _png(client.get(f"/v1/jobs/{job['id']}/artifacts/fusion_{plane}.png"))
        assert browsed.shape == stored.shape and np.array_equal(browsed, stored), plane
    board = _png(
        client.get(
            f"/v1/jobs/{job['id']}/slices/axial/{job['result']['report']['fusion']['slices']['axial']}",
            params={"layer": "checkerboard"},
        )
    )
    assert np.array_equal(board, _png(client.get(f"/v1/jobs/{job['id']}/artifacts/checkerboard_axial.png")))


def test_fixed_layer_is_the_ct_in_radiological_orientation_with_square_pixels(jobs, client):
    """Axial: rows anterior→posterior, columns patient right→left (LPS x increasing); coronal and
    sagittal: superior at the top, resampled from 0.78 mm slices to 0.52 mm square pixels."""
    job, ct = jobs.pet_job, jobs.pet_case.ct
    assert np.allclose(np.array(ct.GetDirection()).reshape(3, 3), np.eye(3))
    window = tuple(job["result"]["report"]["fusion"]["ct_window"])
    volume = sitk.GetArrayFromImage(ct)  # (z, y, x)
    for k in (5, 30, 50):
        axial = _png(client.get(f"/v1/jobs/{job['id']}/slices/axial/{k}", params={"layer": "fixed"}))
        assert np.array_equal(axial, fusion.to_uint8(volume[k], window=window)), k
    sx, sy, sz = ct.GetSpacing()
    coronal = _png(client.get(f"/v1/jobs/{job['id']}/slices/coronal/40", params={"layer": "fixed"}))
    sagittal = _png(client.get(f"/v1/jobs/{job['id']}/slices/sagittal/40", params={"layer": "fixed"}))
    rows = round(volume.shape[0] * sz / min(sx, sz))
    assert coronal.shape == (rows, volume.shape[2]) and sagittal.shape == (rows, volume.shape[1])
    # superior (last z index) at the top: the top row follows the last axial slice, the bottom row the first
    top, bottom = coronal[0].astype(float), coronal[-1].astype(float)
    last, first = fusion.to_uint8(volume[-1, 40], window=window), fusion.to_uint8(volume[0, 40], window=window)
    assert np.abs(top - last).mean() < np.abs(top - first).mean() or np.array_equal(last, first)
    assert np.abs(bottom - first).mean() <= np.abs(bottom - last).mean() or np.array_equal(last, first)


def test_registered_pet_layer_lies_on_the_ct_object(jobs, client):
    """The resampled PET's active voxels fall inside the CT phantom (the registration worked and the
    moving layer is on the CT grid)."""
    job = jobs.pet_job
    index = job["result"]["report"]["fusion"]["slices"]["axial"]
    ct = _png(client.get(f"/v1/jobs/{job['id']}/slices/axial/{index}", params={"layer": "fixed"}))
    pet = _png(client.get(f"/v1/jobs/{job['id']}/slices/axial/{index}", params={"layer": "moving"}))
    inside_ct = ct > 40  # above air
    active = pet > 60
    assert active.sum() > 100
    assert (active & inside_ct).sum() / active.sum() > 0.95


def test_slice_index_and_opacity_change_the_image(jobs, client):
    job = jobs.pet_job
    base = f"/v1/jobs/{job['id']}/slices/axial"
    a, b = _png(client.get(f"{base}/30")), _png(client.get(f"{base}/34"))
    assert a.shape == b.shape and not np.array_equal(a, b)
    only_ct = _png(client.get(f"{base}/30", params={"alpha_pet": 0}))
    assert np.array_equal(only_ct[..., 0], only_ct[..., 1])  # no PET: grey
    only_pet = _png(client.get(f"{base}/30", params={"alpha_pet": 1}))
    assert only_pet[..., 1].max() == 0 and only_pet[..., 0].max() > 0  # no CT: red only


def test_slice_errors_are_problems(jobs, client):
    pet, dsa = jobs.pet_job["id"], jobs.dsa_job["id"]
    count = jobs.pet_case.ct.GetSize()[2]
    assert _problem(client.get(f"/v1/jobs/{pet}/slices/axial/{count}"), 422)["errors"][0]["field"] == "index"
    _problem(client.get(f"/v1/jobs/{pet}/slices/axial/-1"), 422)
    _problem(client.get(f"/v1/jobs/{pet}/slices/oblique/3"), 422)
    _problem(client.get(f"/v1/jobs/{pet}/slices/axial/3", params={"layer": "x"}), 422)
    _problem(client.get(f"/v1/jobs/{pet}/slices/axial/3", params={"alpha_pet": 2}), 422)
    assert _problem(client.get(f"/v1/jobs/{dsa}/slices/axial/3"), 409)["type"].endswith("wrong-pipeline")
    assert _problem(client.get(f"/v1/jobs/{jobs.failed_job['id']}/slices/axial/3"), 409)["type"].endswith(
        "wrong-pipeline"
    )
    _problem(client.get("/v1/jobs/no-such-job/slices/axial/3"), 404)


def test_foreign_tenants_get_404(jobs):
    with jobs.stack.client("beta") as beta:
        _problem(beta.get(f"/v1/jobs/{jobs.pet_job['id']}/slices"), 404)
        _problem(beta.get(f"/v1/jobs/{jobs.pet_job['id']}/slices/axial/3"), 404)
        _problem(beta.post(f"/v1/jobs/{jobs.dsa_job['id']}/navigate", json={"view": 0, "point_px": [10, 10]}), 404)
    with jobs.stack.client("alpha") as alpha:
        alpha.headers.pop("Authorization")
        _problem(alpha.get(f"/v1/jobs/{jobs.pet_job['id']}/slices/axial/3"), 401)


# -- navigation -----------------------------------------------------------------------------------


def _navigate(client, job_id, body, status=200):
    response = client.post(f"/v1/jobs/{job_id}/navigate", json=body)
    assert response.status_code == status, response.text
    return response.json()


def test_epipolar_line_of_each_marker_passes_near_its_true_pixel(jobs, client):
    job, case = jobs.dsa_job, jobs.dsa_case
    assert job["status"] == "succeeded", job
    for source, target in ((0, 1), (1, 0)):
        for m, pixel in enumerate(case.views[source].markers_px):
            answer = _navigate(client, job["id"], {"view": source, "point_px": pixel.tolist()})
            (line,) = answer["epipolar_lines"]
            assert line["view"] == target and np.isclose(line["a"] ** 2 + line["b"] ** 2, 1.0)
            u, v = case.views[target].markers_px[m]
            assert abs(line["a"] * u + line["b"] * v + line["c"]) < 3.0, (source, m)


def test_triangulating_the_true_match_finds_the_marker(jobs, client):
    """Within the registration's own error: each view's back-projected ray misses the marker by its
    re-projection distance, so two rays crossing near a right angle meet within the sum of the two misses
    of it (plus 0.5 mm for the marker pixels' rounding), and re-project within the larger miss."""
    job, case = jobs.dsa_job, jobs.dsa_case
    distances = np.array(job["result"]["report"]["markers"]["distances_mm"])  # (views, markers)
    for m, marker in enumerate(case.markers_mm):
        answer = _navigate(
            client,
            job["id"],
            {
                "view": 0,
                "point_px": case.views[0].markers_px[m].tolist(),
                "match_view": 1,
                "match_px": case.views[1].markers_px[m].tolist(),
            },
        )
        error = np.linalg.norm(np.array(answer["triangulated_mm"]) - marker)
        assert error < distances[:, m].sum() + 0.5, (m, error, distances[:, m])
        # residuals in pixels: at most the larger re-projection miss, in pixels at the object, plus 1 px
        miss_px = max(distances[v, m] / job["result"]["views"][v]["object_pixel_mm"] for v in (0, 1))
        assert len(answer["residual_px"]) == 2 and max(answer["residual_px"]) < miss_px + 1.0, (m, miss_px)


def test_mra_point_is_the_brightest_vessel_on_the_ray(jobs, client):
    """A pixel on the root vessel's registered projection: the MRA point lies in a vessel of the tree,
    on the clicked ray (it projects back onto the clicked pixel) and on the MIP."""
    job, case = jobs.dsa_job, jobs.dsa_case
    root = case.tree[0]
    projection = np.array(job["result"]["views"][0]["projection_matrix"])
    centreline = np.concatenate([b.points_mm for b in case.tree])
    radii = np.concatenate([b.radii_mm for b in case.tree])
    for sample in (len(root.points_mm) // 3, len(root.points_mm) // 2):
        u, v, w = projection @ np.r_[root.points_mm[sample], 1.0]
        answer = _navigate(client, job["id"], {"view": 0, "point_px": [u / w, v / w]})
        point = np.array(answer["mra_point_mm"])
        nearest = np.argmin(np.linalg.norm(centreline - point, axis=1))
        assert np.linalg.norm(centreline[nearest] - point) < radii[nearest] + 1.2, (
            sample
        )  # inside a vessel (1.2 mm voxels)
        back = next(p for p in answer["mra_point_px"] if p["view"] == 0)
        assert np.hypot(back["u"] - u / w, back["v"] - v / w) < 0.5
        mip_u, mip_v = answer["mra_point_mip_px"]
        size = case.mra.GetSize()
        assert 0 <= mip_u < max(size) and 0 <= mip_v < max(size)
        index = np.array(answer["mra_point_index"])
        assert np.allclose(case.mra.TransformContinuousIndexToPhysicalPoint(index.tolist()), point, atol=1e-6)


def test_navigation_errors_are_problems(jobs, client):
    dsa = jobs.dsa_job["id"]
    assert (
        _problem(client.post(f"/v1/jobs/{dsa}/navigate", json={"view": 2, "point_px": [10, 10]}), 422)["errors"][0][
            "field"
        ]
        == "view"
    )
    assert (
        _problem(client.post(f"/v1/jobs/{dsa}/navigate", json={"view": 0, "point_px": [10, 9999]}), 422)["errors"][0][
            "field"
        ]
        == "point_px"
    )
    assert (
        _problem(
            client.post(
                f"/v1/jobs/{dsa}/navigate", json={"view": 0, "point_px": [10, 10], "match_view": 0, "match_px": [5, 5]}
            ),
            422,
        )["errors"][0]["field"]
        == "match_view"
    )
    _problem(client.post(f"/v1/jobs/{dsa}/navigate", json={"view": 0, "point_px": [10]}), 422)
    _problem(client.post(f"/v1/jobs/{dsa}/navigate", json={"view": 0, "point_px": [10, 10], "extra": 1}), 422)
    assert _problem(client.post(f"/v1/jobs/{jobs.pet_job['id']}/navigate", json={"view": 0, "point_px": [1, 1]}), 409)[
        "type"
    ].endswith("wrong-pipeline")
    assert _problem(
        client.post(f"/v1/jobs/{jobs.failed_job['id']}/navigate", json={"view": 0, "point_px": [1, 1]}), 409
    )["type"].endswith("job-not-succeeded")
    # a ray that misses the MRA (the DSA corner, outside the MRA box's projection): lines, but no MRA point
    projection = np.array(jobs.dsa_job["result"]["views"][0]["projection_matrix"])
    size = jobs.dsa_case.mra.GetSize()
    box = [
        jobs.dsa_case.mra.TransformIndexToPhysicalPoint([int(c) for c in (i, j, k)])
        for i in (0, size[0] - 1)
        for j in (0, size[1] - 1)
        for k in (0, size[2] - 1)
    ]
    projected = np.array([(projection @ np.r_[p, 1.0]) for p in box])
    assert (projected[:, :2] / projected[:, 2:]).min() > 1.0
    corner = _navigate(client, dsa, {"view": 0, "point_px": [0, 0]})
    assert len(corner["epipolar_lines"]) == 1 and "mra_point_mm" not in corner and "mra_point_px" not in corner
    # the match of a two-view job may leave out match_view; [[u, v]] is accepted as well as [u, v]
    answer = _navigate(client, dsa, {"view": 1, "point_px": [100, 120], "match_px": [[110, 130]]})
    assert "triangulated_mm" in answer


def test_a_deleted_input_is_gone_for_the_viewer(jobs, client):
    """After its CT is deleted, a finished job's slices answer 410 (the cached volumes are not served)."""
    case = jobs.pet_case
    inputs = {
        "fixed": client.post(
            "/v1/images", files=[("files", ("ct.nii.gz", _nifti(case.ct), "application/gzip"))]
        ).json()["id"],
        "moving": jobs.pet_job["inputs"]["moving"],
    }
    landmarks = {"fixed_mm": case.points_fixed_mm.tolist(), "moving_mm": case.points_moving_mm.tolist()}
    created = client.post(
        "/v1/jobs",
        json={"pipeline": "pet-ct", "inputs": inputs, "params": {"method": "landmarks", "landmarks": landmarks}},
    )
    assert created.status_code == 202, created.text
    job = wait_final(client, created.json()["id"])
    assert job["status"] == "succeeded", job
    assert client.get(f"/v1/jobs/{job['id']}/slices/axial/10").status_code == 200
    assert client.delete(f"/v1/images/{inputs['fixed']}").status_code == 204
    assert _problem(client.get(f"/v1/jobs/{job['id']}/slices/axial/10"), 410)["type"].endswith("input-deleted")
    _problem(client.get(f"/v1/jobs/{job['id']}/slices"), 410)
