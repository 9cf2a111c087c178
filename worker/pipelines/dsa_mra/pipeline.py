"""The ``dsa-mra`` pipeline: register DSA views to an MRA through a reconstructed reference vessel.

Stages (``progress.stage``): ``geometry`` (DSA frames, intrinsics, initial poses), ``mip``,
``segment_mra`` (region growing on the MIP), ``segment_dsa`` (region growing on every DSA),
``extract`` (3D extraction, the paper's Fig. 2), ``fuzzy`` (fuzzy-connectedness reconstruction),
``register`` (HSA over the rigid pose, :func:`registration.register`), ``evaluate`` (the Table 1
protocol, when ``params.evaluation``), ``render`` (virtual DSA, overlays, navigation, 3D
reconstruction from ≥ 3 views, ``report.json``).

Choices where the contract is silent:

- *Frame of a multi-frame DSA*: ``params.frame`` or the frame of maximum opacification — the frame
  whose vessel-positive image (negated for dark vessels) has the largest 99.5th percentile above
  its median, i.e. the most contrast-filled vessel pixels above the background.
- *Initial pose without* ``params.initial_transform``: :func:`carm.pose_from_positioner` from the
  DICOM positioner angles and DistanceSourceToPatient, the isocentre at the MRA volume centre.
  With several views, view k's pose relative to view 0 is ``initial_k · initial_0⁻¹``; one rigid
  pose of the MRA is optimised and the views keep their mutual geometry.
- *Automatic seeds*: the MRA seed is the brightest voxel of the Gaussian-smoothed MRA, the DSA seed
  the brightest pixel of the smoothed background-subtracted vessel-positive DSA
  (:func:`region_growing.automatic_seed`); the summary says ``auto_seed: true``.
- *Two registration passes* (``segmentation.refine_selection``, default on): after the first
  registration every DSA selection is re-grown around the registered projection of the MRA vessel
  (:func:`region_growing.refine_to_projection`) and the pose is refined over the finest blur
  level and the BFGS polish (``SELECTION_PASS_LEVELS``); the refined pose is kept only when its
  eq. (1) energy on the re-grown selections is lower than the first pose's; the report lists the
  passes kept and that decision.
- *Evaluation* (``params.evaluation``, needs ``params.markers``): A's Table 1 protocol
  (:func:`evaluation.evaluate`) from this job's registered pose as the gold standard, on the final
  DSA selections, one registration pass per start; ``evaluation_plot.png`` is its Fig. 5 plot.
- *One annealing picture*: the views share one optimised pose, so ``annealing.png`` shows the
  HSA history of the job (all passes), not one picture per view.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

from worker.imaging.carm import (
    CArmGeometry,
    make_geometry,
    pose_from_positioner,
    project_points,
    projection_matrix,
    view_direction_in_volume,
)
from worker.imaging.fusion import write_png
from worker.pipelines.base import Artifact, PipelineInput, PipelineResult, Progress
from worker.pipelines.errors import PipelineError
from worker.pipelines.dsa_mra.extraction import Extraction, extract_vessel, footprint
from worker.pipelines.dsa_mra.energy import binary_energy
from worker.pipelines.dsa_mra.evaluation import evaluate, evaluation_plot
from worker.pipelines.dsa_mra.metrics import marker_report
from worker.pipelines.dsa_mra.mip import Mip, VoxelGrid, closest_axis, maximum_intensity_projection
from worker.pipelines.dsa_mra.multiview import relative_poses
from worker.pipelines.dsa_mra.navigation import epipolar_line, fundamental_matrix, ray_maximum, space_carving, triangulate
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.projection import binary_projection
from worker.pipelines.dsa_mra.reconstruction import Reconstruction, reconstruct_vessel
from worker.pipelines.dsa_mra.region_growing import (
    Contrast,
    GrowthSettings,
    Region,
    automatic_seed,
    contrast_image,
    grow_region,
    refine_to_projection,
    vessel_positive,
)
from worker.pipelines.dsa_mra.registration import Registration, View, register
from worker.pipelines.dsa_mra.virtual_dsa import annealing_plot, contour_overlay, transparency_overlay, virtual_dsa

PNG = "image/png"
SELECTION = (40, 220, 40)  # green: the region-grown selection (DSA mask, MIP selection)
PROJECTION = (255, 40, 40)  # red: the registered projection of the reconstructed MRA vessel
OPACIFICATION_PERCENTILE = 99.5
# HSA levels (the finest of ``sigmas_px``) of the second pass on the re-grown selections, before its
# polish. Measured after the job's own segmentation (4 trees × 3 starts at Table 1 levels 1 and 4,
# 512² view, 2-core machine shared with another benchmark): the three finest levels 0.453 mm mean
# RMS / 0.98 s per registration, two 0.399 mm / 1.03 s, one 0.383 mm / 0.90 s (5 trees: 0.391 mm /
# 0.84 s); all 100 % success. The first pass' polish stays at 60 iterations (20 gave 0.49 mm,
# none 0.59 mm), as does the second's (30 gave 0.407 mm on the 5 trees, 15 gave 0.571 mm).
SELECTION_PASS_LEVELS = 1


@dataclass(frozen=True)
class DsaView:
    """One DSA view ready for segmentation: the chosen frame (H, W) float, its geometry, initial pose."""

    image: np.ndarray
    frame: int
    geometry: CArmGeometry
    initial_transform: np.ndarray


@dataclass(frozen=True)
class DsaSegment:
    """A view's vessel selection: the grown ``region`` and its ``contrast`` image, the seeds
    ``[u, v]`` as given or chosen, whether they were chosen automatically, and the pixel size at
    the object (mm)."""

    region: Region
    contrast: Contrast
    seeds_uv: np.ndarray
    auto: bool
    pixel_mm: float


def _check_count(name: str, value: list | None, n_views: int) -> None:
    if value is not None and len(value) != n_views:
        detail = f"{name} needs one entry per DSA view ({n_views}), got {len(value)}"
        raise PipelineError("invalid-parameter", detail, field=name)


def opacified_frame(*, frames: np.ndarray, polarity: str) -> int:
    """Index of the frame (``frames``: (n, H, W)) with the most vessel contrast: the largest
    99.5th percentile of the vessel-positive frame above its median."""
    scores = []
    for frame in frames:
        positive = vessel_positive(image=frame, polarity=polarity)
        scores.append(float(np.percentile(positive, OPACIFICATION_PERCENTILE) - np.median(positive)))
    return int(np.argmax(scores))


def _dsa_frame(dsa: PipelineInput, index: int, params: DsaMraParams) -> tuple[np.ndarray, int]:
    array = sitk.GetArrayFromImage(dsa.image).astype(np.float64)
    if array.ndim == 2:
        return array, 0
    if array.ndim != 3 or (dsa.meta.number_of_frames <= 1 and array.shape[0] != 1):
        detail = f"DSA view {index} must be a 2D image or a multi-frame stack, got an image of shape {array.shape}"
        raise PipelineError("invalid-input", detail, field=f"inputs.dsa[{index}]")
    requested = params.frame[index] if isinstance(params.frame, list) else params.frame
    if requested is None:
        chosen = opacified_frame(frames=array, polarity=params.dsa_polarity)
        return array[chosen], chosen
    if requested >= array.shape[0]:
        detail = f"frame {requested} does not exist: DSA view {index} has {array.shape[0]} frames"
        raise PipelineError("invalid-parameter", detail, field="params.frame")
    return array[requested], int(requested)


def _geometry(dsa: PipelineInput, index: int, shape: tuple[int, int], params: DsaMraParams) -> CArmGeometry:
    if params.geometry is not None:
        given = params.geometry[index]
        return make_geometry(
            source_detector_mm=given.source_detector_mm,
            pixel_spacing_mm=given.pixel_spacing_mm,
            shape=shape,
            principal_point_px=given.principal_point_px,
        )
    tags = dsa.meta.carm
    missing = []
    if tags is None or tags.source_detector_mm is None:
        missing.append("DistanceSourceToDetector (0018,1110)")
    if tags is None or tags.imager_pixel_spacing is None:
        missing.append("ImagerPixelSpacing (0018,1164)")
    if missing:
        detail = f"DSA view {index} lacks {' and '.join(missing)}: give params.geometry[{index}]"
        raise PipelineError("missing-geometry", detail, field="params.geometry")
    dv, du = tags.imager_pixel_spacing
    try:
        return make_geometry(source_detector_mm=tags.source_detector_mm, pixel_spacing_mm=(du, dv), shape=shape)
    except ValueError as error:
        detail = f"DSA view {index} has unusable geometry tags ({error}): give params.geometry[{index}]"
        raise PipelineError("missing-geometry", detail, field="params.geometry") from error


def _initial_pose(dsa: PipelineInput, index: int, grid: VoxelGrid, params: DsaMraParams) -> np.ndarray:
    if params.initial_transform is not None:
        return np.asarray(params.initial_transform[index], dtype=np.float64)
    tags = dsa.meta.carm
    needed = {
        "PositionerPrimaryAngle (0018,1510)": None if tags is None else tags.primary_angle_deg,
        "PositionerSecondaryAngle (0018,1511)": None if tags is None else tags.secondary_angle_deg,
        "DistanceSourceToPatient (0018,1111)": None if tags is None else tags.source_patient_mm,
    }
    missing = [name for name, value in needed.items() if value is None]
    if missing:
        detail = f"DSA view {index} lacks {', '.join(missing)} for the initial pose: give params.initial_transform"
        raise PipelineError("missing-geometry", detail, field="params.initial_transform")
    try:
        return pose_from_positioner(
            primary_deg=tags.primary_angle_deg,
            secondary_deg=tags.secondary_angle_deg,
            source_patient_mm=tags.source_patient_mm,
            isocenter_lps=grid.center_lps(),
        )
    except ValueError as error:
        detail = f"DSA view {index} has unusable positioner tags ({error}): give params.initial_transform"
        raise PipelineError("missing-geometry", detail, field="params.initial_transform") from error


def prepare_views(*, dsa: list[PipelineInput], grid: VoxelGrid, params: DsaMraParams) -> list[DsaView]:
    """Frames, geometries and initial poses of every DSA view (``PipelineError`` on missing geometry)."""
    n_views = len(dsa)
    for name in ("geometry", "initial_transform", "dsa_seed"):
        _check_count(f"params.{name}", getattr(params, name), n_views)
    if isinstance(params.frame, list):
        _check_count("params.frame", params.frame, n_views)
    if params.markers is not None:
        _check_count("params.markers.dsa_px", params.markers.dsa_px, n_views)
    if params.evaluation is not None and params.markers is None:
        detail = "evaluation measures marker re-projection distances: give params.markers"
        raise PipelineError("invalid-parameter", detail, field="params.evaluation")
    if params.navigation is not None and params.navigation.match_px is not None and n_views < 2:
        detail = f"navigation.match_px pairs view 0 with view 1, but there is {n_views} DSA view"
        raise PipelineError("invalid-parameter", detail, field="params.navigation.match_px")
    views = []
    for index, item in enumerate(dsa):
        image, frame = _dsa_frame(item, index, params)
        geometry = _geometry(item, index, image.shape, params)
        views.append(DsaView(image=image, frame=frame, geometry=geometry, initial_transform=_initial_pose(item, index, grid, params)))
    return views


def _object_pixel_mm(view: DsaView, grid: VoxelGrid) -> float:
    """Detector pixel size at the MRA volume centre's depth (mm): du · z / SID."""
    depth = float(view.initial_transform[2, :3] @ grid.center_lps() + view.initial_transform[2, 3])
    if depth <= 0:
        detail = f"the MRA volume centre is behind the X-ray source (depth {depth:.1f} mm) in the initial pose"
        raise PipelineError("invalid-parameter", detail, field="params.initial_transform")
    return view.geometry.pixel_spacing_mm[0] * depth / view.geometry.source_detector_mm


