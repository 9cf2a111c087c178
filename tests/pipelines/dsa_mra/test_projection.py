"""Binary conic projection and ray-cast DRR agree with the contract's projection formula."""

import numpy as np
import pytest
import SimpleITK as sitk

from worker.imaging.carm import make_geometry, project_points, rigid_matrix
from worker.pipelines.dsa_mra.projection import binary_projection, footprint_half_extent, ray_cast
from worker.pipelines.dsa_mra.vessel_model import VesselModel

GEOMETRY = make_geometry(source_detector_mm=1000.0, pixel_spacing_mm=(0.5, 0.5), shape=(120, 140))


def _pose() -> np.ndarray:
    pose = rigid_matrix(params=[0, 0, 0, 10, -20, 30], center=np.zeros(3))
    pose[:3, 3] = [3.0, -2.0, 800.0]
    return pose


def test_single_point_footprint_is_centred_and_sized():
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 500.0]
    vessel = VesselModel(
        points_mm=np.array([[0.0, 0.0, 0.0]]), voxel_size_mm=np.array([1.0, 1.0, 1.0]), membership=np.ones(1)
    )
    image = binary_projection(vessel=vessel, geometry=GEOMETRY, transform=pose)
    rows, cols = np.nonzero(image)
    # 1 mm voxel at 500 mm with SID 1000 and 0.5 mm pixels: 4 px wide, centred on the principal point (69.5, 59.5)
    assert cols.min() == 68 and cols.max() == 71 and rows.min() == 58 and rows.max() == 61


def test_projection_covers_the_projected_points():
    rng = np.random.default_rng(4)
    points = rng.uniform(-15, 15, (300, 3))
    vessel = VesselModel(points_mm=points, voxel_size_mm=np.array([0.6, 0.6, 0.6]), membership=np.ones(300))
    image = binary_projection(vessel=vessel, geometry=GEOMETRY, transform=_pose())
    pixels = np.round(project_points(points_mm=points, geometry=GEOMETRY, transform=_pose())).astype(int)
    assert image[pixels[:, 1], pixels[:, 0]].all()
    assert image.sum() < 300 * 9  # footprints stay about one voxel wide (≈ 1.5 px)


def test_footprint_grows_with_rotation_of_a_voxel():
    flat = footprint_half_extent(voxel_size_mm=np.ones(3), transform=np.eye(4))
    turned = footprint_half_extent(
        voxel_size_mm=np.ones(3), transform=rigid_matrix(params=[0, 0, 0, 0, 0, 45], center=np.zeros(3))
    )
    np.testing.assert_allclose(flat, [0.5, 0.5, 0.5])
    np.testing.assert_allclose(turned[:2], [np.sqrt(0.5)] * 2)


def test_ray_cast_of_a_bright_cube_matches_its_projection():
    array = np.zeros((40, 40, 40), np.float32)
    array[15:25, 15:25, 15:25] = 1.0
    volume = sitk.GetImageFromArray(array)
    volume.SetSpacing((1.0, 1.0, 1.0))
    volume.SetOrigin((-19.5, -19.5, -19.5))
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 800.0]
    integral, mip = ray_cast(volume=volume, geometry=GEOMETRY, transform=pose, step_mm=0.25)
    centre = np.round(project_points(points_mm=np.zeros((1, 3)), geometry=GEOMETRY, transform=pose)[0]).astype(int)
    assert integral[centre[1], centre[0]] == pytest.approx(10.0, abs=0.6)  # a 10 mm path through the cube
    assert mip[centre[1], centre[0]] == pytest.approx(1.0)
    corner = project_points(points_mm=np.array([[-19.0, -19.0, 0.0]]), geometry=GEOMETRY, transform=pose)[0]
    assert integral[int(corner[1]), int(corner[0])] == 0.0
    half, _ = ray_cast(volume=volume, geometry=GEOMETRY, transform=pose, step_mm=0.25, stride=2)
    assert half.shape == (60, 70)
    np.testing.assert_allclose(half.sum() * 4, integral.sum(), rtol=0.05)


def test_ray_cast_rejects_bad_step():
    volume = sitk.Image([4, 4, 4], sitk.sitkFloat32)
    with pytest.raises(ValueError, match="got 0"):
        ray_cast(volume=volume, geometry=GEOMETRY, transform=np.eye(4), step_mm=0)
