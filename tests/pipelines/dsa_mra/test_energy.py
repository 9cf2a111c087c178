"""Eq. (1) binary energy and the smooth surrogate: zero/minimal at the truth, growing away, exact gradient."""

import numpy as np
import pytest
from scipy import ndimage

from tests.phantoms.vessels import small_vessel_case, true_vessel_model
from worker.imaging.carm import invert_rigid, rigid_matrix
from worker.kernels.smoothing import soft_residual
from worker.pipelines.dsa_mra.energy import SmoothEnergy, binary_energy, block_mean, blurred_mask, gaussian_weights
from worker.pipelines.dsa_mra.projection import binary_projection


@pytest.fixture(scope="module")
def case():
    return small_vessel_case(rng=np.random.default_rng(11), n_views=2, noise=False)


def _energy(case, model, sigma, views=(0,)):
    reference = case.views[views[0]].transform_true
    centre = (reference @ np.r_[case.volume_centre_mm, 1.0])[:3]
    energy = SmoothEnergy(
        points_mm=model.points_mm,
        weights=model.membership,
        voxel_size_mm=model.voxel_size_mm,
        reference=reference,
        center=centre,
        relative_poses=[case.views[k].transform_true @ invert_rigid(reference) for k in views],
        geometries=[case.views[k].geometry for k in views],
    )
    energy.set_level([blurred_mask(mask=case.views[k].vessel_mask_true, sigma_px=sigma) for k in views])
    return energy, centre


def test_binary_energy_is_zero_at_truth_and_grows_with_perturbation(case):
    model = true_vessel_model(case)
    view = case.views[0]
    mask = binary_projection(vessel=model, geometry=view.geometry, transform=view.transform_true)
    centre = (view.transform_true @ np.r_[case.volume_centre_mm, 1.0])[:3]
    assert binary_energy(vessel=model, mask=mask, geometry=view.geometry, transform=view.transform_true) == 0
    values = [
        binary_energy(
            vessel=model,
            mask=mask,
            geometry=view.geometry,
            transform=rigid_matrix(params=[0, 0, 5 * k, k, -k, k], center=centre) @ view.transform_true,
        )
        for k in (1, 2, 4)
    ]
    assert 0 < values[0] < values[1] < values[2]


def test_binary_energy_checks_shape(case):
    view = case.views[0]
    with pytest.raises(ValueError, match="got"):
        binary_energy(
            vessel=true_vessel_model(case),
            mask=np.zeros((3, 3), bool),
            geometry=view.geometry,
            transform=view.transform_true,
        )


@pytest.mark.parametrize("sigma", [12.0, 3.0, 1.5])
def test_smooth_gradient_matches_finite_differences(case, sigma):
    energy, _ = _energy(case, true_vessel_model(case), sigma, views=(0, 1))
    x = np.array([0.7, -0.4, 6.0, 1.2, -0.8, 1.5])
    _, gradient = energy(x)
    numeric = np.array([(energy(x + h)[0] - energy(x - h)[0]) / 2e-5 for h in np.eye(6) * 1e-5])
    np.testing.assert_allclose(gradient, numeric, rtol=0.05, atol=1e-3 * np.abs(numeric).max())


def test_smooth_energy_is_lowest_near_truth_and_moving_away_is_not_rewarded(case):
    energy, _ = _energy(case, true_vessel_model(case), 3.0)
    at_truth = energy(np.zeros(6))[0]
    for params in (
        [0, 0, 60, 0, 0, 0],
        [0, 0, -60, 0, 0, 0],
        [2, 0, 0, 0, 0, 0],
        [0, 0, 0, 0, 0, 3],
        [0, 0, 0, 4, 0, 0],
    ):
        assert energy(np.array(params, float))[0] > at_truth + 0.01


@pytest.mark.parametrize("ratio", [1, 2, 4])
def test_fused_soft_residual_kernel_matches_the_scipy_formula(ratio):
    rng = np.random.default_rng(ratio)
    target = ndimage.gaussian_filter(rng.uniform(size=(37, 29)), 2.0)
    density = np.where(
        rng.uniform(size=(37 * ratio, 29 * ratio)) < 0.2, rng.uniform(0, 3, (37 * ratio, 29 * ratio)), 0.0
    )
    sigma, kappa, scale = 1.7, 3.0, -0.37
    soft = -np.expm1(-kappa * density)
    blurred = ndimage.gaussian_filter(block_mean(image=soft, factor=ratio), sigma, mode="constant", truncate=3.0)
    residual = target - blurred
    back = ndimage.gaussian_filter(residual, sigma, mode="constant", truncate=3.0)
    back = np.repeat(np.repeat(back, ratio, axis=0), ratio, axis=1) / ratio**2
    field = np.empty_like(density)
    total = soft_residual(
        density,
        ratio,
        kappa,
        target,
        gaussian_weights(sigma=sigma),
        scale,
        field,
        *(np.empty(target.shape) for _ in range(3)),
    )
    np.testing.assert_allclose(total, np.sum(residual**2), rtol=1e-12)
    np.testing.assert_allclose(field, scale * back * (1.0 - soft), rtol=1e-10, atol=1e-15)
