"""End to end over HTTP: upload phantoms (NIfTI and DICOM), run the landmark pet-ct job, check results."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image as PILImage

from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.stack import wait_final
from tests.phantoms.dicom import write_dicom_series

pytestmark = pytest.mark.integration


def upload(client, paths, content_type="application/octet-stream"):
    files = [("files", (p.name, p.read_bytes(), content_type)) for p in paths]
    return client.post("/v1/images", files=files)


@pytest.fixture(scope="module")
def pair():
    return pet_ct_pair(np.random.default_rng(7))


def landmark_params(pair):
    return {
        "method": "landmarks",
        "landmarks": {"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()},
        "validation_points": {
            "fixed_mm": pair.landmarks_fixed[:4].tolist(),
            "moving_mm": pair.landmarks_moving[:4].tolist(),
        },
    }


def read_sse(client, job_id):
    events = []
    with client.stream("GET", f"/v1/jobs/{job_id}/events", timeout=120) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        for line in response.iter_lines():
            if line.startswith("data: "):
                events.append(json.loads(line[6:]))
    return events


def test_landmark_job_nifti(stack, pair, tmp_path):
    client = stack.client()
    ct = upload(client, [write_nifti(pair.ct, tmp_path / "ct.nii.gz")])
    pet = upload(client, [write_nifti(pair.pet, tmp_path / "pet.nii")])
    assert ct.status_code == 201, ct.text
    assert pet.status_code == 201, pet.text
    ct_rec = ct.json()
    assert ct_rec["kind"] == "volume" and ct_rec["size"] == [48, 48, 32]
    assert ct_rec["spacing"] == pytest.approx([1.0, 1.0, 1.0])
    assert ct_rec["origin"] == pytest.approx(list(pair.ct.GetOrigin()))
    assert len(ct_rec["sha256"]) == 64

    created = client.post(
        "/v1/jobs",
        json={
            "pipeline": "pet-ct",
            "inputs": {"fixed": ct_rec["id"], "moving": pet.json()["id"]},
            "params": landmark_params(pair),
        },
    )
    assert created.status_code == 202, created.text
    job_id = created.json()["id"]
    assert created.headers["location"] == f"/v1/jobs/{job_id}"
    events = read_sse(client, job_id)
    assert events and events[-1]["status"] == "succeeded", events[-1:]
    job = wait_final(client, job_id)
    assert job["status"] == "succeeded", job
    assert job["started_at"].endswith("Z") and job["finished_at"] >= job["started_at"]
    result = job["result"]
    matrix = np.array(result["transform"]["matrix"])
    assert matrix.shape == (4, 4)
    assert np.abs(matrix - pair.matrix).max() < 1e-6
    report = result["report"]
    assert report["validation"]["mean_3d_mm"] < 1e-6

    listing = client.get(f"/v1/jobs/{job_id}/artifacts").json()["data"]
    names = {a["name"]: a for a in listing}
    for png in ("fusion_axial.png", "fusion_coronal.png", "fusion_sagittal.png", "checkerboard_axial.png"):
        assert names[png]["media_type"] == "image/png"
        response = client.get(names[png]["url"])
        assert response.status_code == 200 and response.headers["content-type"] == "image/png"
        decoded = PILImage.open(io.BytesIO(response.content))
        decoded.load()
        assert decoded.size[0] > 8 and decoded.size[1] > 8
    tfm = client.get(f"/v1/jobs/{job_id}/artifacts/transform.tfm")
    assert tfm.status_code == 200
    path = tmp_path / "t.tfm"
    path.write_bytes(tfm.content)
    read = sitk.ReadTransform(str(path))
    point = (3.0, -2.0, 5.0)
    expected = pair.matrix[:3, :3] @ np.array(point) + pair.matrix[:3, 3]
    assert np.allclose(read.TransformPoint(point), expected, atol=1e-6)
    assert client.get(f"/v1/jobs/{job_id}/artifacts/nope.png").status_code == 404


def test_landmark_job_dicom_ct(stack, pair, tmp_path):
    client = stack.client()
    ct_array = sitk.GetArrayFromImage(pair.ct)
    files = write_dicom_series(
        ct_array.astype(np.int16),
        directory=tmp_path / "ct",
        modality="CT",
        spacing=pair.ct.GetSpacing(),
        origin=pair.ct.GetOrigin(),
    )
    ct = upload(client, list(reversed(files)), "application/dicom")
    assert ct.status_code == 201, ct.text
    record = ct.json()
    assert record["modality"] == "CT" and record["size"] == [48, 48, 32]
    assert record["origin"] == pytest.approx(list(pair.ct.GetOrigin()), abs=1e-4)
    assert record["series_instance_uid"]
    pet = upload(client, [write_nifti(pair.pet, tmp_path / "pet.nii.gz")])
    job = client.post(
        "/v1/jobs",
        json={
            "pipeline": "pet-ct",
            "inputs": {"fixed": record["id"], "moving": pet.json()["id"]},
            "params": landmark_params(pair),
        },
    ).json()
    job = wait_final(client, job["id"])
    assert job["status"] == "succeeded", job
    assert np.abs(np.array(job["result"]["transform"]["matrix"]) - pair.matrix).max() < 1e-6
    for name in ("api", "worker"):
        assert "PHANTOM" not in stack.log(name), f"patient name or id in the {name} log"
    assert "PHANTOM" not in json.dumps(job) and "PHANTOM" not in json.dumps(record)


def test_xa_projection_and_zip_series_uploads(embedded_stack, pair, tmp_path):
    import zipfile

    from tests.phantoms.dicom import write_xa

    client = embedded_stack.client()
    frames = np.random.default_rng(0).integers(0, 4000, size=(3, 40, 50)).astype(np.uint16)
    xa = write_xa(
        frames,
        path=tmp_path / "xa.dcm",
        source_detector_mm=1100.0,
        source_patient_mm=800.0,
        imager_pixel_spacing=(0.3, 0.25),
        primary_angle_deg=30.0,
        secondary_angle_deg=-10.0,
    )
    record = upload(client, [xa], "application/dicom")
    assert record.status_code == 201, record.text
    record = record.json()
    assert record["kind"] == "projection" and record["modality"] == "XA" and record["number_of_frames"] == 3
    assert record["size"][:2] == [50, 40] and record["spacing"][:2] == pytest.approx([0.25, 0.3])
    assert record["carm"]["source_detector_mm"] == pytest.approx(1100.0)
    assert record["carm"]["imager_pixel_spacing"] == pytest.approx([0.3, 0.25])
    assert record["carm"]["primary_angle_deg"] == pytest.approx(30.0)

    files = write_dicom_series(
        sitk.GetArrayFromImage(pair.ct).astype(np.int16),
        directory=tmp_path / "ct",
        modality="CT",
        spacing=pair.ct.GetSpacing(),
        origin=pair.ct.GetOrigin(),
    )
    archive = tmp_path / "ct.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for index, path in enumerate(files):
            zf.write(path, f"series/slice{index:03d}.dcm")
    record = upload(client, [archive], "application/zip")
    assert record.status_code == 201, record.text
    assert record.json()["size"] == [48, 48, 32] and record.json()["modality"] == "CT"
