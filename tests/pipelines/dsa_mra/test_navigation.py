"""Epipolar geometry, DLT triangulation, ray-maximum navigation and space carving on exact geometry."""

import numpy as np
import pytest

from worker.imaging.carm import make_geometry, pose_from_positioner, project_points, projection_matrix
from worker.pipelines.dsa_mra.mip import VoxelGrid
from worker.pipelines.dsa_mra.navigation import (
    epipolar_line,
    fundamental_matrix,
    ray_maximum,
    space_carving,
    triangulate,
)

CENTRE = np.array([5.0, -10.0, 20.0])
GEOMETRY = make_geometry(source_detector_mm=1000.0, pixel_spacing_mm=(0.3, 0.3), shape=(400, 400))


def _pose(primary, secondary):
    return pose_from_positioner(
        primary_deg=primary, secondary_deg=secondary, source_patient_mm=750.0, isocenter_lps=CENTRE
    )


def _grid(shape=(20, 24, 28), spacing=1.0):
    size = np.asarray(shape[::-1], dtype=np.float64)
    origin = CENTRE - (size - 1) / 2.0 * spacing
    return VoxelGrid(shape=shape, origin=origin, spacing=np.full(3, spacing), direction=np.eye(3))


def test_epipolar_line_passes_through_the_true_correspondence():
    poses = [_pose(10.0, 5.0), _pose(80.0, -10.0)]
    p1, p2 = (projection_matrix(geometry=GEOMETRY, transform=t) for t in poses)
    fundamental = fundamental_matrix(projection_1=p1, projection_2=p2)
    rng = np.random.default_rng(0)
    points = CENTRE + rng.uniform(-30, 30, size=(6, 3))
    x1 = project_points(points_mm=points, geometry=GEOMETRY, transform=poses[0])
    x2 = project_points(points_mm=points, geometry=GEOMETRY, transform=poses[1])
    for a, b in zip(x1, x2, strict=True):
        line = epipolar_line(fundamental=fundamental, pixel=a)
        assert abs(line @ np.r_[b, 1.0]) < 1e-6  # pixels: the line is normalised
        assert abs(line @ np.r_[b + [0.0, 5.0], 1.0]) > 0.5  # a wrong pixel is off the line


def test_triangulation_of_a_known_point_is_exact():
    poses = [_pose(0.0, 0.0), _pose(90.0, 0.0), _pose(45.0, 20.0)]
    projections = [projection_matrix(geometry=GEOMETRY, transform=t) for t in poses]
    point = CENTRE + np.array([12.0, -7.5, 3.25])
    pixels = np.array([project_points(points_mm=point[None], geometry=GEOMETRY, transform=t)[0] for t in poses])
    np.testing.assert_allclose(triangulate(projections=projections[:2], pixels=pixels[:2]), point, atol=1e-6)
    np.testing.assert_allclose(triangulate(projections=projections, pixels=pixels), point, atol=1e-6)
    with pytest.raises(ValueError, match="at least 2 views"):
        triangulate(projections=projections[:1], pixels=pixels[:1])


def test_ray_maximum_finds_the_bright_voxel_on_the_ray():
    grid = _grid()
    volume = np.zeros(grid.shape)
    index = np.array([7, 15, 9])
    volume[tuple(index)] = 10.0
    point = grid.index_to_lps(index[None])[0]
    pose = _pose(30.0, 10.0)
    pixel = project_points(points_mm=point[None], geometry=GEOMETRY, transform=pose)[0]
    found, value = ray_maximum(pixel=pixel, geometry=GEOMETRY, transform=pose, volume=volume, grid=grid, step_mm=0.1)
    assert np.linalg.norm(found - point) < 0.1
    assert value > 9.0
    with pytest.raises(ValueError, match="does not cross"):
        ray_maximum(pixel=[0.0, 0.0], geometry=GEOMETRY, transform=pose, volume=volume, grid=grid, step_mm=0.5)


def test_space_carving_keeps_the_object_seen_by_every_view():
    grid = _grid(shape=(30, 30, 30))
    truth = np.zeros(grid.shape, dtype=bool)
    truth[10:20, 14:16, 12:18] = True
    poses = [_pose(0.0, 0.0), _pose(90.0, 0.0), _pose(0.0, 89.0)]
    masks = []
    for pose in poses:
        mask = np.zeros(GEOMETRY.shape, dtype=bool)
        pixels = np.rint(
            project_points(points_mm=grid.index_to_lps(np.argwhere(truth)), geometry=GEOMETRY, transform=pose)
        ).astype(int)
        mask[pixels[:, 1], pixels[:, 0]] = True
        masks.append(mask)
    carved = space_carving(masks=masks, geometries=[GEOMETRY] * 3, transforms=poses, grid=grid)
    assert carved[truth].all()
    assert carved.sum() < 1.2 * truth.sum()
    assert (
        space_carving(masks=masks[:1], geometries=[GEOMETRY], transforms=poses[:1], grid=grid).sum() > 2 * truth.sum()
    )
