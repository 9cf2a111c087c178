"""``POST /v1/jobs/{id}/navigate``: from a pixel of one registered DSA view to the other views and the MRA.

Answered in the API process from the job's stored result (every view's ``projection_matrix`` and
``transform``) and its MRA input from the image store — no worker round trip. The maths is the
pipeline's own (:mod:`worker.pipelines.dsa_mra.navigation`):

- epipolar line of the pixel in every other view, from the fundamental matrix of the two
  projection matrices (``a·u + b·v + c = 0``, ``a² + b² = 1``, pixels);
- the MRA point: the most intense MRA voxel along the pixel's ray (trilinear samples every half
  of the smallest voxel spacing), as LPS mm, voxel index, its projection into every view and its
  pixel on the job's MIP (``mip_selection.png``);
- with ``match_px`` in ``match_view``: the DLT triangulation of the two pixels (LPS mm) and its
  re-projection error in both views (pixels).

Pixels are ``[u, v]`` (column, row), 0-based, centres at integers (the contract's C-arm frame).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from fastapi import APIRouter, Request

from service.api.deps import SessionDep, StoreDep, TenantDep
from service.api.job_results import PROBLEMS, input_image, succeeded_job
from service.problems import ProblemError
from service.schemas import EpipolarLine, NavigateCreate, NavigatePublic, ViewPixel
from worker.imaging.carm import CArmGeometry
from worker.pipelines.dsa_mra.mip import VoxelGrid
from worker.pipelines.dsa_mra.navigation import epipolar_line, fundamental_matrix, ray_maximum, triangulate

router = APIRouter(prefix="/v1", tags=["viewer"])


class JobScene:
    """What navigation reads once per job: the MRA voxels (z, y, x) float32 and grid, each DSA view's (H, W)."""

    def __init__(self, mra: sitk.Image, shapes: list[tuple[int, int]]) -> None:
        self.volume = sitk.GetArrayFromImage(mra).astype(np.float32)
        self.grid = VoxelGrid.from_image(mra)
        self.shapes = shapes

    def nbytes(self) -> int:
        return int(self.volume.nbytes)


def _load_scene(session, store, job, n_views: int, mra_path) -> JobScene:
    shapes = []
    for index in range(n_views):
        row, _ = input_image(session, store, job, f"dsa[{index}]")
        width, height = row.meta["size"][:2]
        shapes.append((int(height), int(width)))
    return JobScene(sitk.ReadImage(str(mra_path)), shapes)


def _invalid(field: str, reason: str) -> ProblemError:
    return ProblemError(422, "invalid-navigation", f"{field}: {reason}", errors=[{"field": field, "reason": reason}])


def ray_geometry(*, projection: np.ndarray, transform: np.ndarray, shape: tuple[int, int]) -> CArmGeometry:
    """A geometry with the rays of ``projection`` = K·[R | t] (``transform`` = [R | t]): K = P₃ₓ₃·Rᵀ.

    Only SID/du and SID/dv are recoverable from P, so SID is set to 1 mm and the pixel spacing to
    (1/K₀₀, 1/K₁₁) mm: every pixel's ray direction is unchanged.
    """
    intrinsics = np.asarray(projection, dtype=np.float64)[:, :3] @ np.asarray(transform, dtype=np.float64)[:3, :3].T
    return CArmGeometry(
        source_detector_mm=1.0,
        pixel_spacing_mm=(1.0 / intrinsics[0, 0], 1.0 / intrinsics[1, 1]),
        principal_point_px=(intrinsics[0, 2], intrinsics[1, 2]),
        shape=shape,
    )


def _project(projection: np.ndarray, point_mm: np.ndarray) -> np.ndarray:
    u, v, w = projection @ np.r_[point_mm, 1.0]
    return np.array([u / w, v / w])


def _check_pixel(field: str, pixel: list[float], shape: tuple[int, int]) -> np.ndarray:
    rows, cols = shape
    u, v = pixel
    if not (-0.5 <= u <= cols - 0.5 and -0.5 <= v <= rows - 0.5):
        raise _invalid(field, f"[u, v] = {pixel} lies outside the {cols}×{rows} image")
    return np.asarray(pixel, dtype=np.float64)