def _segment_mra(
    *, volume: np.ndarray, grid: VoxelGrid, mip: Mip, params: DsaMraParams, growth: GrowthSettings
) -> tuple[Region, np.ndarray, bool]:
    """The MIP selection, the MRA seeds used (LPS mm) and whether they were chosen automatically."""
    seeds_mm = params.mra_seeds()
    pixel_mm = float(np.delete(grid.spacing[::-1], mip.axis).mean())
    contrast = contrast_image(image=mip.image, pixel_mm=pixel_mm, settings=growth)
    if seeds_mm is None:
        index = np.asarray(automatic_seed(image=volume, pixel_mm=grid.spacing[::-1], settings=growth))
        seeds_mm = grid.index_to_lps(index[None])
        labels = [f"{seeds_mm[0].round(2).tolist()} (LPS mm, chosen automatically: give params.mra_seed)"]
    else:
        index = grid.lps_to_index(seeds_mm)
        outside = ~np.all((index > -0.5) & (index < np.asarray(grid.shape) - 0.5), axis=1)
        if outside.any():
            detail = f"mra_seed {seeds_mm[np.argmax(outside)].tolist()} (LPS mm) lies outside the MRA volume"
            raise PipelineError("seed-outside-vessel", detail, field="params.mra_seed")
        labels = [f"{s.tolist()} (LPS mm)" for s in seeds_mm]
    pixels = mip.pixel_of_index(grid.lps_to_index(seeds_mm))
    region = grow_region(contrast=contrast, seeds_rc=pixels, settings=growth, field="params.mra_seed", seed_labels=labels)
    return region, seeds_mm, params.mra_seed is None


