"""Fusion images: windows, the thesis' alpha blend, checkerboards, display slices, montages, PNGs."""

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image

from worker.imaging.fusion import (
    alpha_blend,
    checkerboard,
    montage,
    orthogonal_slices,
    percentile_window,
    rescale,
    slice_axis,
    to_uint8,
    write_png,
)

FULL = (0.0, 255.0)


def test_alpha_blend_is_grey_ct_blended_with_red_pet():
    ct = np.array([[0.0, 100.0], [200.0, 255.0]])
    pet = np.array([[255.0, 50.0], [0.0, 100.0]])
    rgb = alpha_blend(ct=ct, pet=pet, ct_window=FULL, pet_window=FULL)
    assert rgb.dtype == np.uint8
    assert rgb.shape == (2, 2, 3)
    # R = 0.4·CT + 0.6·PET: 0 + 153, 40 + 30, 80 + 0, 102 + 60.
    assert rgb[..., 0].tolist() == [[153, 70], [80, 162]]
    # G = B = 0.4·CT: a PET-free pixel is grey, never tinted.
    assert rgb[..., 1].tolist() == [[0, 40], [80, 102]]
    assert rgb[..., 2].tolist() == [[0, 40], [80, 102]]


def test_alpha_blend_applies_the_windows_and_custom_alphas():
    ct = np.array([[-1000.0, 0.0, 1000.0, 3000.0]])  # window (−1000, 1000): 0, 127.5, 255, clipped 255
    pet = np.array([[0.0, 2.0, 4.0, 8.0]])  # window (0, 4): 0, 127.5, 255, clipped 255
    rgb = alpha_blend(ct=ct, pet=pet, ct_window=(-1000.0, 1000.0), pet_window=(0.0, 4.0), alpha_ct=0.0, alpha_pet=1.0)
    assert rgb[0, :, 0].tolist() == [0, 128, 255, 255]
    assert rgb[0, :, 1].tolist() == [0, 0, 0, 0]  # alpha_ct = 0: no CT at all


def test_alpha_blend_refuses_bad_inputs():
    with pytest.raises(ValueError, match="alpha_pet"):
        alpha_blend(ct=np.zeros((2, 2)), pet=np.zeros((2, 2)), ct_window=FULL, pet_window=FULL, alpha_pet=1.5)
    with pytest.raises(ValueError, match="same shape"):
        alpha_blend(ct=np.zeros((2, 2)), pet=np.zeros((2, 3)), ct_window=FULL, pet_window=FULL)


def test_percentile_window_and_rescale():
    values = np.arange(1001, dtype=float)
    assert percentile_window(values, percentiles=(0.5, 99.5)) == pytest.approx((5.0, 995.0))
    assert rescale(np.array([0.0, 5.0, 500.0, 995.0, 2000.0]), window=(5.0, 995.0)).tolist() == pytest.approx(
        [0.0, 0.0, 127.5, 255.0, 255.0]
    )
    assert to_uint8(np.array([7.0, 7.0]), window=(7.0, 7.0)).tolist() == [0, 0]
    with pytest.raises(ValueError, match="percentiles"):
        percentile_window(values, percentiles=(60.0, 40.0))


def test_checkerboard_alternates_tiles():
    ct = np.full((8, 8), 10, dtype=np.uint8)
    pet = np.full((8, 8), 200, dtype=np.uint8)
    board = checkerboard(ct=ct, pet=pet, tiles=4)  # 2×2-pixel tiles
    expected = np.kron((np.add.outer(np.arange(4), np.arange(4)) % 2) * 190 + 10, np.ones((2, 2))).astype(np.uint8)
    assert np.array_equal(board, expected)
    assert board[0, 0] == 10 and board[0, 2] == 200 and board[2, 0] == 200 and board[2, 2] == 10


def test_checkerboard_of_rgb_images_and_uneven_sizes():
    ct = np.zeros((5, 7, 3), dtype=np.uint8)
    pet = np.full((5, 7, 3), 255, dtype=np.uint8)
    board = checkerboard(ct=ct, pet=pet, tiles=2)
    assert board.shape == (5, 7, 3)
    assert board[0, 0].tolist() == [0, 0, 0] and board[0, 6].tolist() == [255, 255, 255]
    assert board[4, 0].tolist() == [255, 255, 255] and board[4, 6].tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match="tiles"):
        checkerboard(ct=ct, pet=pet, tiles=0)
    with pytest.raises(ValueError, match="uint8"):
        checkerboard(ct=ct.astype(float), pet=pet.astype(float))