def _match_view(body: NavigateCreate, n_views: int) -> int | None:
    """The view ``match_px`` belongs to (``None`` without a match); it may be left out with two views."""
    if body.match_px is None:
        return None
    match_view = body.match_view
    if match_view is None:
        if n_views != 2:
            raise _invalid("match_view", f"required with {n_views} views: which view match_px belongs to")
        match_view = 1 - body.view
    if match_view >= n_views or match_view == body.view:
        reason = f"must be another view of 0…{n_views - 1} than view {body.view}, got {match_view}"
        raise _invalid("match_view", reason)
    return match_view


def _mra_point(
    answer: NavigatePublic, *, scene: JobScene, view: dict, projections: list, pixel, shape, mip_axis
) -> None:
    """Fill the MRA point fields of ``answer``: the most intense voxel along the pixel's ray, when it meets the MRA."""
    geometry = ray_geometry(projection=np.asarray(view["projection_matrix"]), transform=view["transform"], shape=shape)
    try:
        point, _ = ray_maximum(
            pixel=pixel,
            geometry=geometry,
            transform=view["transform"],
            volume=scene.volume,
            grid=scene.grid,
            step_mm=float(scene.grid.spacing.min()) / 2.0,
        )
    except ValueError:
        return  # the ray misses the MRA volume
    index_zyx = scene.grid.lps_to_index(point[None])[0]
    answer.mra_point_mm = point.tolist()
    answer.mra_point_index = index_zyx[::-1].tolist()
    answer.mra_point_px = [
        ViewPixel(view=k, u=u, v=v) for k, (u, v) in enumerate(_project(p, point) for p in projections)
    ]
    if mip_axis is not None:
        row, col = np.delete(index_zyx, int(mip_axis))
        answer.mra_point_mip_px = [float(col), float(row)]


@router.post(
    "/jobs/{job_id}/navigate",
    response_model=NavigatePublic,
    response_model_exclude_none=True,
    responses=PROBLEMS,
    operation_id="navigate",
)
def navigate(
    job_id: str, body: NavigateCreate, request: Request, tenant: TenantDep, session: SessionDep, store: StoreDep
) -> NavigatePublic:
    """Epipolar lines of a DSA pixel in the other views, the MRA point along its ray, the triangulated match."""
    job = succeeded_job(session, tenant, job_id, "dsa-mra")
    views = job.result["views"]
    n_views = len(views)
    if body.view >= n_views:
        raise _invalid("view", f"the job has {n_views} view(s): 0…{n_views - 1}, got {body.view}")
    match_view = _match_view(body, n_views)
    _, mra_path = input_image(session, store, job, "mra")  # every time: a deleted MRA is not answered from the cache
    scene = request.app.state.volumes.get(
        ("dsa-mra", job.id), lambda: _load_scene(session, store, job, n_views, mra_path), JobScene.nbytes
    )
    pixel = _check_pixel("point_px", body.point_px, scene.shapes[body.view])
    match = None if match_view is None else _check_pixel("match_px", body.match_px, scene.shapes[match_view])
    projections = [np.asarray(v["projection_matrix"], dtype=np.float64) for v in views]

    lines = []
    for other in range(n_views):
        if other != body.view:
            fundamental = fundamental_matrix(projection_1=projections[body.view], projection_2=projections[other])
            a, b, c = epipolar_line(fundamental=fundamental, pixel=pixel)
            lines.append(EpipolarLine(view=other, a=a, b=b, c=c))
    answer = NavigatePublic(epipolar_lines=lines)
    mip_axis = (job.result.get("report", {}).get("parameters") or {}).get("mip_axis")
    _mra_point(
        answer,
        scene=scene,
        view=views[body.view],
        projections=projections,
        pixel=pixel,
        shape=scene.shapes[body.view],
        mip_axis=mip_axis,
    )
    if match is not None:
        pair = [projections[body.view], projections[match_view]]
        try:
            point = triangulate(projections=pair, pixels=np.array([pixel, match]))
        except ValueError as error:
            raise _invalid("match_px", str(error)) from error
        answer.triangulated_mm = point.tolist()
        answer.residual_px = [
            float(np.linalg.norm(_project(p, point) - px)) for p, px in zip(pair, (pixel, match), strict=True)
        ]
    return answer
