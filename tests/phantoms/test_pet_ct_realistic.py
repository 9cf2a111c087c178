"""Ground truth of the realistic PET/CT phantoms: geometry, count statistics, CT noise, stored orientation."""

from __future__ import annotations

import numpy as np
import pytest
import SimpleITK as sitk

from tests.phantoms.pet_ct import BODY_RADIUS_MM, SPHERE_A_CENTRE_MM, SPHERE_B_CENTRE_MM
from tests.phantoms.pet_ct_realistic import (
    FLIPPED_DIRECTION,
    RANGES,
    REALISTIC_SIZES,
    draw_parameters,
    expected_counts,
    poisson_counts,
    realistic_phantom,
)

SMALL = REALISTIC_SIZES["small"]
#: A point of chamber C2 (phantom frame, mm) at least 4 mm from every wall and sphere shell.
UNIFORM_WATER_MM = np.array([-5.0, -4.0, 7.0])


def _case(seed: int = 7, **overrides):
    return realistic_phantom(**SMALL, rng=np.random.default_rng(seed), **overrides)


def _mean_near(image: sitk.Image, point_mm: np.ndarray, half_mm: float) -> tuple[float, float]:
    """(mean, std) of the voxels whose centres lie within a cube of half-side ``half_mm`` around ``point_mm`` (LPS)."""
    arr = sitk.GetArrayViewFromImage(image)
    size = image.GetSize()
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in size], indexing="ij"), axis=-1).reshape(-1, 3)
    d = np.asarray(image.GetDirection()).reshape(3, 3) * np.asarray(image.GetSpacing())
    phys = idx @ d.T + np.asarray(image.GetOrigin())
    inside = np.all(np.abs(phys - point_mm) <= half_mm, axis=1)
    values = arr[idx[inside, 2], idx[inside, 1], idx[inside, 0]].astype(np.float64)
    return float(values.mean()), float(values.std())


def test_poisson_counts_have_the_requested_mean_and_variance() -> None:
    for lam in (15.0, 40.0, 0.5):
        counts = poisson_counts(np.full(200_000, lam), np.random.default_rng(1))
        assert counts.dtype == np.float32 and np.all(counts == np.round(counts)) and counts.min() >= 0
        assert counts.mean() == pytest.approx(lam, rel=0.01)
        assert counts.var() == pytest.approx(lam, rel=0.03)  # Poisson: variance = mean
    with pytest.raises(ValueError, match="non-negative"):
        poisson_counts(np.array([-1.0]), np.random.default_rng(0))


def test_expected_counts_are_background_times_activity_plus_the_floor() -> None:
    lam = expected_counts(np.array([0.0, 1.0, 4.0]), background_counts=20.0, randoms_fraction=0.02)
    np.testing.assert_allclose(lam, [0.4, 20.4, 80.4], rtol=1e-6)


def test_drawn_parameters_stay_in_their_ranges_and_vary() -> None:
    draws = [draw_parameters(np.random.default_rng(s)) for s in range(60)]
    for name in ("bed_offset_mm", "background_counts", "psf_fwhm_mm", "ct_noise_hu", "randoms_fraction"):
        values = np.array([d[name] for d in draws])
        lo, hi = RANGES[name]
        assert values.min() >= lo and values.max() <= hi and values.std() > 0.1 * (hi - lo)
    hot = np.array([[d["activity"]["A2"], d["activity"]["B2"]] for d in draws])
    assert hot.min() >= 2.0 and hot.max() <= 6.0
    assert all(abs(a) <= 5.0 for d in draws for a in d["rotation_deg"])
    assert all(abs(t) <= 4.0 for d in draws for t in d["translation_mm"])
    assert {d["ct_flipped"] for d in draws} == {True, False} == {d["pet_flipped"] for d in draws}
    assert RANGES["ct_noise_hu"][0] >= 20.0 and RANGES["background_counts"] == (15.0, 40.0)


