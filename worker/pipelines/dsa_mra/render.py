"""Stage ``render`` of the dsa-mra job: the pictures, the 3D reconstruction from ≥ 3 views, navigation.

Per view: the virtual DSA overlay (:mod:`virtual_dsa`) — for a multi-frame DSA also over every
frame, the cine ``cine_overlay_{i}.png`` (:mod:`cine`) —, the contours of the DSA selection (green)
and of the registered projection of the reconstructed MRA vessel (red), the DSA mask; the MIP
selection; the annealing history; with ≥ 3 views the space-carved reconstruction
(``reconstruction_3d.nii.gz`` on the MRA grid) and the paper's Fig. 8, that reconstruction laid
onto MRA slices (``reconstruction_fusion_{axial,coronal,sagittal}.png`` beside the MRA-only
``reconstruction_mra_{plane}.png``, :mod:`reconstruction_fusion`); with ``params.navigation`` the navigation
answers (:mod:`navigation`: ray maxima in the MRA, epipolar lines, triangulation; pixels ``[u, v]``,
points LPS mm).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

from worker.imaging.carm import project_points, projection_matrix
from worker.imaging.fusion import write_png
from worker.pipelines.base import Artifact
from worker.pipelines.dsa_mra.cine import write_cine
from worker.pipelines.dsa_mra.mip import VoxelGrid
from worker.pipelines.dsa_mra.navigation import (
    epipolar_line,
    fundamental_matrix,
    ray_maximum,
    space_carving,
    triangulate,
)
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.projection import binary_projection
from worker.pipelines.dsa_mra.reconstruction import Reconstruction
from worker.pipelines.dsa_mra.reconstruction_fusion import reconstruction_fusion
from worker.pipelines.dsa_mra.region_growing import Region
from worker.pipelines.dsa_mra.registration import Registration
from worker.pipelines.dsa_mra.views import DsaView
from worker.pipelines.dsa_mra.virtual_dsa import annealing_plot, contour_overlay, transparency_overlay, virtual_dsa

PNG = "image/png"
SELECTION = (40, 220, 40)  # green: the region-grown selection (DSA mask, MIP selection)
PROJECTION = (255, 40, 40)  # red: the registered projection of the reconstructed MRA vessel


def navigation(
    *, params: DsaMraParams, views: list[DsaView], transforms: list[np.ndarray], volume: np.ndarray, grid: VoxelGrid
) -> dict[str, Any]:
    """Navigation answers for ``params.navigation`` with the registered poses (see :mod:`navigation`)."""
    nav = params.navigation
    projections = [projection_matrix(geometry=v.geometry, transform=t) for v, t in zip(views, transforms, strict=True)]
    fundamentals = [fundamental_matrix(projection_1=projections[0], projection_2=p) for p in projections[1:]]
    step = float(grid.spacing.min()) / 2.0
    points = []
    for number, pixel in enumerate(np.asarray(nav.points_px, dtype=np.float64)):
        entry: dict[str, Any] = {"pixel_view0": pixel.tolist()}
        try:
            found, value = ray_maximum(
                pixel=pixel, geometry=views[0].geometry, transform=transforms[0], volume=volume, grid=grid, step_mm=step
            )
            entry["mra_ray_maximum"] = {
                "point_mm": found.tolist(),
                "voxel_index_ijk": grid.lps_to_index(found[None])[0][::-1].tolist(),
                "intensity": value,
                "pixels_other_views": [
                    project_points(points_mm=found[None], geometry=v.geometry, transform=t)[0].tolist()
                    for v, t in zip(views[1:], transforms[1:], strict=True)
                ],
            }
        except ValueError as error:
            entry["mra_ray_maximum"] = {"error": str(error)}
        entry["epipolar_lines"] = [epipolar_line(fundamental=f, pixel=pixel).tolist() for f in fundamentals]
        if nav.match_px is not None:
            pair = np.array([pixel, nav.match_px[number]], dtype=np.float64)
            point = triangulate(projections=projections[:2], pixels=pair)
            residual = [
                float(np.linalg.norm(project_points(points_mm=point[None], geometry=v.geometry, transform=t)[0] - px))
                for v, t, px in zip(views[:2], transforms[:2], pair, strict=True)
            ]
            entry["triangulated"] = {
                "point_mm": point.tolist(),
                "voxel_index_ijk": grid.lps_to_index(point[None])[0][::-1].tolist(),
                "reprojection_px": residual,
            }
        points.append(entry)
    return {
        "points": points,
        "line_format": "[a, b, c]: a·u + b·v + c = 0, a² + b² = 1 (pixels); one line per view 1, 2, …",
    }


def write_picture(workdir: Path, name: str, picture: np.ndarray) -> Artifact:
    return Artifact(name=name, path=write_png(workdir / name, picture), media_type=PNG)


def render(
    *,
    workdir: Path,
    mra: sitk.Image,
    grid: VoxelGrid,
    views: list[DsaView],
    masks: list[np.ndarray],
    transforms: list[np.ndarray],
    vessel: Reconstruction,
    mip_image: np.ndarray,
    mra_region: Region,
    passes: list[Registration],
    dsa: list[sitk.Image] | None = None,
) -> tuple[list[Artifact], dict[str, Any]]:
    """Pictures of every view, the MIP selection, the annealing history and, with ≥ 3 views, the
    space-carved 3D reconstruction; returns the artifacts and what the report says about them.

    ``dsa``: the uploaded DSA images, one per view; a view with more than one frame gets its cine
    overlay (``report.cine[]``)."""
    artifacts = []
    cine = []
    for index, (view, transform, mask) in enumerate(zip(views, transforms, masks, strict=True)):
        virtual = virtual_dsa(mra=mra, geometry=view.geometry, transform=transform, step_mm=float(grid.spacing.min()))
        frames = sitk.GetArrayViewFromImage(dsa[index]) if dsa is not None else None
        if frames is not None and frames.ndim == 3 and len(frames) > 1:
            path, entry = write_cine(
                workdir=workdir, view=index, frames=frames, virtual=virtual, registered_frame=view.frame
            )
            artifacts.append(Artifact(name=path.name, path=path, media_type=PNG))
            cine.append(entry)
        projected = binary_projection(vessel=vessel.model, geometry=view.geometry, transform=transform)
        artifacts.append(
            write_picture(
                workdir, f"virtual_dsa_overlay_{index}.png", transparency_overlay(dsa=view.image, virtual=virtual)
            )
        )
        contours = contour_overlay(image=view.image, masks=[mask, projected], colours=[SELECTION, PROJECTION])
        artifacts.append(write_picture(workdir, f"vessel_contour_{index}.png", contours))
        artifacts.append(write_picture(workdir, f"dsa_mask_{index}.png", mask.astype(np.uint8) * 255))
    selection = contour_overlay(image=mip_image, masks=[mra_region.mask], colours=[SELECTION])
    artifacts.append(write_picture(workdir, "mip_selection.png", selection))
    annealing = annealing_plot(histories=[r.history for r in passes], path=workdir / "annealing.png")
    artifacts.append(Artifact(name="annealing.png", path=annealing, media_type=PNG))
    report: dict[str, Any] = {"cine": cine} if cine else {}
    if len(views) >= 3:
        carved = space_carving(masks=masks, geometries=[v.geometry for v in views], transforms=transforms, grid=grid)
        image = sitk.GetImageFromArray(carved.astype(np.uint8))
        image.CopyInformation(mra)
        path = workdir / "reconstruction_3d.nii.gz"
        sitk.WriteImage(image, str(path))
        artifacts.append(Artifact(name="reconstruction_3d.nii.gz", path=path, media_type="application/gzip"))
        slices, fused = reconstruction_fusion(mra=mra, carved=carved)
        for plane, (grey, painted) in slices.items():
            artifacts.append(write_picture(workdir, f"reconstruction_mra_{plane}.png", grey))
            artifacts.append(write_picture(workdir, f"reconstruction_fusion_{plane}.png", painted))
        report["reconstruction_3d"] = {
            "method": "space carving: MRA voxels projecting into every view's DSA vessel mask",
            "voxels": int(carved.sum()),
            "mra_vessel_fraction_inside": float((carved & vessel.mask).sum() / vessel.mask.sum()),
            "fusion": fused,
        }
    return artifacts, report
