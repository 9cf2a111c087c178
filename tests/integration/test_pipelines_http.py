"""The MI pet-ct and the dsa-mra pipelines as a client meets them: DICOM/NIfTI uploads, jobs, artifacts."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from PIL import Image as PILImage

from tests.integration.data import write_nifti
from tests.integration.stack import wait_final
from tests.phantoms.dicom import write_dicom_series
from tests.phantoms.pet_ct import SIZES, thesis_phantom
from tests.phantoms.vessels import small_vessel_case
from worker.imaging.carm import rigid_matrix

pytestmark = pytest.mark.integration


def _upload(client, paths, content_type):
    response = client.post("/v1/images", files=[("files", (p.name, p.read_bytes(), content_type)) for p in paths])
    assert response.status_code == 201, response.text
    return response.json()


def _decode_all(client, job_id):
    listing = client.get(f"/v1/jobs/{job_id}/artifacts").json()["data"]
    contents = {}
    for artifact in listing:
        response = client.get(artifact["url"])
        assert response.status_code == 200
        assert response.headers["content-type"].startswith(artifact["media_type"])
        contents[artifact["name"]] = response.content
        if artifact["name"].endswith(".png"):
            PILImage.open(io.BytesIO(response.content)).load()
    return contents


def test_mi_3d_job_on_dicom_series(embedded_stack, tmp_path):
    case = thesis_phantom(
        **SIZES["small"],
        rotation_deg=(2.0, -1.5, 3.0),
        translation_mm=(1.0, -0.8, 0.5),
        z_offset_mm=4.0,
        rng=np.random.default_rng(31),
    )
    client = embedded_stack.client()
    ids = {}
    for role, image, modality in (("fixed", case.ct, "CT"), ("moving", case.pet, "PT")):
        array = sitk.GetArrayFromImage(image)
        slope = 1.0 if modality == "CT" else float(array.max()) / 30000.0
        stored = np.round(array / slope).astype(np.int16)
        files = write_dicom_series(
            stored,
            directory=tmp_path / modality,
            modality=modality,
            spacing=image.GetSpacing(),
            origin=image.GetOrigin(),
            rescale_slope=slope,
        )
        ids[role] = _upload(client, files, "application/dicom")["id"]
    body = {
        "pipeline": "pet-ct",
        "inputs": ids,
        "params": {
            "method": "mi-3d",
            "fov_offset_mm": list(case.fov_offset_mm),
            "validation_points": {
                "fixed_mm": case.points_fixed_mm.tolist(),
                "moving_mm": case.points_moving_mm.tolist(),
            },
        },
    }
    job = wait_final(client, client.post("/v1/jobs", json=body).json()["id"], timeout_s=600)
    assert job["status"] == "succeeded", job
    matrix = np.array(job["result"]["transform"]["matrix"])
    mapped = case.points_fixed_mm @ matrix[:3, :3].T + matrix[:3, 3]
    tre = np.linalg.norm(mapped - case.points_moving_mm, axis=1)
    voxel = max(case.ct.GetSpacing())
    assert tre.max() < 2 * voxel, tre
    validation = job["result"]["report"]["validation"]
    assert {"MD_x", "MD_y", "MD_z", "MDE_xy", "mean_3d_mm", "max_3d_mm"} <= set(validation)
    assert validation["max_3d_mm"] < 2 * voxel
    files = _decode_all(client, job["id"])
    for name in (
        "transform.json",
        "transform.tfm",
        "TransformParameters.txt",
        "pet_on_ct.nii",
        "mask_ct.png",
        "mask_pet.png",
        "metric_plot.png",
        "registration.dcm",
        "pet_on_ct_dicom.zip",
        "fusion_montage_sc.dcm",
    ):
        assert name in files, name
    reg = pydicom.dcmread(io.BytesIO(files["registration.dcm"]))
    assert reg.SOPClassUID == "1.2.840.10008.5.1.4.1.1.66.1"
    matrices = [
        np.array(
            item.MatrixRegistrationSequence[0].MatrixSequence[0].FrameOfReferenceTransformationMatrix, dtype=float
        ).reshape(4, 4)
        for item in reg.RegistrationSequence
    ]
    assert any(np.allclose(m, np.linalg.inv(matrix), atol=1e-4) for m in matrices)
    sc = pydicom.dcmread(io.BytesIO(files["fusion_montage_sc.dcm"]))
    assert sc.pixel_array.ndim == 3 and sc.pixel_array.shape[-1] == 3
    with zipfile.ZipFile(io.BytesIO(files["pet_on_ct_dicom.zip"])) as archive:
        first = pydicom.dcmread(io.BytesIO(archive.read(archive.namelist()[0])))
    assert first.Modality == "PT"


def _dsa_inputs(client, case, tmp_path):
    mra = _upload(client, [write_nifti(case.mra, tmp_path / "mra.nii.gz")], "application/gzip")
    views = []
    for index, view in enumerate(case.views):
        image = sitk.GetImageFromArray(view.dsa.astype(np.float32))
        views.append(_upload(client, [write_nifti(image, tmp_path / f"dsa{index}.nii.gz")], "application/gzip")["id"])
    geometry = [
        {"source_detector_mm": v.geometry.source_detector_mm, "pixel_spacing_mm": list(v.geometry.pixel_spacing_mm)}
        for v in case.views
    ]
    return {"mra": mra["id"], "dsa": views}, geometry


def test_dsa_mra_job_recovers_a_perturbation(embedded_stack, tmp_path):
    """Two views, registered jointly from a start 10 mm in depth and 3° about each C-arm axis off.

    View 0 alone drifts ~50 mm in depth on this phantom (one view hardly sees depth); the second,
    lateral view must pull it back (registration.depth_scan)."""
    case = small_vessel_case(rng=np.random.default_rng(41), n_views=2)
    client = embedded_stack.client()
    inputs, geometry = _dsa_inputs(client, case, tmp_path)
    truth = case.views[0].transform_true
    centre = truth[:3, :3] @ case.volume_centre_mm + truth[:3, 3]
    start = rigid_matrix(params=np.array([0.0, 0.0, 10.0, 3.0, -3.0, 3.0]), center=centre) @ truth
    starts = [(view.transform_true @ np.linalg.inv(truth) @ start).tolist() for view in case.views]
    body = {
        "pipeline": "dsa-mra",
        "inputs": inputs,
        "params": {
            "geometry": geometry,
            "initial_transform": starts,
            "mra_seed": case.mra_seed_mm.tolist(),
            "dsa_seed": [s.tolist() for s in case.dsa_seed_px],
            "markers": {
                "mra_mm": case.markers_mm.tolist(),
                "dsa_px": [view.markers_px.tolist() for view in case.views],
            },
        },
    }
    created = client.post("/v1/jobs", json=body)
    assert created.status_code == 202, created.text
    job = wait_final(client, created.json()["id"], timeout_s=600)
    assert job["status"] == "succeeded", job
    assert len(job["result"]["views"]) == 2
    for phantom, view in zip(case.views, job["result"]["views"], strict=True):
        transform, projection = np.array(view["transform"]), np.array(view["projection_matrix"])
        g = phantom.geometry
        k = np.array(
            [
                [g.source_detector_mm / g.pixel_spacing_mm[0], 0, g.principal_point_px[0]],
                [0, g.source_detector_mm / g.pixel_spacing_mm[1], g.principal_point_px[1]],
                [0, 0, 1],
            ]
        )
        assert np.allclose(projection, k @ transform[:3], atol=1e-6)
    report = job["result"]["report"]
    before = np.linalg.norm(
        case.markers_mm @ start[:3, :3].T + start[:3, 3] - (case.markers_mm @ truth[:3, :3].T + truth[:3, 3]), axis=1
    )
    assert before.mean() > 5.0
    # through region growing and fuzzy reconstruction of a 1.2 mm MRA, both views
    assert report["markers"]["rms_mm"] < 1.0 and report["markers"]["success"] is True
    registered = np.array(job["result"]["views"][0]["transform"])
    moved = np.r_[case.volume_centre_mm, 1.0]
    assert np.linalg.norm((registered @ moved)[:3] - (truth @ moved)[:3]) < 3.0  # depth found too (mm)
    files = _decode_all(client, job["id"])
    for name in (
        "virtual_dsa_overlay_0.png",
        "virtual_dsa_overlay_1.png",
        "vessel_contour_0.png",
        "vessel_contour_1.png",
        "mip_selection.png",
        "dsa_mask_0.png",
        "dsa_mask_1.png",
        "annealing.png",
        "report.json",
    ):
        assert name in files, name


def test_dsa_mra_seed_outside_vessels_fails_the_job_with_a_problem(embedded_stack, tmp_path):
    case = small_vessel_case(rng=np.random.default_rng(43))
    client = embedded_stack.client()
    inputs, geometry = _dsa_inputs(client, case, tmp_path)
    corner = np.array(case.mra.TransformIndexToPhysicalPoint((1, 1, 1)))
    body = {
        "pipeline": "dsa-mra",
        "inputs": inputs,
        "params": {
            "geometry": geometry,
            "initial_transform": [v.transform_true.tolist() for v in case.views],
            "mra_seed": corner.tolist(),
        },
    }
    job = wait_final(client, client.post("/v1/jobs", json=body).json()["id"], timeout_s=300)
    assert job["status"] == "failed"
    assert job["error"]["status"] == 422
    assert job["error"]["type"] == "urn:registrar:problem:seed-outside-vessel"
    assert any(e["field"] == "params.mra_seed" for e in job["error"]["errors"])


def test_dsa_mra_without_geometry_is_refused_at_submission(embedded_stack, tmp_path):
    case = small_vessel_case(rng=np.random.default_rng(44))
    client = embedded_stack.client()
    inputs, _ = _dsa_inputs(client, case, tmp_path)
    response = client.post("/v1/jobs", json={"pipeline": "dsa-mra", "inputs": inputs, "params": {}})
    assert response.status_code == 422
    problem = response.json()
    assert problem["type"] == "urn:registrar:problem:missing-geometry"
    assert "(0018,1110)" in problem["detail"] and problem["errors"][0]["field"] == "params.geometry[0]"
    wrong_count = {
        "pipeline": "dsa-mra",
        "inputs": inputs,
        "params": {"geometry": [{"source_detector_mm": 1000, "pixel_spacing_mm": [0.3, 0.3]}] * 2},
    }
    response = client.post("/v1/jobs", json=wrong_count)
    assert response.status_code == 422 and response.json()["errors"][0]["field"] == "params.geometry"
