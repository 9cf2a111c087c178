"""mi-3d on count-limited realistic phantoms, and the failure modes found on realistic data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from tests.phantoms.pet_ct import as_input
from tests.phantoms.pet_ct_realistic import REALISTIC_SIZES, realistic_phantom
from worker.imaging.elastix import run_elastix
from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.mi_settings import MiSettings, parameter_map
from worker.pipelines.pet_ct.mutual_information import register
from worker.pipelines.pet_ct.params import PetCtParams
from worker.pipelines.pet_ct.sampling import object_box, overlapping_component, sampler_for

SMALL = REALISTIC_SIZES["small"]


def _register(case, tmp_path: Path, **params):
    p = PetCtParams(fov_offset_mm=case.fov_offset_mm, **params)
    return register(
        fixed=as_input(case.ct, modality="CT"),
        moving=as_input(case.pet, modality="PT"),
        params=p,
        progress=lambda stage, fraction: None,
        workdir=tmp_path,
    )


def _errors(case, matrix: np.ndarray) -> np.ndarray:
    mapped = case.points_fixed_mm @ matrix[:3, :3].T + matrix[:3, 3]
    return np.linalg.norm(mapped - case.points_moving_mm, axis=1)


def _mask(shape_zyx, *boxes) -> sitk.Image:
    arr = np.zeros(shape_zyx, dtype=np.uint8)
    for z, y, x in boxes:
        arr[z, y, x] = 1
    image = sitk.GetImageFromArray(arr)
    image.SetSpacing((0.5, 0.5, 0.5))
    return image


def test_the_ct_object_is_the_component_under_the_pet_not_the_largest() -> None:
    body = (slice(4, 12), slice(4, 10), slice(4, 10))
    table = (slice(0, 16), slice(12, 16), slice(0, 16))  # larger than the body, not touching it
    ct = _mask((16, 16, 16), body, table)
    pet = _mask((16, 16, 16), (slice(5, 11), slice(5, 9), slice(5, 9)))
    chosen = sitk.GetArrayViewFromImage(overlapping_component(ct, pet))
    assert chosen[8, 7, 7] == 1 and chosen[14, 14, 8] == 0 and chosen.sum() == 8 * 6 * 6
    # no overlap at all (a pre-alignment that missed): the largest component
    away = _mask((16, 16, 16), (slice(0, 2), slice(0, 2), slice(14, 16)))
    assert sitk.GetArrayViewFromImage(overlapping_component(ct, away))[14, 14, 8] == 1


def test_the_box_holds_the_mask_plus_the_margin_in_x_y_z_order() -> None:
    mask = _mask((20, 16, 12), (slice(8, 10), slice(5, 7), slice(2, 4)))  # z 8–9, y 5–6, x 2–3
    index, size = object_box(mask, margin_mm=1.0)  # 2 voxels of 0.5 mm
    assert index == [0, 3, 6] and size == [6, 6, 6]
    assert object_box(_mask((4, 4, 4)), margin_mm=1.0) == ([0, 0, 0], [4, 4, 4])


def test_mi_3d_with_a_table_larger_than_the_object(tmp_path: Path) -> None:
    # a thick table 1 mm below the body outweighs the object: the largest CT component is the
    # table, which used to become the "CT object" (box, sampling region and masks around it)
    case = realistic_phantom(**SMALL, rng=np.random.default_rng(11), table_thickness_mm=14.0, table_gap_mm=1.0)
    result = _register(case, tmp_path)
    assert _errors(case, result.matrix).max() <= 0.3  # mm; measured 0.15 (CT voxel 0.52 mm)
    box = result.report["steps"][-1]["params"]["box_voxels"]
    assert box["size"][0] < case.ct.GetSize()[0]  # the table spans the field of view in x; the box does not


@pytest.mark.parametrize("seed", [3, 4])
def test_mi_3d_on_a_count_limited_pet(tmp_path: Path, seed: int) -> None:
    # Poisson PET (15–40 counts), 1.35 mm slices, table, flipped storage and 60–160 mm bed offset drawn per seed
    case = realistic_phantom(**SMALL, rng=np.random.default_rng(seed))
    result = _register(case, tmp_path)
    assert _errors(case, result.matrix).max() <= 0.25  # mm; measured 0.056 and 0.071 (CT voxel 0.52 mm)


def _disc_band(radius_px: int, size_px: int) -> tuple[sitk.Image, sitk.Image]:
    """A filled disc (float, 1 mm pixels) and the 1.5 mm band around its edge (0/1 uint8)."""
    yy, xx = np.mgrid[:size_px, :size_px] - (size_px - 1) / 2
    r = np.hypot(xx, yy)
    disc = sitk.GetImageFromArray((r <= radius_px).astype(np.float32))
    band = sitk.GetImageFromArray((np.abs(r - radius_px) <= 1.5).astype(np.uint8))
    return disc, band


def test_a_thin_band_around_a_large_object_samples_among_its_voxels(tmp_path: Path) -> None:
    # the band around a head-sized surface fills ~2 % of its box: elastix's RandomCoordinate sampler
    # stopped with "Could not find enough image samples" (mi-slice on the real-anatomy pair)
    disc, thin = _disc_band(radius_px=180, size_px=400)
    assert sampler_for(thin) == "RandomSparseMask"
    assert sampler_for(_disc_band(radius_px=12, size_px=40)[1]) == "RandomCoordinate"
    assert sampler_for(None) == "RandomCoordinate"
    pmap = parameter_map(
        dimension=2, transform="rigid", metric="mi", settings=MiSettings(), shrink=(1,), iterations=(5,), samples=5000
    )
    with pytest.raises(PipelineError, match="enough image samples"):
        run_elastix(fixed=disc, moving=disc, parameter_maps=[pmap], output_dir=tmp_path / "coordinate", fixed_mask=thin)
    pmap["ImageSampler"] = sampler_for(thin)
    run = run_elastix(fixed=disc, moving=disc, parameter_maps=[pmap], output_dir=tmp_path / "sparse", fixed_mask=thin)
    assert len(run.metric_values[0][0]) == 5