def test_cases_are_deterministic_per_seed() -> None:
    a, b, c = _case(3), _case(3), _case(4)
    for img in ("ct", "pet"):
        np.testing.assert_array_equal(
            sitk.GetArrayViewFromImage(getattr(a, img)), sitk.GetArrayViewFromImage(getattr(b, img))
        )
    np.testing.assert_array_equal(a.matrix_true, b.matrix_true)
    assert not np.allclose(a.matrix_true, c.matrix_true)
    assert a.fov_offset_mm == (0.0, 0.0, a.drawn["bed_offset_mm"]) and 60.0 <= a.fov_offset_mm[2] <= 160.0


@pytest.mark.parametrize("image", ["ct", "pet"])
def test_the_flipped_orientation_is_a_real_ras_storage_of_the_same_physical_image(image: str) -> None:
    plain = getattr(_case(5, ct_flipped=False, pet_flipped=False), image)
    flipped = getattr(_case(5, ct_flipped=True, pet_flipped=True), image)
    assert plain.GetDirection() == (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    assert flipped.GetDirection() == FLIPPED_DIRECTION
    np.testing.assert_array_equal(sitk.GetArrayViewFromImage(flipped), sitk.GetArrayViewFromImage(plain)[:, ::-1, ::-1])
    nx, ny, nz = plain.GetSize()
    for i, j, k in ((0, 0, 0), (nx - 1, 3, nz - 1), (5, ny - 2, 1)):
        np.testing.assert_allclose(
            flipped.TransformIndexToPhysicalPoint((i, j, k)),
            plain.TransformIndexToPhysicalPoint((nx - 1 - i, ny - 1 - j, k)),
            atol=1e-9,
        )


@pytest.mark.parametrize("flipped", [False, True])
def test_ct_materials_sit_where_the_geometry_puts_them(flipped: bool) -> None:
    case = _case(11, ct_flipped=flipped, ct_noise_hu=20.0)
    c, d = case.centre_mm, case.drawn
    water, _ = _mean_near(case.ct, c + np.asarray(SPHERE_A_CENTRE_MM), 1.0)  # inside sphere A2
    air, _ = _mean_near(case.ct, c + np.array([0.0, -BODY_RADIUS_MM - 4.0, 0.0]), 1.5)  # anterior of the body
    table_y = c[1] + BODY_RADIUS_MM + d["table_gap_mm"] + d["table_thickness_mm"] / 2
    table, _ = _mean_near(case.ct, np.array([c[0] - 20.0, table_y, c[2]]), 0.3)
    assert abs(water) < 10.0
    assert abs(air + 1000.0) < 15.0
    assert table > -1000.0 + 0.6 * (d["table_hu"] + 1000.0)  # partial volume: rows straddle the table faces


def test_ct_noise_in_uniform_water_is_at_least_20_hu() -> None:
    for seed in (1, 2):
        case = _case(seed)
        mean, std = _mean_near(case.ct, case.centre_mm + UNIFORM_WATER_MM, 2.0)
        assert abs(mean) < 5.0
        assert std >= 20.0 and std == pytest.approx(case.drawn["ct_noise_hu"], rel=0.15)


@pytest.mark.parametrize("flipped", [False, True])
def test_hot_sphere_centroids_in_pet_space_are_the_true_map_of_their_ct_centres(flipped: bool) -> None:
    # a quarter of a PET voxel per axis: a 1 mm error in the truth, or a stored flip that moved voxels, fails
    case = _case(12, pet_flipped=flipped, activity={"C2": 1.0, "A2": 5.0, "B2": 3.0})
    calibration = case.drawn["background_kbq_ml"]  # kBq/ml of C2 (activity 1)
    hot = sitk.Cast(case.pet > 2.0 * calibration, sitk.sitkUInt8)
    components = sitk.RelabelComponent(sitk.ConnectedComponent(hot), sortByObjectSize=True)
    stats = sitk.LabelShapeStatisticsImageFilter()
    stats.Execute(components)
    spacing = np.asarray(case.pet.GetSpacing())
    for label, sphere in ((1, SPHERE_B_CENTRE_MM), (2, SPHERE_A_CENTRE_MM)):  # B2 is the larger sphere
        truth = case.matrix_true @ np.r_[case.centre_mm + np.asarray(sphere), 1.0]
        found = np.asarray(stats.GetCentroid(label))  # physical (LPS mm), the direction applied
        assert np.all(np.abs(found - truth[:3]) <= 0.25 * spacing), (label, found, truth[:3])  # measured ≤ 0.1 mm


def test_pet_background_holds_the_requested_expected_counts() -> None:
    case = _case(8)
    d = case.drawn
    point_pet = case.matrix_true @ np.r_[case.centre_mm + UNIFORM_WATER_MM, 1.0]
    mean, _ = _mean_near(case.pet, point_pet[:3], 2.0)
    counts = mean * d["background_counts"] / d["background_kbq_ml"]
    assert counts == pytest.approx(d["background_counts"] * (1.0 + d["randoms_fraction"]), rel=0.05)
    outside, _ = _mean_near(case.pet, point_pet[:3] + np.array([0.0, -14.0, 0.0]), 2.0)  # air, anterior
    assert outside * d["background_counts"] / d["background_kbq_ml"] == pytest.approx(
        d["background_counts"] * d["randoms_fraction"], rel=0.5
    )


@pytest.mark.slow  # about a minute: the 1 mm head and a 12 M-voxel activity grid
def test_real_anatomy_pair_puts_the_pet_activity_where_the_true_map_sends_the_ct_anatomy() -> None:
    pytest.importorskip("nilearn", reason="the real-anatomy pair needs the bench extra (nilearn's MNI152 template)")
    from tests.phantoms.pet_ct_anatomy import anatomy_case, weighted_moments

    case = anatomy_case(rng=np.random.default_rng(0))
    d = case.drawn
    assert case.ct.GetDirection() == FLIPPED_DIRECTION  # as the template is stored
    assert 60.0 <= case.fov_offset_mm[2] <= 160.0
    ct = sitk.GetArrayViewFromImage(case.ct)
    assert ct.min() == -1024 and ct.max() > 600  # air clipped as stored, the synthetic skull
    # the activity's centroid and covariance survive PSF, voxel box, Poisson noise and the filter: in PET
    # space (the floor removed) the centroid is the true map of the CT-grid activity's, and the covariance
    # R Σ Rᵀ plus the blur kernels' (diagonal, a few mm²) — off-diagonal it tells the rotation apart
    pet = case.pet - d["randoms_fraction"] * d["background_kbq_ml"]
    centroid, covariance = weighted_moments(pet)
    stats = sitk.LabelIntensityStatisticsImageFilter()
    stats.Execute(pet > -1e9, pet)
    np.testing.assert_allclose(centroid, stats.GetCenterOfGravity(1), atol=1e-6)  # the helper agrees with ITK
    mapped = case.matrix_true @ np.r_[np.asarray(d["activity_centroid_mm"]), 1.0]
    np.testing.assert_allclose(centroid, mapped[:3], atol=0.25)  # measured 0.02 mm
    r, sigma_ct = case.matrix_true[:3, :3], np.asarray(d["activity_covariance_mm2"])
    excess = covariance - r @ sigma_ct @ r.T
    off = ~np.eye(3, dtype=bool)
    assert np.abs(excess[off]).max() <= 2.0  # measured 0.6 mm²
    assert np.all((np.diag(excess) >= 0.0) & (np.diag(excess) <= 10.0))  # PSF, filter, box: 3–6 mm²
    assert np.abs((covariance - sigma_ct)[off]).max() > 10.0  # without the rotation it would not match
