"""Fig. 8's fused slices: a known reconstructed voxel lands on its radiological display pixel in every plane."""

import numpy as np
import pytest
import SimpleITK as sitk

from worker.imaging.fusion import orthogonal_slices
from worker.pipelines.dsa_mra.reconstruction_fusion import ALPHA, COLOUR, densest_slices, reconstruction_fusion

SIZE = (20, 16, 12)  # ITK (i, j, k)


def _mra(direction=(1, 0, 0, 0, 1, 0, 0, 0, 1)) -> sitk.Image:
    values = np.random.default_rng(5).uniform(0.0, 100.0, size=SIZE[::-1])
    image = sitk.GetImageFromArray(values)
    image.SetSpacing((0.8, 0.8, 0.8))
    image.SetDirection(direction)
    return image


def _expected_pixels(voxel, flipped_x: bool) -> dict[str, tuple[int, int]]:
    """(row, column) of voxel (i, j, k) in each display plane, written out from the conventions: axial seen
    from the feet (rows A→P, columns R→L), coronal from the front (rows S→I, columns R→L), sagittal from the
    left (rows S→I, columns A→P). With identity direction i runs R→L, j A→P, k I→S; a flipped x runs L→R."""
    i, j, k = voxel
    nx, _, nz = SIZE
    column_x = nx - 1 - i if flipped_x else i
    return {"axial": (j, column_x), "coronal": (nz - 1 - k, column_x), "sagittal": (nz - 1 - k, j)}


@pytest.mark.parametrize("flipped_x", [False, True])
def test_a_known_voxel_lands_on_its_display_pixel_in_all_three_planes(flipped_x):
    mra = _mra((-1, 0, 0, 0, 1, 0, 0, 0, 1) if flipped_x else (1, 0, 0, 0, 1, 0, 0, 0, 1))
    voxel = (3, 11, 8)  # ITK (i, j, k), off every centre
    carved = np.zeros(SIZE[::-1], dtype=bool)
    carved[voxel[2], voxel[1], voxel[0]] = True
    slices, report = reconstruction_fusion(mra=mra, carved=carved)
    assert report["centre_index_ijk"] == list(voxel)
    assert report["slices"] == {"axial": 8, "coronal": 11, "sagittal": 3}
    expected = _expected_pixels(voxel, flipped_x)
    for plane, (grey, fused) in slices.items():
        changed = np.argwhere(np.any(fused != grey, axis=2))
        assert changed.tolist() == [list(expected[plane])], plane
        row, column = expected[plane]
        painted = np.rint(grey[row, column] * (1 - ALPHA) + np.array(COLOUR) * ALPHA)
        assert fused[row, column].tolist() == painted.tolist()


def test_the_grey_slices_are_the_slices_endpoints_orientation():
    mra = _mra()
    carved = np.zeros(SIZE[::-1], dtype=bool)
    carved[4, 5, 6] = True
    slices, report = reconstruction_fusion(mra=mra, carved=carved)
    reference = orthogonal_slices(mra, center_index=(6, 5, 4))
    low, high = report["mra_window"]
    for plane, (grey, _) in slices.items():
        expected = np.rint(np.clip((reference[plane] - low) * 255.0 / (high - low), 0, 255))
        np.testing.assert_array_equal(grey[..., 0], expected)


def test_densest_slices_pick_the_slices_with_the_most_reconstruction():
    carved = np.zeros(SIZE[::-1], dtype=bool)
    carved[2, 3, :] = True  # a line along x at k = 2, j = 3
    carved[7, 9, 14] = True
    assert densest_slices(carved) == (14, 3, 2)  # sagittal i = 14 holds one voxel of the line and the single one
    assert densest_slices(np.zeros(SIZE[::-1], dtype=bool)) == (9, 7, 5)
    with pytest.raises(ValueError, match="3D"):
        densest_slices(np.zeros((4, 4), dtype=bool))


def test_a_reconstruction_off_the_mra_grid_is_refused():
    with pytest.raises(ValueError, match="array shape"):
        reconstruction_fusion(mra=_mra(), carved=np.zeros((3, 3, 3), dtype=bool))
