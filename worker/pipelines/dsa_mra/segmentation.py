"""Stages ``geometry`` to ``fuzzy`` of the dsa-mra job: everything the registration needs from the inputs.

``geometry`` (:mod:`views`), ``mip`` (along the MRA axis closest to view 0's direction),
``segment_mra`` (region growing on the MIP), ``segment_dsa`` (region growing on every DSA after
polarity normalisation), ``extract`` (3D extraction, the paper's Fig. 2) and ``fuzzy`` (the
fuzzy-connectedness reconstruction of the MRA vessel).

*Automatic seeds*: without ``mra_seed`` the MRA seed is the brightest voxel of the
Gaussian-smoothed MRA, without ``dsa_seed`` the DSA seed the brightest pixel of the smoothed
background-subtracted vessel-positive DSA (:func:`region_growing.automatic_seed`); the summary
says ``auto_seed: true``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from worker.imaging.carm import view_direction_in_volume
from worker.pipelines.base import PipelineInput, Progress
from worker.pipelines.dsa_mra.extraction import Extraction, extract_vessel, footprint
from worker.pipelines.dsa_mra.mip import Mip, VoxelGrid, closest_axis, maximum_intensity_projection
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.reconstruction import Reconstruction, reconstruct_vessel
from worker.pipelines.dsa_mra.region_growing import (
    Contrast,
    GrowthSettings,
    Region,
    automatic_seed,
    contrast_image,
    grow_region,
    vessel_positive,
)
from worker.pipelines.dsa_mra.views import DsaView, object_pixel_mm, prepare_views
from worker.pipelines.errors import PipelineError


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
    region = grow_region(
        contrast=contrast, seeds_rc=pixels, settings=growth, field="params.mra_seed", seed_labels=labels
    )
    return region, seeds_mm, params.mra_seed is None


def segment_dsa(
    *, view: DsaView, index: int, grid: VoxelGrid, params: DsaMraParams, growth: GrowthSettings
) -> DsaSegment:
    """Region growing on view ``index`` after polarity normalisation, from its seeds or an automatic one."""
    positive = vessel_positive(image=view.image, polarity=params.dsa_polarity)
    pixel_mm = object_pixel_mm(view, grid)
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
        projection=True,
        seed_labels=labels,
    )
    return DsaSegment(region=region, contrast=contrast, seeds_uv=seeds_uv, auto=auto, pixel_mm=pixel_mm)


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
        mra_region, mra_seeds_mm, mra_auto = _segment_mra(
            volume=volume, grid=grid, mip=mip, params=params, growth=growth
        )
    with progress.stage("segment_dsa", 0.12):
        segments = [segment_dsa(view=v, index=i, grid=grid, params=params, growth=growth) for i, v in enumerate(views)]
    with progress.stage("extract", 0.16):
        extraction = extract_vessel(volume=volume, mip=mip, selection=mra_region.mask, settings=extraction_settings)
    with progress.stage("fuzzy", 0.2):
        domain = footprint(
            mip=mip, selection=mra_region.mask, shape=volume.shape, margin_px=extraction_settings.footprint_margin_px
        )
        try:
            vessel = reconstruct_vessel(
                volume=volume,
                grid=grid,
                seeds=extraction.mask,
                domain=domain,
                settings=params.reconstruction.reconstruction(),
            )
        except ValueError as error:
            detail = f"the MRA vessel reconstruction is empty: {error}"
            raise PipelineError("empty-vessel", detail, field="params.reconstruction") from error
    return Segmentation(
        grid=grid,
        volume=volume,
        views=views,
        mip=mip,
        axis=axis,
        mra_region=mra_region,
        mra_seeds_mm=mra_seeds_mm,
        mra_auto=mra_auto,
        segments=segments,
        extraction=extraction,
        vessel=vessel,
    )
