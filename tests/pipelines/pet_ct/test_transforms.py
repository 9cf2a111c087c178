"""4×4 matrices ↔ SimpleITK transforms and .tfm files, and resampling through them."""

import numpy as np
import pytest
import SimpleITK as sitk

from worker.imaging.transforms import apply_matrix, matrix_to_sitk, sitk_to_matrix, write_itk_transform
from worker.pipelines.pet_ct.resample import resample_onto

POINTS = np.random.default_rng(0).uniform(-80.0, 80.0, size=(10, 3))


def _mapped_by(transform: sitk.Transform, points: np.ndarray) -> np.ndarray:
    return np.array([transform.TransformPoint(tuple(point)) for point in points])


def _euler_with_centre() -> sitk.Euler3DTransform:
    return sitk.Euler3DTransform((12.0, -30.0, 45.0), 0.1, -0.2, 0.3, (4.0, -5.0, 6.0))


def _linear_transforms() -> dict[str, sitk.Transform]:
    similarity = sitk.Similarity3DTransform(1.3, (0.0, 0.0, 1.0), 0.4, (1.0, 2.0, 3.0), (10.0, 0.0, -10.0))
    affine = sitk.AffineTransform((1.1, 0.1, 0.0, -0.2, 0.9, 0.05, 0.0, 0.3, 1.2), (5.0, 6.0, 7.0), (20.0, 20.0, 20.0))
    versor = sitk.VersorRigid3DTransform((0.0, 1.0, 0.0), 0.25, (3.0, 0.0, 0.0), (0.0, 50.0, 0.0))
    composite = sitk.CompositeTransform([_euler_with_centre(), sitk.TranslationTransform(3, (1.0, 2.0, 3.0)), affine])
    return {
        "euler-with-centre": _euler_with_centre(),
        "similarity": similarity,
        "affine": affine,
        "versor": versor,
        "composite": composite,
    }


@pytest.mark.parametrize("name", list(_linear_transforms()))
def test_sitk_to_matrix_maps_points_like_the_transform(name):
    transform = _linear_transforms()[name]
    matrix = sitk_to_matrix(transform)
    assert matrix.shape == (4, 4)
    assert np.array_equal(matrix[3], [0.0, 0.0, 0.0, 1.0])
    assert np.max(np.abs(apply_matrix(matrix, POINTS) - _mapped_by(transform, POINTS))) < 1e-9


@pytest.mark.parametrize("name", list(_linear_transforms()))
def test_round_trip_through_sitk_keeps_the_matrix(name):
    matrix = sitk_to_matrix(_linear_transforms()[name])
    back = matrix_to_sitk(matrix)
    assert isinstance(back, sitk.AffineTransform)
    assert np.max(np.abs(sitk_to_matrix(back) - matrix)) < 1e-12
    assert np.max(np.abs(_mapped_by(back, POINTS) - apply_matrix(matrix, POINTS))) < 1e-9


def test_euler_with_centre_has_the_expected_translation():
    transform = _euler_with_centre()
    rotation = np.array(transform.GetMatrix()).reshape(3, 3)
    centre, translation = np.array(transform.GetCenter()), np.array(transform.GetTranslation())
    matrix = sitk_to_matrix(transform)
    assert np.max(np.abs(matrix[:3, :3] - rotation)) < 1e-12
    assert np.max(np.abs(matrix[:3, 3] - (translation + centre - rotation @ centre))) < 1e-9


def test_2d_transform_is_embedded_as_identity_along_z():
    transform = sitk.Euler2DTransform((5.0, 6.0), 0.3, (1.0, 2.0))
    matrix = sitk_to_matrix(transform)
    assert np.array_equal(matrix[2], [0.0, 0.0, 1.0, 0.0])
    assert np.array_equal(matrix[:2, 2], [0.0, 0.0])
    for point in POINTS:
        mapped = apply_matrix(matrix, point[None])[0]
        assert mapped[:2] == pytest.approx(transform.TransformPoint(tuple(point[:2])), abs=1e-9)
        assert mapped[2] == point[2]
    assert sitk_to_matrix(transform, dimension=2).shape == (3, 3)


def test_non_linear_and_oversized_transforms_are_refused():
    with pytest.raises(ValueError, match="linear"):
        sitk_to_matrix(sitk.BSplineTransform(3))
    with pytest.raises(ValueError, match="dimension"):
        sitk_to_matrix(_euler_with_centre(), dimension=2)


def test_write_itk_transform_reads_back_the_same_matrix(tmp_path):
    matrix = sitk_to_matrix(_linear_transforms()["composite"])
    path = write_itk_transform(matrix, tmp_path / "transform.tfm")
    assert np.max(np.abs(sitk_to_matrix(sitk.ReadTransform(str(path))) - matrix)) < 1e-9


@pytest.mark.parametrize(
    "matrix",
    [np.eye(3), np.vstack([np.eye(4)[:3], [0.0, 0.0, 0.1, 1.0]]), np.full((4, 4), np.nan)],
)
def test_malformed_matrices_are_refused(matrix):
    with pytest.raises(ValueError, match="got"):
        matrix_to_sitk(matrix)


