"""Scaling, binarisation and hole filling on hand-checkable arrays."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.binarisation import binarise, otsu_255, rescale_255
from worker.pipelines.pet_ct.hole_filling import fill_holes, fill_holes_array
from worker.pipelines.pet_ct.scaling import apply_scale, header_from_true, resample_into, working_grid


def _image(arr: np.ndarray, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)) -> sitk.Image:
    img = sitk.GetImageFromArray(arr)
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    return img


def test_rescale_maps_min_and_max_to_0_and_255() -> None:
    out = rescale_255(np.array([-1000.0, -500.0, 0.0]))
    np.testing.assert_allclose(out, [0.0, 127.5, 255.0])
    np.testing.assert_array_equal(rescale_255(np.full(4, 7.0)), np.zeros(4))


def test_binarise_is_strictly_above_the_threshold_on_the_rescaled_range() -> None:
    arr = np.zeros((1, 1, 6), dtype=np.float32)
    arr[0, 0, :] = [0, 10, 18, 19, 100, 255]  # already on 0..255, so the rescale is the identity
    out = binarise(image=_image(arr), threshold=18, which="ct")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(out.mask)[0, 0], [0, 0, 0, 1, 1, 1])
    assert out.threshold == 18.0
    assert out.foreground_fraction == pytest.approx(0.5)


def test_otsu_splits_two_populations() -> None:
    values = np.concatenate([np.full(100, 20.0), np.full(100, 200.0)])
    assert 20.0 < otsu_255(values) <= 200.0
    arr = values.reshape(1, 10, 20).astype(np.float32)
    out = binarise(image=_image(arr), threshold="auto", which="pet")
    assert sitk.GetArrayFromImage(out.mask).sum() == 100


def test_empty_mask_is_a_pipeline_error_naming_the_threshold() -> None:
    arr = np.arange(27, dtype=np.float32).reshape(3, 3, 3)
    with pytest.raises(PipelineError) as err:
        binarise(image=_image(arr), threshold=255, which="pet")
    assert err.value.code == "empty-mask"
    assert err.value.field == "params.thresholds"
    assert "PET threshold 255.0" in err.value.detail


def test_full_mask_is_a_pipeline_error() -> None:
    arr = np.full((10, 10, 10), 100.0, dtype=np.float32)
    arr[0, 0, 0] = 0.0  # only the darkest voxel stays background
    with pytest.raises(PipelineError) as err:
        binarise(image=_image(arr), threshold=0, which="ct")
    assert err.value.code == "full-mask"
    assert err.value.field == "params.thresholds"
    assert "CT threshold 0.0" in err.value.detail


def test_fill_holes_fills_an_enclosed_cavity_in_3d() -> None:
    mask = np.zeros((7, 7, 7), dtype=bool)
    mask[1:6, 1:6, 1:6] = True
    mask[2:5, 2:5, 2:5] = False  # hollow cube
    filled = fill_holes_array(mask)
    assert filled[1:6, 1:6, 1:6].all()
    assert filled.sum() == 125


def test_fill_holes_closes_a_tube_open_at_the_z_edges_slice_by_slice() -> None:
    mask = np.zeros((5, 9, 9), dtype=bool)
    mask[:, 2:7, 2:7] = True
    mask[:, 3:6, 3:6] = False  # a square tube through the whole volume: not a 3D hole
    from scipy import ndimage

    assert ndimage.binary_fill_holes(mask).sum() == mask.sum()
    filled = fill_holes_array(mask)
    assert filled[:, 2:7, 2:7].all()
    assert filled.sum() == 5 * 25


def test_fill_holes_equals_scipys_3d_then_slice_wise_fill_on_random_masks() -> None:
    from scipy import ndimage

    in_slice = np.zeros((3, 3, 3), dtype=bool)
    in_slice[1] = ndimage.generate_binary_structure(2, 1)
    rng = np.random.default_rng(5)
    for density in (0.3, 0.5, 0.7):
        mask = rng.random((12, 15, 14)) < density
        expected = ndimage.binary_fill_holes(ndimage.binary_fill_holes(mask), structure=in_slice)
        np.testing.assert_array_equal(fill_holes_array(mask), expected)


def test_fill_holes_keeps_geometry() -> None:
    mask = _image(np.ones((3, 4, 5), dtype=np.uint8), spacing=(0.5, 0.6, 0.7), origin=(1.0, 2.0, 3.0))
    out = fill_holes(mask=mask)
    assert out.GetSpacing() == pytest.approx((0.5, 0.6, 0.7))
    assert out.GetOrigin() == pytest.approx((1.0, 2.0, 3.0))


def test_scale_multiplies_header_spacing_and_keeps_the_centre() -> None:
    img = _image(np.zeros((10, 20, 30), dtype=np.float32), spacing=(1.0, 1.0, 2.0), origin=(5.0, -3.0, 7.0))
    centre = np.array(img.TransformContinuousIndexToPhysicalPoint((14.5, 9.5, 4.5)))
    out = apply_scale(image=img, scale=(1 / 3.4, 1 / 3.4, 0.5))
    assert out.GetSpacing() == pytest.approx((1 / 3.4, 1 / 3.4, 1.0))
    np.testing.assert_allclose(out.TransformContinuousIndexToPhysicalPoint((14.5, 9.5, 4.5)), centre, atol=1e-9)
    # header_from_true maps a corrected (true) point back to the header's space
    m = header_from_true(image=img, scale=(1 / 3.4, 1 / 3.4, 0.5))
    idx = (3.0, 4.0, 5.0)
    q_true = np.array(out.TransformContinuousIndexToPhysicalPoint(idx))
    q_header = np.array(img.TransformContinuousIndexToPhysicalPoint(idx))
    np.testing.assert_allclose(m[:3, :3] @ q_true + m[:3, 3], q_header, atol=1e-9)
    with pytest.raises(ValueError, match="positive"):
        apply_scale(image=img, scale=(1.0, 0.0, 1.0))


def test_working_grid_block_averages_by_integer_factors() -> None:
    arr = np.zeros((4, 6, 6), dtype=np.float32)
    arr[:, :, :3] = 3.0
    img = _image(arr, spacing=(0.1, 0.1, 0.2))
    out = working_grid(image=img, spacing_mm=0.3)
    assert out.GetSize() == (2, 2, 4)  # factors 3, 3, round(1.5) = 2
    np.testing.assert_allclose(sitk.GetArrayFromImage(out)[..., 0], 3.0)
    np.testing.assert_allclose(sitk.GetArrayFromImage(out)[..., 1], 0.0)


def test_resample_into_follows_the_translation() -> None:
    arr = np.zeros((20, 20, 20), dtype=np.float32)
    arr[10, 10, 10] = 1.0
    moving = _image(arr)
    reference = _image(np.zeros((20, 20, 20), dtype=np.float32))
    out = sitk.GetArrayFromImage(resample_into(moving=moving, reference=reference, translation_mm=(3.0, 0.0, -2.0)))
    # reference point p samples moving at p + t: the peak at x=10, z=10 appears at x=7, z=12
    assert np.unravel_index(np.argmax(out), out.shape) == (12, 10, 7)


def test_resample_into_fills_outside_the_moving_fov_with_its_minimum() -> None:
    moving = _image(np.full((6, 6, 6), 7.0, dtype=np.float32))
    moving[2, 2, 2] = 9.0
    reference = _image(np.zeros((6, 6, 10), dtype=np.float32))
    out = sitk.GetArrayFromImage(resample_into(moving=moving, reference=reference, translation_mm=(-3.0, 0.0, 0.0)))
    assert np.all(out[:, :, :3] == 7.0)  # x < 3 maps to x − 3 < −0.5: outside, the minimum
    assert out.min() >= 7.0  # the spline's undershoot inside is clamped there too