def _indexed_volume(direction=(1, 0, 0, 0, 1, 0, 0, 0, 1), spacing=(1.0, 1.0, 2.0)) -> sitk.Image:
    """Voxel (i, j, k) holds 100·k + 10·j + i, size (4, 5, 6)."""
    k, j, i = np.meshgrid(np.arange(6), np.arange(5), np.arange(4), indexing="ij")
    image = sitk.GetImageFromArray((100 * k + 10 * j + i).astype(np.float32))
    image.SetSpacing(spacing)
    image.SetDirection(direction)
    return image


def test_orthogonal_slices_follow_radiological_conventions():
    slices = orthogonal_slices(_indexed_volume(spacing=(1.0, 1.0, 1.0)), center_index=(1, 2, 3))
    # axial k = 3: rows j (anterior → posterior), columns i (patient right → left).
    assert np.array_equal(slices["axial"], 300 + 10 * np.arange(5)[:, None] + np.arange(4)[None, :])
    # coronal j = 2: rows k from superior (k = 5) down, columns i.
    assert np.array_equal(slices["coronal"], 100 * np.arange(5, -1, -1)[:, None] + 20 + np.arange(4)[None, :])
    # sagittal i = 1: rows k from superior down, columns j (anterior → posterior).
    assert np.array_equal(slices["sagittal"], 100 * np.arange(5, -1, -1)[:, None] + 10 * np.arange(5)[None, :] + 1)


def test_orthogonal_slices_have_square_pixels_for_anisotropic_volumes():
    slices = orthogonal_slices(_indexed_volume(spacing=(1.0, 1.0, 2.0)), center_index=(1, 2, 3))
    assert slices["axial"].shape == (5, 4)
    assert slices["coronal"].shape == (12, 4)  # 6 slices × 2 mm at 1 mm pixels
    assert slices["sagittal"].shape == (12, 5)
    # Bilinear in between: output rows 2 and 3 straddle slice k = 4 (values 420…423).
    assert slices["coronal"][2:4].mean(axis=0) == pytest.approx(420 + np.arange(4))


def test_orthogonal_slices_undo_flipped_and_permuted_axes():
    reference = orthogonal_slices(_indexed_volume(spacing=(1.0, 1.0, 1.0)), center_index=(1, 2, 3))
    values = sitk.GetArrayFromImage(_indexed_volume(spacing=(1.0, 1.0, 1.0)))  # [k, j, i]
    # The same voxels stored with the i axis reversed (it runs along −x) and the j, k axes swapped.
    stored = np.transpose(values[:, :, ::-1], (1, 0, 2))  # new [k', j', i'] = [j, k, 3 − i]
    image = sitk.GetImageFromArray(np.ascontiguousarray(stored))
    image.SetDirection((-1, 0, 0, 0, 0, 1, 0, 1, 0))  # i' → −x, j' → +z, k' → +y
    slices = orthogonal_slices(image, center_index=(3 - 1, 3, 2))
    for plane in ("axial", "coronal", "sagittal"):
        assert np.array_equal(slices[plane], reference[plane])
    assert slice_axis(image, plane="axial") == 1
    assert slice_axis(image, plane="coronal") == 2
    assert slice_axis(image, plane="sagittal") == 0


def test_orthogonal_slices_refuse_an_index_outside_the_volume():
    with pytest.raises(ValueError, match="center_index"):
        orthogonal_slices(_indexed_volume(), center_index=(4, 0, 0))


def test_montage_lays_tiles_out_row_by_row():
    tiles = [np.full((2, 3), value, dtype=np.uint8) for value in (1, 2, 3, 4, 5)]
    grid = montage(tiles, columns=2, gap=1)
    assert grid.shape == (3 * 2 + 2, 2 * 3 + 1)
    assert grid[0, 0] == 1 and grid[0, 4] == 2 and grid[3, 0] == 3 and grid[6, 0] == 5
    assert grid[2, 0] == 0 and grid[0, 3] == 0  # gaps
    assert np.all(grid[6:, 4:] == 0)  # the missing sixth tile
    rgb = montage([np.ones((2, 2, 3), dtype=np.uint8)] * 3, columns=4, gap=0)
    assert rgb.shape == (2, 6, 3)


def test_write_png_round_trips_grey_and_rgb(tmp_path):
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    rgb = np.stack([grey, grey + 1, grey + 2], axis=-1)
    for name, array in (("grey.png", grey), ("rgb.png", rgb)):
        path = write_png(tmp_path / name, array)
        with Image.open(path) as image:
            assert np.array_equal(np.asarray(image), array)
    with pytest.raises(ValueError, match="uint8"):
        write_png(tmp_path / "bad.png", grey.astype(float))
