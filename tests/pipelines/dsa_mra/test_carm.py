"""C-arm geometry: K, projection, rays, re-projection distance, rigid poses, positioner poses."""

import numpy as np
import pytest

from worker.imaging.carm import (
    CArmGeometry,
    invert_rigid,
    make_geometry,
    pixel_rays,
    pose_from_positioner,
    project_points,
    projection_matrix,
    reprojection_distances,
    rigid_matrix,
    view_direction_in_volume,
)


def _geometry() -> CArmGeometry:
    return make_geometry(source_detector_mm=1000.0, pixel_spacing_mm=(0.3, 0.35), shape=(480, 512))


def _pose(rng: np.random.Generator) -> np.ndarray:
    transform = rigid_matrix(params=rng.uniform(-30, 30, 6), center=np.zeros(3))
    transform[:3, 3] += [5.0, -8.0, 700.0]
    return transform


def test_intrinsics_and_default_principal_point():
    geometry = _geometry()
    assert geometry.principal_point_px == (255.5, 239.5)
    np.testing.assert_allclose(geometry.intrinsics(), [[1000 / 0.3, 0, 255.5], [0, 1000 / 0.35, 239.5], [0, 0, 1]])


def test_projection_matches_contract_formula_and_matrix():
    rng = np.random.default_rng(1)
    geometry, transform = _geometry(), _pose(rng)
    points = rng.uniform(-60, 60, (20, 3))
    pixels = project_points(points_mm=points, geometry=geometry, transform=transform)
    carm = points @ transform[:3, :3].T + transform[:3, 3]
    np.testing.assert_allclose(pixels[:, 0], 255.5 + 1000 * carm[:, 0] / (carm[:, 2] * 0.3))
    np.testing.assert_allclose(pixels[:, 1], 239.5 + 1000 * carm[:, 1] / (carm[:, 2] * 0.35))
    homogeneous = (
        np.column_stack((points, np.ones(len(points)))) @ projection_matrix(geometry=geometry, transform=transform).T
    )
    np.testing.assert_allclose(homogeneous[:, :2] / homogeneous[:, 2:], pixels, rtol=1e-12)


def test_point_behind_source_has_no_projection():
    geometry = _geometry()
    pixels = project_points(
        points_mm=np.array([[0.0, 0.0, -10.0], [1.0, 1.0, 500.0]]), geometry=geometry, transform=np.eye(4)
    )
    assert np.all(np.isnan(pixels[0])) and np.all(np.isfinite(pixels[1]))


def test_true_pose_reproduces_marker_pixels_and_zero_reprojection_distance():
    rng = np.random.default_rng(2)
    geometry, transform = _geometry(), _pose(rng)
    markers = rng.uniform(-50, 50, (8, 3))
    pixels = project_points(points_mm=markers, geometry=geometry, transform=transform)
    distances = reprojection_distances(points_mm=markers, pixels=pixels, geometry=geometry, transform=transform)
    np.testing.assert_allclose(distances, 0.0, atol=1e-9)


def test_reprojection_distance_of_known_offset():
    geometry = _geometry()
    # a point on the central ray moved 3 mm sideways is 3 mm from the central ray
    distances = reprojection_distances(
        points_mm=np.array([[3.0, 0.0, 600.0], [0.0, -4.0, 200.0]]),
        pixels=np.array(geometry.principal_point_px)[None].repeat(2, axis=0),
        geometry=geometry,
        transform=np.eye(4),
    )
    np.testing.assert_allclose(distances, [3.0, 4.0])


def test_pixel_rays_pass_through_detector_pixels():
    geometry = _geometry()
    pixels = np.array([[0.0, 0.0], [511.0, 479.0], [100.0, 300.0]])
    rays = pixel_rays(pixels=pixels, geometry=geometry)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    on_detector = rays * (1000.0 / rays[:, 2:])
    back = project_points(points_mm=on_detector, geometry=geometry, transform=np.eye(4))
    np.testing.assert_allclose(back, pixels, atol=1e-9)


def test_rigid_matrix_composes_and_inverts():
    rng = np.random.default_rng(3)
    centre = np.array([10.0, -5.0, 700.0])
    a = rigid_matrix(params=rng.uniform(-20, 20, 6), center=centre)
    np.testing.assert_allclose(a[:3, :3] @ a[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(invert_rigid(a) @ a, np.eye(4), atol=1e-12)
    # the centre only moves by the translation
    params = rng.uniform(-20, 20, 6)
    moved = rigid_matrix(params=params, center=centre)
    np.testing.assert_allclose((moved @ np.r_[centre, 1])[:3], centre + params[:3], atol=1e-9)
    # rotations about one axis compose additively
    r1 = rigid_matrix(params=[0, 0, 0, 0, 0, 10], center=centre)
    r2 = rigid_matrix(params=[0, 0, 0, 0, 0, 25], center=centre)
    np.testing.assert_allclose(r1 @ r2, rigid_matrix(params=[0, 0, 0, 0, 0, 35], center=centre), atol=1e-12)
    # θ is a right-handed rotation about x: y goes to z
    rx = rigid_matrix(params=[0, 0, 0, 90, 0, 0], center=np.zeros(3))
    np.testing.assert_allclose(rx[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # translation after rotation: p' = R (p - c) + c + t
    turn = rigid_matrix(params=[1, 2, 3, 0, 90, 0], center=centre)
    np.testing.assert_allclose((turn @ np.r_[centre + [1, 0, 0], 1])[:3], centre + [1, 2, 3] + [0, 0, -1], atol=1e-12)


def test_rigid_matrix_rejects_bad_params():
    with pytest.raises(ValueError, match="got"):
        rigid_matrix(params=[1, 2, 3], center=np.zeros(3))


def test_geometry_validation():
    with pytest.raises(ValueError, match="got -1"):
        CArmGeometry(source_detector_mm=-1, pixel_spacing_mm=(0.3, 0.3), principal_point_px=(1, 1), shape=(4, 4))


def test_positioner_pose_conventions():
    iso = np.array([5.0, -20.0, 30.0])
    ap = pose_from_positioner(primary_deg=0, secondary_deg=0, source_patient_mm=750, isocenter_lps=iso)
    np.testing.assert_allclose(view_direction_in_volume(ap), [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose((ap @ np.r_[iso, 1])[:3], [0, 0, 750], atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(ap[:3, :3]), 1.0)
    lao = pose_from_positioner(primary_deg=90, secondary_deg=0, source_patient_mm=750, isocenter_lps=iso)
    np.testing.assert_allclose(view_direction_in_volume(lao), [1, 0, 0], atol=1e-12)
    cranial = pose_from_positioner(primary_deg=30, secondary_deg=90, source_patient_mm=750, isocenter_lps=iso)
    np.testing.assert_allclose(view_direction_in_volume(cranial), [0, 0, 1], atol=1e-12)
    oblique = pose_from_positioner(primary_deg=-30, secondary_deg=20, source_patient_mm=750, isocenter_lps=iso)
    a, b = np.deg2rad(-30), np.deg2rad(20)
    np.testing.assert_allclose(
        view_direction_in_volume(oblique), [np.cos(b) * np.sin(a), -np.cos(b) * np.cos(a), np.sin(b)], atol=1e-12
    )
    np.testing.assert_allclose(oblique[:3, :3] @ oblique[:3, :3].T, np.eye(3), atol=1e-12)