def _segment_dsa(
    *, view: DsaView, index: int, grid: VoxelGrid, params: DsaMraParams, growth: GrowthSettings
) -> DsaSegment:
    """Region growing on view ``index`` after polarity normalisation, from its seeds or an automatic one."""
    positive = vessel_positive(image=view.image, polarity=params.dsa_polarity)
    pixel_mm = _object_pixel_mm(view, grid)
    contrast = contrast_image(image=positive, pixel_mm=pixel_mm, settings=growth)
    seeds_uv = params.dsa_seeds(index)
    auto = seeds_uv is None
    if auto:
        row, col = automatic_seed(image=contrast.image, pixel_mm=pixel_mm, settings=growth)
        seeds_uv = np.array([[col, row]], dtype=np.float64)
    note = f" (chosen automatically: give params.dsa_seed[{index}])" if auto else ""
    labels = [f"[u, v] {s.tolist()}{note}" for s in seeds_uv]
    region = grow_region(
        contrast=contrast,
        seeds_rc=seeds_uv[:, ::-1],
        settings=growth,
        field=f"params.dsa_seed[{index}]",
        edge_margin_mm=growth.dsa_edge_margin_mm,
        seed_labels=labels,
    )
    return DsaSegment(region=region, contrast=contrast, seeds_uv=seeds_uv, auto=auto, pixel_mm=pixel_mm)