def _cube_image(*, spacing=(0.5, 0.5, 1.0), origin=(-10.0, 5.0, 20.0)) -> sitk.Image:
    values = np.zeros((30, 40, 40), dtype=np.float32)  # [k, j, i]
    values[10:16, 14:22, 12:20] = 100.0
    image = sitk.GetImageFromArray(values)
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    return image


def _bright_centroid_mm(image: sitk.Image) -> np.ndarray:
    values = sitk.GetArrayViewFromImage(image)
    index = np.argwhere(values > 50.0)[:, ::-1].mean(axis=0)  # ITK (i, j, k)
    return np.array(image.TransformContinuousIndexToPhysicalPoint(index.tolist()))


def test_identity_resampling_reproduces_the_image():
    image = _cube_image()
    resampled = resample_onto(moving=image, reference=image, matrix=np.eye(4))
    assert resampled.GetPixelID() == sitk.sitkFloat32
    assert resampled.GetSize() == image.GetSize()
    assert np.max(np.abs(sitk.GetArrayViewFromImage(resampled) - sitk.GetArrayViewFromImage(image))) < 1e-3


def test_known_translation_moves_the_cube_by_that_many_mm():
    image = _cube_image()
    matrix = np.eye(4)
    matrix[:3, 3] = [2.0, -1.5, 3.0]  # fixed point p shows moving content at p + t
    resampled = resample_onto(moving=image, reference=image, matrix=matrix)
    shift = _bright_centroid_mm(resampled) - _bright_centroid_mm(image)
    assert shift == pytest.approx([-2.0, 1.5, -3.0], abs=1e-6)


def test_resampling_onto_another_grid_keeps_physical_positions():
    moving = _cube_image(spacing=(1.0, 1.0, 1.0), origin=(-12.0, 3.0, 18.0))
    reference = _cube_image(spacing=(0.5, 0.5, 0.5), origin=(-10.0, 5.0, 20.0))
    resampled = resample_onto(moving=moving, reference=reference, matrix=np.eye(4), interpolator="linear")
    assert resampled.GetSpacing() == reference.GetSpacing()
    assert _bright_centroid_mm(resampled) == pytest.approx(_bright_centroid_mm(moving), abs=0.3)


def test_bspline_overshoot_is_clamped_at_the_moving_minimum_inside_and_zero_outside():
    image = _cube_image() + 5.0  # minimum 5 inside the image
    matrix = np.eye(4)
    matrix[:3, 3] = [0.25, 0.25, 0.5]  # half-voxel shift: off-grid B-spline samples ring at the cube edges
    unclamped = sitk.Resample(image, image, matrix_to_sitk(matrix), sitk.sitkBSpline3, 0.0, sitk.sitkFloat32)
    assert sitk.GetArrayViewFromImage(unclamped).min() < 5.0  # the overshoot this guards against exists
    values = sitk.GetArrayViewFromImage(resample_onto(moving=image, reference=image, matrix=matrix))
    assert values[:-1, :-1, :-1].min() == pytest.approx(5.0)
    shifted_out = np.eye(4)
    shifted_out[0, 3] = 15.0
    outside = sitk.GetArrayViewFromImage(resample_onto(moving=image, reference=image, matrix=shifted_out))
    assert np.all(outside[:, :, -10:] == 0.0)


def test_resample_refuses_unknown_interpolators():
    image = _cube_image()
    with pytest.raises(ValueError, match="interpolator"):
        resample_onto(moving=image, reference=image, matrix=np.eye(4), interpolator="cubic")


def test_bspline_resampling_matches_itk():
    """The numba B-spline path gives ITK's sitkBSpline3 values (clamped inside at the minimum), 0 outside."""
    rng = np.random.default_rng(3)
    moving = sitk.GetImageFromArray(rng.uniform(2.0, 10.0, size=(9, 14, 12)).astype(np.float32))
    moving.SetSpacing((1.5, 1.2, 2.5))
    moving.SetOrigin((-4.0, 3.0, -6.0))
    moving.SetDirection(sitk.Euler3DTransform((0.0, 0.0, 0.0), 0.1, -0.05, 0.2).GetMatrix())
    reference = sitk.Image((37, 29, 23), sitk.sitkFloat32)
    reference.SetSpacing((0.5, 0.7, 1.1))
    reference.SetOrigin((-8.0, -2.0, -9.0))
    matrix = sitk_to_matrix(sitk.Euler3DTransform((3.0, 5.0, 1.0), 0.08, 0.04, -0.1, (1.0, -0.5, 2.0)))
    ours = sitk.GetArrayFromImage(resample_onto(moving=moving, reference=reference, matrix=matrix))
    transform = matrix_to_sitk(matrix)
    itk = sitk.GetArrayFromImage(sitk.Resample(moving, reference, transform, sitk.sitkBSpline3, 0.0, sitk.sitkFloat32))
    ones = sitk.Image(moving.GetSize(), sitk.sitkUInt8) + 1
    ones.CopyInformation(moving)
    inside = (
        sitk.GetArrayViewFromImage(
            sitk.Resample(ones, reference, transform, sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
        )
        > 0
    )
    assert 0.2 < inside.mean() < 0.9  # both the inside and the outside rule are exercised
    np.maximum(itk, sitk.GetArrayViewFromImage(moving).min(), out=itk, where=inside)
    assert np.max(np.abs(ours - itk)) < 1e-5 * 8.0  # 8 = the moving value range
    assert np.all(ours[~inside] == 0.0)
