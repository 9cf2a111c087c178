"""``/v1/jobs/{id}/slices``: PNG slices through a succeeded pet-ct job's CT and resampled PET.

Rendered in the API process from the stored volumes (the CT input from the image store,
``pet_on_ct.nii`` from the job's artifacts) with the job's own display windows and blend weights
(``result.report.fusion``), in radiological display orientation with square pixels
(:mod:`worker.imaging.slices`).
"""

from __future__ import annotations

from typing import Annotated, Literal

import SimpleITK as sitk
from fastapi import APIRouter, Path, Query, Request, Response

from service.api.deps import SessionDep, StoreDep, TenantDep
from service.api.job_results import PROBLEMS, artifact_file, input_image, succeeded_job
from service.problems import ProblemError
from service.schemas import SlicePlane, SlicesPublic
from worker.imaging import fusion
from worker.imaging.slices import LAYERS, FusionVolumes, render_slice

router = APIRouter(prefix="/v1", tags=["viewer"])
Plane = Literal[tuple(fusion.PLANES)]
Layer = Literal[LAYERS]


def _volumes(request: Request, session, store, tenant: str, job_id: str) -> tuple[dict, FusionVolumes]:
    """The job's ``report.fusion`` and its volumes (cached per job)."""
    job = succeeded_job(session, tenant, job_id, "pet-ct")
    fused = (job.result or {}).get("report", {}).get("fusion") or {}
    _, ct_path = input_image(session, store, job, "fixed")
    pet_path = artifact_file(store, job, "pet_on_ct.nii")

    def load() -> FusionVolumes:
        ct, pet = sitk.ReadImage(str(ct_path)), sitk.ReadImage(str(pet_path))
        # A report without windows (none is written without them today) falls back to the pipeline's percentiles.
        windows = [
            fused.get(key) or fusion.percentile_window(sitk.GetArrayViewFromImage(image), percentiles=percentiles)
            for key, image, percentiles in (
                ("ct_window", ct, fusion.CT_PERCENTILES),
                ("pet_window", pet, fusion.PET_PERCENTILES),
            )
        ]
        return FusionVolumes(
            ct=ct,
            pet=pet,
            ct_window=tuple(windows[0]),
            pet_window=tuple(windows[1]),
            alpha_ct=float(fused.get("alpha_ct", 0.4)),
            alpha_pet=float(fused.get("alpha_pet", 0.6)),
        )

    return fused, request.app.state.volumes.get(("pet-ct", job.id), load, FusionVolumes.nbytes)


@router.get("/jobs/{job_id}/slices", response_model=SlicesPublic, responses=PROBLEMS, operation_id="list_slices")
def list_slices(job_id: str, request: Request, tenant: TenantDep, session: SessionDep, store: StoreDep) -> SlicesPublic:
    """Slice counts per plane and the fusion centre's slice (what the job's fusion PNGs show)."""
    fused, volumes = _volumes(request, session, store, tenant, job_id)
    centre = fused.get("slices") or {}
    planes = {
        plane: SlicePlane(
            count=volumes.slice_count(plane),
            centre=int(centre.get(plane, volumes.slice_count(plane) // 2)),
            url=f"/v1/jobs/{job_id}/slices/{plane}/{{index}}",
        )
        for plane in fusion.PLANES
    }
    return SlicesPublic(planes=planes, layers=list(LAYERS), alpha_ct=volumes.alpha_ct, alpha_pet=volumes.alpha_pet)


@router.get(
    "/jobs/{job_id}/slices/{plane}/{index}",
    responses={**PROBLEMS, 200: {"content": {"image/png": {}}, "description": "the slice as PNG"}},
    response_class=Response,
    operation_id="get_slice",
)
def get_slice(
    job_id: str,
    plane: Plane,
    index: Annotated[int, Path(description="ITK voxel index along the plane's normal axis, 0 … count − 1")],
    request: Request,
    tenant: TenantDep,
    session: SessionDep,
    store: StoreDep,
    layer: Layer = "fused",
    alpha_pet: Annotated[
        float | None, Query(ge=0.0, le=1.0, description="fused layer: PET weight, CT weight 1 − it")
    ] = None,
) -> Response:
    """PNG of one slice on the CT grid, radiological orientation, square pixels (``layer``: fused, fixed, moving, checkerboard)."""
    _, volumes = _volumes(request, session, store, tenant, job_id)
    count = volumes.slice_count(plane)
    if not 0 <= index < count:
        reason = f"must be in 0…{count - 1} for the {plane} plane, got {index}"
        raise ProblemError(422, "slice-out-of-range", f"index: {reason}", errors=[{"field": "index", "reason": reason}])
    png = fusion.encode_png(render_slice(volumes, plane=plane, index=index, layer=layer, alpha_pet=alpha_pet))
    return Response(png, media_type="image/png")