def _navigation(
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
    return {"points": points, "line_format": "[a, b, c]: a·u + b·v + c = 0, a² + b² = 1 (pixels); one line per view 1, 2, …"}


def _write_png(workdir: Path, name: str, picture: np.ndarray) -> Artifact:
    return Artifact(name=name, path=write_png(workdir / name, picture), media_type=PNG)


def _render(
    *, workdir: Path, mra: sitk.Image, grid: VoxelGrid, views: list[DsaView],
    masks: list[np.ndarray], transforms: list[np.ndarray], vessel: Reconstruction, mip_image: np.ndarray,
    mra_region: Region, passes: list[Registration],
) -> tuple[list[Artifact], dict[str, Any]]:
    """Pictures of every view, the MIP selection, the annealing history and, with ≥ 3 views, the
    space-carved 3D reconstruction; returns the artifacts and what the report says about them."""
    artifacts = []
    for index, (view, transform, mask) in enumerate(zip(views, transforms, masks, strict=True)):
        virtual = virtual_dsa(mra=mra, geometry=view.geometry, transform=transform, step_mm=float(grid.spacing.min()))
        projected = binary_projection(vessel=vessel.model, geometry=view.geometry, transform=transform)
        artifacts.append(_write_png(workdir, f"virtual_dsa_overlay_{index}.png", transparency_overlay(dsa=view.image, virtual=virtual)))
        contours = contour_overlay(image=view.image, masks=[mask, projected], colours=[SELECTION, PROJECTION])
        artifacts.append(_write_png(workdir, f"vessel_contour_{index}.png", contours))
        artifacts.append(_write_png(workdir, f"dsa_mask_{index}.png", mask.astype(np.uint8) * 255))
    selection = contour_overlay(image=mip_image, masks=[mra_region.mask], colours=[SELECTION])
    artifacts.append(_write_png(workdir, "mip_selection.png", selection))
    annealing = annealing_plot(histories=[r.history for r in passes], path=workdir / "annealing.png")
    artifacts.append(Artifact(name="annealing.png", path=annealing, media_type=PNG))
    report: dict[str, Any] = {}
    if len(views) >= 3:
        carved = space_carving(masks=masks, geometries=[v.geometry for v in views], transforms=transforms, grid=grid)
        image = sitk.GetImageFromArray(carved.astype(np.uint8))
        image.CopyInformation(mra)
        path = workdir / "reconstruction_3d.nii.gz"
        sitk.WriteImage(image, str(path))
        artifacts.append(Artifact(name="reconstruction_3d.nii.gz", path=path, media_type="application/gzip"))
        report["reconstruction_3d"] = {
            "method": "space carving: MRA voxels projecting into every view's DSA vessel mask",
            "voxels": int(carved.sum()),
            "mra_vessel_fraction_inside": float((carved & vessel.mask).sum() / vessel.mask.sum()),
        }
    return artifacts, report


def _view_summary(
    view: DsaView, transform: np.ndarray, segment: DsaSegment, mask: np.ndarray, energy: int, seeds_mm: np.ndarray, mra_auto: bool
) -> dict[str, Any]:
    return {
        "transform": transform.tolist(),
        "projection_matrix": projection_matrix(geometry=view.geometry, transform=transform).tolist(),
        "energy": int(energy),
        "seed_mra": seeds_mm.tolist(),
        "seed_dsa": segment.seeds_uv.tolist(),
        "seed_dsa_snapped": segment.region.seeds[:, ::-1].tolist(),
        "auto_seed": bool(segment.auto or mra_auto),
        "auto_seed_mra": bool(mra_auto),
        "auto_seed_dsa": bool(segment.auto),
        "frame": view.frame,
        "dsa_mask_pixels": int(mask.sum()),
        "dsa_mask_pixels_first_selection": int(segment.region.mask.sum()),
        "object_pixel_mm": segment.pixel_mm,
    }


def register_selections(
    *, vessel: Reconstruction, views: list[DsaView], segments: list[DsaSegment], params: DsaMraParams, progress: Progress,
) -> tuple[list[Registration], list[np.ndarray], dict[str, Any]]:
    """Register the vessel to the DSA selections; with ``refine_selection``, re-grow every selection
    around the registered projection (:func:`region_growing.refine_to_projection`) and refine the
    pose over the ``SELECTION_PASS_LEVELS`` finest blur levels and the polish. The refinement is
    kept only when its pose has a smaller eq. (1) energy on the re-grown selections (summed over the views) than the first
    pass' pose; otherwise the first pass and its selections stand. Returns the passes (the last
    one is the result), the selections it was registered to and what the refinement did. The
    start is ``views[0].initial_transform``."""
    growth = params.segmentation.settings()
    relative = relative_poses(transforms=[v.initial_transform for v in views])
    settings = params.optimizer.settings()
    rng = np.random.default_rng(params.optimizer.random_seed)
    first_masks = [s.region.mask for s in segments]
    span = 0.5 if growth.refine_selection else 0.6

    def one_pass(start: np.ndarray, masks: list[np.ndarray], pass_settings, low: float, high: float) -> Registration:
        return register(
            vessel=vessel.model,
            views=[View(mask=m, geometry=v.geometry, relative_pose=r) for m, v, r in zip(masks, views, relative, strict=True)],
            initial_transform=start,
            settings=pass_settings,
            rng=rng,
            progress=lambda f: progress("register", low + (high - low) * f),
        )

    first = one_pass(views[0].initial_transform, first_masks, settings, 0.25, span)
    if not growth.refine_selection:
        return [first], first_masks, {"applied": False}
    refined = []
    for segment, view, transform, mask in zip(segments, views, first.view_transforms, first_masks, strict=True):
        projection = binary_projection(vessel=vessel.model, geometry=view.geometry, transform=transform)
        grown = refine_to_projection(
            contrast=segment.contrast, projection=projection, seed_level=float(segment.region.levels.min()), settings=growth
        )
        refined.append(grown if grown.any() else mask)
    second = one_pass(first.transform, refined, replace(settings, sigmas_px=settings.sigmas_px[-SELECTION_PASS_LEVELS:]), span, 0.6)
    before = sum(
        binary_energy(vessel=vessel.model, mask=m, geometry=v.geometry, transform=t)
        for m, v, t in zip(refined, views, first.view_transforms, strict=True)
    )
    after = int(sum(second.energies))
    note = {
        "applied": True,
        "accepted": after < before,
        "energy_first_pose": int(before),
        "energy_refined_pose": after,
        "refined_pass_seconds": second.seconds,
    }
    if after < before:
        return [first, second], refined, note
    return [first], first_masks, note


@dataclass(frozen=True)
class Segmentation:
    """Everything the registration needs from the inputs (stages ``geometry`` … ``fuzzy``): the MRA
    ``grid`` and ``volume`` ((z, y, x) float), the prepared DSA ``views``, the MIP and its axis,
    the MIP selection with the MRA seeds used (LPS mm) and whether they were automatic, the DSA
    selections, the 3D extraction and the fuzzy-connectedness ``vessel``."""

    grid: VoxelGrid
    volume: np.ndarray
    views: list[DsaView]
    mip: Mip
    axis: int
    mra_region: Region
    mra_seeds_mm: np.ndarray
    mra_auto: bool
    segments: list[DsaSegment]
    extraction: Extraction
    vessel: Reconstruction


def segment(*, mra: PipelineInput, dsa: list[PipelineInput], params: DsaMraParams, progress: Progress) -> Segmentation:
    """Stages ``geometry`` to ``fuzzy``: DSA frames and poses, MIP, region growing on the MIP and on
    every DSA, 3D extraction and the fuzzy reconstruction of the MRA vessel (``PipelineError`` on
    bad input or an empty selection)."""
    if not dsa:
        raise PipelineError("invalid-input", "at least one DSA view is needed, got none", field="inputs.dsa")
    if mra.image.GetDimension() != 3:
        detail = f"the MRA must be a 3D volume, got dimension {mra.image.GetDimension()}"
        raise PipelineError("invalid-input", detail, field="inputs.mra")
    growth = params.segmentation.settings()
    extraction_settings = params.reconstruction.extraction()
    with progress.stage("geometry", 0.0):
        grid = VoxelGrid.from_image(mra.image)
        volume = sitk.GetArrayFromImage(mra.image).astype(np.float64)
        views = prepare_views(dsa=dsa, grid=grid, params=params)
    with progress.stage("mip", 0.04):
        axis = closest_axis(grid=grid, view_direction_lps=view_direction_in_volume(views[0].initial_transform))
        mip = maximum_intensity_projection(volume=volume, axis=axis)
    with progress.stage("segment_mra", 0.08):
        mra_region, mra_seeds_mm, mra_auto = _segment_mra(volume=volume, grid=grid, mip=mip, params=params, growth=growth)
    with progress.stage("segment_dsa", 0.12):
        segments = [_segment_dsa(view=v, index=i, grid=grid, params=params, growth=growth) for i, v in enumerate(views)]
    with progress.stage("extract", 0.16):
        extraction = extract_vessel(volume=volume, mip=mip, selection=mra_region.mask, settings=extraction_settings)
    with progress.stage("fuzzy", 0.2):
        domain = footprint(mip=mip, selection=mra_region.mask, shape=volume.shape, margin_px=extraction_settings.footprint_margin_px)
        try:
            vessel = reconstruct_vessel(
                volume=volume, grid=grid, seeds=extraction.mask, domain=domain, settings=params.reconstruction.reconstruction()
            )
        except ValueError as error:
            detail = f"the MRA vessel reconstruction is empty: {error}"
            raise PipelineError("empty-vessel", detail, field="params.reconstruction") from error
    return Segmentation(
        grid=grid, volume=volume, views=views, mip=mip, axis=axis, mra_region=mra_region, mra_seeds_mm=mra_seeds_mm,
        mra_auto=mra_auto, segments=segments, extraction=extraction, vessel=vessel,
    )


def run(inputs: dict[str, Any], params: DsaMraParams, progress: Progress, workdir: Path) -> PipelineResult:
    """Register ``inputs["dsa"]`` (list of projection inputs) to ``inputs["mra"]`` (volume); files go to ``workdir``."""
    workdir = Path(workdir)
    mra: PipelineInput = inputs["mra"]
    seg = segment(mra=mra, dsa=list(inputs["dsa"]), params=params, progress=progress)
    grid, volume, views, mip, vessel, segments = seg.grid, seg.volume, seg.views, seg.mip, seg.vessel, seg.segments
    mra_region, mra_seeds_mm, mra_auto = seg.mra_region, seg.mra_seeds_mm, seg.mra_auto
    report: dict[str, Any] = {}
    artifacts: list[Artifact] = []

    with progress.stage("register", 0.25):
        passes, masks, refinement = register_selections(
            vessel=vessel, views=views, segments=segments, params=params, progress=progress
        )
        registration = passes[-1]
        transforms = registration.view_transforms
        if params.markers is not None:
            report["markers"] = marker_report(
                markers_mm=np.asarray(params.markers.mra_mm),
                markers_px=[np.asarray(p) for p in params.markers.dsa_px],
                geometries=[v.geometry for v in views],
                transforms=transforms,
            )
    if params.evaluation is not None:
        with progress.stage("evaluate", 0.6):
            relative = relative_poses(transforms=[v.initial_transform for v in views])
            report["evaluation"] = evaluate(
                vessel=vessel.model,
                views=[View(mask=m, geometry=v.geometry, relative_pose=r) for m, v, r in zip(masks, views, relative, strict=True)],
                gold_transform=registration.transform,
                markers_mm=np.asarray(params.markers.mra_mm),
                markers_px=[np.asarray(p) for p in params.markers.dsa_px],
                center_mm=grid.center_lps(),
                levels=params.evaluation.levels,
                starts=params.evaluation.starts,
                settings=params.optimizer.settings(),
                rng=np.random.default_rng(params.optimizer.random_seed + 1),
                progress=lambda f: progress("evaluate", 0.6 + 0.3 * f),
            )
            report["evaluation"]["gold"] = "the registered pose of this job (its final masks, one registration pass per start)"
            path = workdir / "evaluation_plot.png"
            evaluation_plot(report["evaluation"], path=path)
            artifacts.append(Artifact(name="evaluation_plot.png", path=path, media_type=PNG))
    with progress.stage("render", 0.9):
        pictures, rendered = _render(
            workdir=workdir, mra=mra.image, grid=grid, views=views, masks=masks, transforms=transforms,
            vessel=vessel, mip_image=mip.image, mra_region=mra_region, passes=passes,
        )
        artifacts.extend(pictures)
        report.update(rendered)
        if params.navigation is not None:
            report["navigation"] = _navigation(params=params, views=views, transforms=transforms, volume=volume, grid=grid)

    report.update(
        {
            "stage_seconds": dict(progress.stage_seconds),
            "parameters": {
                "dsa_polarity": params.dsa_polarity,
                "mip_axis": int(seg.axis),
                "segmentation": params.segmentation.settings().to_dict(),
                "mra_thresholds": mra_region.thresholds.tolist(),
                "dsa_thresholds": [s.region.thresholds.tolist() for s in segments],
                "extraction": params.reconstruction.extraction().to_dict(),
                "reconstruction": params.reconstruction.reconstruction().to_dict(),
                "affinity": vessel.affinity.to_dict(),
                "optimizer": registration.settings,
                "random_seed": params.optimizer.random_seed,
            },
            "mra_selection_pixels": int(mra_region.mask.sum()),
            "extracted_voxels": int(seg.extraction.mask.sum()),
            "vessel_voxels": int(vessel.mask.sum()),
            "registration": {
                "passes": [
                    {
                        "params": r.params.tolist(),
                        "center_mm": r.center.tolist(),
                        "smooth_energy": r.smooth_energy,
                        "energies": [int(e) for e in r.energies],
                        "n_evaluations": r.n_evaluations,
                        "seconds": r.seconds,
                        "n_points": r.n_points,
                        "sigmas_px": list(r.settings["sigmas_px"]),
                    }
                    for r in passes
                ],
                "selection_refinement": refinement,
                "params_meaning": "per pass: (tx, ty, tz mm, θ, φ, ψ deg) about center_mm (view-0 C-arm) from the pass's start pose",
            },
        }
    )
    summary = {
        "views": [
            _view_summary(v, t, s, m, e, mra_seeds_mm, mra_auto)
            for v, t, s, m, e in zip(views, transforms, segments, masks, registration.energies, strict=True)
        ],
        "report": report,
    }
    path = workdir / "report.json"
    path.write_text(json.dumps(summary, indent=2))
    artifacts.append(Artifact(name="report.json", path=path, media_type="application/json"))
    progress("done", 1.0)
    return PipelineResult(summary=summary, artifacts=artifacts)
