"""MIP along the axis closest to the view direction, argmax depth, voxel ↔ LPS mapping; the conic MIP (virtual DSA)."""

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image

from worker.imaging.carm import make_geometry, pose_from_positioner, project_points
from worker.pipelines.dsa_mra.mip import VoxelGrid, closest_axis, maximum_intensity_projection
from worker.pipelines.dsa_mra.virtual_dsa import (
    VIRTUAL_STRIDE,
    annealing_plot,
    contour_overlay,
    transparency_overlay,
    virtual_dsa,
)


def _image(shape_zyx=(4, 5, 6), spacing=(0.5, 0.8, 1.2), origin=(10.0, -20.0, 30.0), direction=None):
    image = sitk.Image(shape_zyx[::-1], sitk.sitkFloat32)
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    if direction is not None:
        image.SetDirection(direction)
    return image


def test_argmax_and_values_along_each_axis():
    rng = np.random.default_rng(3)
    volume = rng.random((4, 5, 6))
    for axis in range(3):
        mip = maximum_intensity_projection(volume=volume, axis=axis)
        np.testing.assert_array_equal(mip.image, volume.max(axis=axis).astype(np.float32))
        np.testing.assert_array_equal(mip.argmax, volume.argmax(axis=axis))
        pixels = np.argwhere(np.ones(mip.image.shape, dtype=bool))
        voxels = mip.voxel_indices(pixels)
        np.testing.assert_allclose(volume[tuple(voxels.T)], volume.max(axis=axis)[tuple(pixels.T)])
        np.testing.assert_array_equal(mip.pixel_of_index(voxels), pixels)


def test_known_bright_voxel_is_found_at_its_depth():
    volume = np.zeros((8, 9, 10))
    volume[5, 2, 7] = 3.0
    mip = maximum_intensity_projection(volume=volume, axis=0)
    assert mip.image[2, 7] == 3.0
    assert mip.argmax[2, 7] == 5
    np.testing.assert_array_equal(mip.voxel_indices(np.array([[2, 7]])), [[5, 2, 7]])


def test_index_lps_round_trip_matches_sitk():
    c, s = np.cos(0.3), np.sin(0.3)
    image = _image(direction=(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0))
    grid = VoxelGrid.from_image(image)
    index_zyx = np.array([[1, 2, 3], [3, 4, 5], [0, 0, 0]])
    expected = np.array([image.TransformIndexToPhysicalPoint([int(i) for i in idx[::-1]]) for idx in index_zyx])
    np.testing.assert_allclose(grid.index_to_lps(index_zyx), expected, atol=1e-12)
    np.testing.assert_allclose(grid.lps_to_index(expected), index_zyx, atol=1e-12)


def test_closest_axis_follows_direction_cosines():
    grid = VoxelGrid.from_image(_image())
    assert closest_axis(grid=grid, view_direction_lps=np.array([0.0, -1.0, 0.1])) == 1  # LPS y = array axis 1
    assert closest_axis(grid=grid, view_direction_lps=np.array([0.9, 0.1, 0.3])) == 2  # LPS x = array axis 2
    assert closest_axis(grid=grid, view_direction_lps=np.array([0.1, 0.2, -1.0])) == 0
    with pytest.raises(ValueError, match="non-zero"):
        closest_axis(grid=grid, view_direction_lps=np.zeros(3))


def test_virtual_dsa_is_a_conic_mip_and_overlays_keep_the_dsa():
    volume = np.zeros((30, 32, 34), dtype=np.float32)
    volume[18:20, 9:11, 24:26] = 100.0  # a small bright cube off centre
    image = sitk.GetImageFromArray(volume)
    image.SetOrigin((-20.0, 10.0, 5.0))
    grid = VoxelGrid.from_image(image)
    geometry = make_geometry(source_detector_mm=1000.0, pixel_spacing_mm=(0.5, 0.5), shape=(120, 140))
    pose = pose_from_positioner(
        primary_deg=20.0, secondary_deg=10.0, source_patient_mm=700.0, isocenter_lps=grid.center_lps()
    )
    virtual = virtual_dsa(mra=image, geometry=geometry, transform=pose, step_mm=0.25)
    assert virtual.shape == (120, 140)
    cube_centre = grid.index_to_lps(np.array([[18.5, 9.5, 24.5]]))
    u, v = project_points(points_mm=cube_centre, geometry=geometry, transform=pose)[0]
    peak_v, peak_u = np.unravel_index(np.argmax(virtual), virtual.shape)
    tolerance = 2 + VIRTUAL_STRIDE / 2  # one ray per VIRTUAL_STRIDE² pixel block
    assert abs(peak_u - u) <= tolerance and abs(peak_v - v) <= tolerance
    assert virtual.max() > 90.0 and virtual[0, 0] == 0.0

    dsa = np.ones((120, 140))
    overlay = transparency_overlay(dsa=dsa, virtual=virtual)
    assert overlay.shape == (120, 140, 3)
    assert overlay[peak_v, peak_u, 0] > overlay[peak_v, peak_u, 1]  # red where the virtual DSA is bright
    assert np.all(overlay[0, 0] == overlay[0, 0, 0])  # grey elsewhere
    mask = np.zeros((120, 140), dtype=bool)
    mask[40:60, 50:80] = True
    contours = contour_overlay(image=dsa, masks=[mask], colours=[(0, 255, 0)])
    drawn = np.all(contours == (0, 255, 0), axis=2)
    assert drawn.sum() == 2 * (20 + 30) - 4 and not drawn[50, 65]


def test_annealing_plot_is_a_png_and_refuses_an_empty_history(tmp_path):
    path = annealing_plot(histories=[[(0.5, 0.02), (0.3, 0.01)], [(0.2, 0.001)]], path=tmp_path / "a.png")
    with Image.open(path) as picture:
        assert picture.format == "PNG" and picture.size == (700, 400)
    with pytest.raises(ValueError, match="at least one"):
        annealing_plot(histories=[[]], path=tmp_path / "b.png")
