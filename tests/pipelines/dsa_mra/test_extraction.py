"""3D extraction from the MIP selection and fuzzy reconstruction of a straight tube."""

import numpy as np
import pytest
import SimpleITK as sitk

from worker.pipelines.dsa_mra.extraction import ExtractionSettings, extract_vessel, footprint
from worker.pipelines.dsa_mra.mip import VoxelGrid, maximum_intensity_projection
from worker.pipelines.dsa_mra.reconstruction import ReconstructionSettings, reconstruct_vessel
from worker.pipelines.dsa_mra.region_growing import GrowthSettings, contrast_image, grow_region


def _tube_volume():
    rng = np.random.default_rng(11)
    shape = (24, 26, 30)
    z, y, x = np.mgrid[: shape[0], : shape[1], : shape[2]]
    tube = ((z - 14) ** 2 + (y - 9) ** 2 <= 4) & (x >= 3) & (x <= 26)
    blob = (z - 5) ** 2 + (y - 20) ** 2 + (x - 15) ** 2 <= 9
    volume = rng.normal(100.0, 5.0, size=shape)
    volume[tube] += 200.0
    volume[blob] += 200.0
    return volume, tube


def test_extraction_and_reconstruction_recover_a_straight_tube():
    volume, tube = _tube_volume()
    mip = maximum_intensity_projection(volume=volume, axis=0)
    growth = GrowthSettings(background_window_mm=11)
    region = grow_region(
        contrast=contrast_image(image=mip.image, pixel_mm=1.0, settings=growth),
        seeds_rc=np.array([[9, 15]]),
        settings=growth,
        field="f",
    )
    assert region.mask[9, 3:27].all()
    assert not region.mask[20, 15]  # the blob is not selected
    extraction = extract_vessel(volume=volume, mip=mip, selection=region.mask, settings=ExtractionSettings())
    assert np.all(extraction.ray_maxima[:, 0] >= 12) and np.all(extraction.ray_maxima[:, 0] <= 16)
    dice = 2 * (extraction.mask & tube).sum() / (extraction.mask.sum() + tube.sum())
    assert dice > 0.9
    assert not extraction.mask[5, 20, 15]

    image = sitk.GetImageFromArray(volume)
    image.SetSpacing((0.7, 0.8, 0.9))
    image.SetOrigin((-5.0, 12.0, 40.0))
    grid = VoxelGrid.from_image(image)
    domain = footprint(mip=mip, selection=region.mask, shape=volume.shape, margin_px=1)
    result = reconstruct_vessel(
        volume=volume, grid=grid, seeds=extraction.mask, domain=domain, settings=ReconstructionSettings()
    )
    dice = 2 * (result.mask & tube).sum() / (result.mask.sum() + tube.sum())
    assert dice > 0.9
    first = tuple(int(i) for i in np.argwhere(result.mask)[0][::-1])
    np.testing.assert_allclose(result.model.points_mm[0], image.TransformIndexToPhysicalPoint(first))
    np.testing.assert_array_equal(result.model.voxel_size_mm, [0.7, 0.8, 0.9])
    assert result.model.membership.min() >= 0.5


def test_extraction_refuses_bad_settings():
    volume, _ = _tube_volume()
    mip = maximum_intensity_projection(volume=volume, axis=0)
    with pytest.raises(ValueError, match="connectivity"):
        extract_vessel(volume=volume, mip=mip, selection=mip.image > 250, settings=ExtractionSettings(connectivity=8))
    with pytest.raises(ValueError, match="non-empty"):
        extract_vessel(volume=volume, mip=mip, selection=np.zeros(mip.image.shape, bool), settings=ExtractionSettings())


def test_reconstruction_stays_within_wall_voxels_of_the_core_where_the_vessel_touches_bright_tissue():
    """A tube lying on a slab of bright tissue (a skin shell, say) under the same MIP pixels: the
    slab is connected to the tube and bright enough to pass, so only the wall limit keeps it out."""
    rng = np.random.default_rng(5)
    shape = (20, 16, 24)
    z, y, x = np.mgrid[: shape[0], : shape[1], : shape[2]]
    tube = ((z - 8) ** 2 + (y - 8) ** 2 <= 4) & (x >= 2) & (x <= 21)
    slab = (z >= 11) & (z <= 17) & (np.abs(y - 8) <= 2) & (x >= 2) & (x <= 21) & ~tube
    volume = rng.normal(100.0, 12.0, size=shape)
    volume[tube] = 300.0 + rng.normal(0.0, 12.0, tube.sum())
    volume[slab] = 255.0 + rng.normal(0.0, 12.0, slab.sum())
    grid = VoxelGrid.from_image(sitk.GetImageFromArray(volume))
    seeds = tube & ((z - 8) ** 2 + (y - 8) ** 2 <= 1)  # the extracted core
    domain = np.ones(shape, dtype=bool)
    loose = reconstruct_vessel(
        volume=volume, grid=grid, seeds=seeds, domain=domain, settings=ReconstructionSettings(wall_voxels=50)
    )
    assert loose.mask[slab].mean() > 0.5  # the slab leaks in without a limit
    kept = reconstruct_vessel(volume=volume, grid=grid, seeds=seeds, domain=domain, settings=ReconstructionSettings())
    assert kept.mask[slab & (z >= 12)].sum() == 0 and kept.mask[tube].mean() > 0.9
    core_only = reconstruct_vessel(
        volume=volume, grid=grid, seeds=seeds, domain=domain, settings=ReconstructionSettings(wall_voxels=0)
    )
    np.testing.assert_array_equal(core_only.mask, seeds)
    with pytest.raises(ValueError, match="wall_voxels"):
        reconstruct_vessel(
            volume=volume, grid=grid, seeds=seeds, domain=domain, settings=ReconstructionSettings(wall_voxels=-1)
        )
