"""Real jobs for the viewer's tests: one embedded stack, a pet-ct job, a two-view dsa-mra job (view 0 a 3-frame
cine), a failed job and a three-view dsa-mra job (its 3D reconstruction, Fig. 8).

Started once per test session however many test modules ask (the browser tests and the API tests
share it); the stack stops at the end of the session.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from tests.integration.data import write_nifti
from tests.integration.stack import Stack, reset_dir, wait_final
from tests.phantoms.dicom import write_xa
from tests.phantoms.pet_ct import SIZES, PetCtCase, thesis_phantom
from tests.phantoms.vessels import VesselCase, small_vessel_case
from worker.imaging.carm import rigid_matrix


@dataclass(frozen=True)
class ViewerJobs:
    stack: Stack
    pet_case: PetCtCase
    pet_job: dict
    dsa_case: VesselCase
    dsa_job: dict
    failed_job: dict
    three_view_case: VesselCase
    three_view_job: dict


_SHARED: dict[str, ViewerJobs] = {}


def _upload(client, path: Path, media_type: str = "application/gzip") -> str:
    response = client.post("/v1/images", files=[("files", (path.name, path.read_bytes(), media_type))])
    assert response.status_code == 201, response.text
    return response.json()["id"]


def _pet_ct_job(client, folder: Path) -> tuple[PetCtCase, dict]:
    case = thesis_phantom(
        **SIZES["small"],
        rotation_deg=(2.0, -1.5, 3.0),
        translation_mm=(1.0, -0.8, 0.5),
        z_offset_mm=4.0,
        rng=np.random.default_rng(31),
    )
    inputs = {
        "fixed": _upload(client, write_nifti(case.ct, folder / "ct.nii.gz")),
        "moving": _upload(client, write_nifti(case.pet, folder / "pet.nii.gz")),
    }
    body = {
        "pipeline": "pet-ct",
        "inputs": inputs,
        "params": {
            "method": "mi-3d",
            "fov_offset_mm": list(case.fov_offset_mm),
            "validation_points": {
                "fixed_mm": case.points_fixed_mm.tolist(),
                "moving_mm": case.points_moving_mm.tolist(),
            },
        },
    }
    created = client.post("/v1/jobs", json=body)
    assert created.status_code == 202, created.text
    return case, created.json()


#: Frames of view 0's cine: (background, the phantom's DSA, half way back), scaled to 12-bit-like integers.
CINE_SCALE = 4000.0
CINE_REGISTERED_FRAME = 1


def _cine(dsa: np.ndarray) -> np.ndarray:
    """A 3-frame angiogram around ``dsa``: contrast arrives in frame 1 (the opacified one) and washes out."""
    background = np.full_like(dsa, np.median(dsa))
    return np.rint(CINE_SCALE * np.stack([background, dsa, 0.5 * (dsa + background)])).astype(np.uint16)


def _dsa_inputs(client, case: VesselCase, folder: Path) -> tuple[dict, list]:
    """The MRA and the views as NIfTI, except view 0: a 3-frame XA cine (DICOM), for the cine overlay."""
    mra = _upload(client, write_nifti(case.mra, folder / "mra.nii.gz"))
    first = case.views[0]
    xa = write_xa(
        _cine(first.dsa),
        path=folder / "dsa0.dcm",
        source_detector_mm=first.geometry.source_detector_mm,
        imager_pixel_spacing=tuple(first.geometry.pixel_spacing_mm[::-1]),
    )
    views = [_upload(client, xa, media_type="application/dicom")] + [
        _upload(client, write_nifti(sitk.GetImageFromArray(v.dsa.astype(np.float32)), folder / f"dsa{i}.nii.gz"))
        for i, v in enumerate(case.views)
        if i > 0
    ]
    geometry = [
        {"source_detector_mm": v.geometry.source_detector_mm, "pixel_spacing_mm": list(v.geometry.pixel_spacing_mm)}
        for v in case.views
    ]
    return {"mra": mra, "dsa": views}, geometry


def _dsa_mra_job(client, folder: Path) -> tuple[VesselCase, dict, dict]:
    """Two views registered jointly from a start 6 mm deep and 2° about each C-arm axis off; and a
    job that fails (its MRA seed is in the air)."""
    case = small_vessel_case(rng=np.random.default_rng(41), n_views=2)
    inputs, geometry = _dsa_inputs(client, case, folder)
    truth = case.views[0].transform_true
    centre = truth[:3, :3] @ case.volume_centre_mm + truth[:3, 3]
    start = rigid_matrix(params=np.array([0.0, 0.0, 6.0, 2.0, -2.0, 2.0]), center=centre) @ truth
    starts = [(view.transform_true @ np.linalg.inv(truth) @ start).tolist() for view in case.views]
    params = {
        "geometry": geometry,
        "initial_transform": starts,
        "mra_seed": case.mra_seed_mm.tolist(),
        "dsa_seed": [s.tolist() for s in case.dsa_seed_px],
        "markers": {"mra_mm": case.markers_mm.tolist(), "dsa_px": [v.markers_px.tolist() for v in case.views]},
    }
    created = client.post("/v1/jobs", json={"pipeline": "dsa-mra", "inputs": inputs, "params": params})
    assert created.status_code == 202, created.text
    corner = np.array(case.mra.TransformIndexToPhysicalPoint((1, 1, 1))).tolist()
    failing = client.post(
        "/v1/jobs",
        json={"pipeline": "dsa-mra", "inputs": inputs, "params": {**params, "markers": None, "mra_seed": corner}},
    )
    assert failing.status_code == 202, failing.text
    return case, created.json(), failing.json()


def _three_view_job(client, folder: Path) -> tuple[VesselCase, dict]:
    """Three views started at their true poses: the reconstruction and its Fig. 8 slices."""
    case = small_vessel_case(rng=np.random.default_rng(43), n_views=3)
    views = folder / "three"
    views.mkdir()
    inputs, geometry = _dsa_inputs(client, case, views)
    params = {
        "geometry": geometry,
        "initial_transform": [view.transform_true.tolist() for view in case.views],
        "mra_seed": case.mra_seed_mm.tolist(),
        "dsa_seed": [s.tolist() for s in case.dsa_seed_px],
        "optimizer": {"sigmas_px": [3, 1.5]},
    }
    created = client.post("/v1/jobs", json={"pipeline": "dsa-mra", "inputs": inputs, "params": params})
    assert created.status_code == 202, created.text
    return case, created.json()


def viewer_jobs(tmp_path_factory) -> ViewerJobs:
    """The session's :class:`ViewerJobs`, started on first use; :func:`stop_shared` stops it."""
    if "jobs" in _SHARED:
        return _SHARED["jobs"]
    root = reset_dir(tmp_path_factory.mktemp("viewer"))
    stack = Stack(data_dir=root / "data", broker_url="embedded")
    stack.start_api()
    stack.start_worker()
    try:
        with stack.client() as client:
            pet_case, pet = _pet_ct_job(client, root)
            dsa_case, dsa, failing = _dsa_mra_job(client, root)
            three_case, three = _three_view_job(client, root)
            jobs = ViewerJobs(
                stack=stack,
                pet_case=pet_case,
                pet_job=wait_final(client, pet["id"], timeout_s=600),
                dsa_case=dsa_case,
                dsa_job=wait_final(client, dsa["id"], timeout_s=600),
                failed_job=wait_final(client, failing["id"], timeout_s=600),
                three_view_case=three_case,
                three_view_job=wait_final(client, three["id"], timeout_s=600),
            )
    except BaseException:
        stack.stop()
        raise
    _SHARED["jobs"] = jobs
    return jobs


def stop_shared() -> None:
    """Stop the shared stack (called once at the end of the session)."""
    jobs = _SHARED.pop("jobs", None)
    if jobs is not None:
        jobs.stack.stop()
