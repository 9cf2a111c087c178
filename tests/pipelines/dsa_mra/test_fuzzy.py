"""Fuzzy connectedness: toy tubes, the exact max–min map, affinity estimation."""

import numpy as np
import pytest

from worker.pipelines.dsa_mra.fuzzy_connectedness import AffinityParameters, estimate_affinity, fuzzy_connectedness


def _two_tubes_with_weak_bridge():
    volume = np.zeros((9, 9, 21))
    volume[4, 4, :9] = 1.0  # tube A
    volume[4, 4, 12:] = 1.0  # tube B
    volume[4, 4, 9:12] = 0.35  # weak bridge
    return volume


def _relaxed_reference(volume, seeds, affinity):
    """Max–min connectedness by repeated relaxation until nothing changes (slow, obviously right)."""
    strength = seeds.astype(np.float64)
    m, s, h = affinity.mean, affinity.sigma_feature, affinity.sigma_homogeneity
    while True:
        previous = strength.copy()
        for axis in range(3):
            for shift in (1, -1):
                neighbour = np.roll(volume, shift, axis=axis)
                neighbour_strength = np.roll(strength, shift, axis=axis)
                average = 0.5 * (volume + neighbour)
                feature = np.where(average >= m, 1.0, np.exp(-0.5 * ((average - m) / s) ** 2))
                mu = np.exp(-0.5 * ((volume - neighbour) / h) ** 2) * feature
                edge = [slice(None)] * 3
                edge[axis] = 0 if shift == 1 else -1
                mu[tuple(edge)] = 0.0  # np.roll wraps around: no affinity across the border
                strength = np.maximum(strength, np.minimum(neighbour_strength, mu))
        if np.array_equal(strength, previous):
            return strength


def test_connectedness_is_high_along_the_tube_and_low_across_the_bridge():
    volume = _two_tubes_with_weak_bridge()
    seeds = np.zeros(volume.shape, dtype=bool)
    seeds[4, 4, 0] = True
    affinity = AffinityParameters(mean=1.0, sigma_feature=0.2, sigma_homogeneity=0.2)
    strength = fuzzy_connectedness(volume=volume, seeds=seeds, affinity=affinity)
    assert strength[4, 4, :9].min() == pytest.approx(1.0)
    assert strength[4, 4, 12:].max() < 0.01
    assert strength[0, 0, 0] < 0.01  # background
    assert strength.max() <= 1.0 and strength.min() >= 0.0


def test_kernel_equals_the_relaxation_reference_on_a_random_volume():
    rng = np.random.default_rng(7)
    volume = rng.normal(1.0, 0.3, size=(20, 24, 28))  # large enough for the heap to outgrow its first allocation
    seeds = np.zeros(volume.shape, dtype=bool)
    seeds[1, 2, 3] = seeds[14, 15, 16] = True
    affinity = AffinityParameters(mean=1.1, sigma_feature=0.3, sigma_homogeneity=0.25)
    strength = fuzzy_connectedness(volume=volume, seeds=seeds, affinity=affinity)
    np.testing.assert_allclose(strength, _relaxed_reference(volume, seeds, affinity), rtol=1e-6, atol=1e-7)


def test_min_strength_keeps_the_map_exact_above_it():
    rng = np.random.default_rng(8)
    volume = rng.normal(1.0, 0.3, size=(6, 7, 8))
    seeds = np.zeros(volume.shape, dtype=bool)
    seeds[3, 3, 3] = True
    affinity = AffinityParameters(mean=1.0, sigma_feature=0.3, sigma_homogeneity=0.3)
    full = fuzzy_connectedness(volume=volume, seeds=seeds, affinity=affinity)
    cut = fuzzy_connectedness(volume=volume, seeds=seeds, affinity=affinity, min_strength=0.4)
    np.testing.assert_array_equal(cut[full >= 0.4], full[full >= 0.4])
    assert np.all(cut[full < 0.4] == 0.0)


def test_affinity_is_estimated_from_the_seed_voxels():
    volume = np.zeros((3, 3, 6))
    volume[1, 1, :] = [1.0, 1.2, 1.0, 1.2, 1.0, 1.2]
    seeds = volume > 0
    affinity = estimate_affinity(volume=volume, seeds=seeds)
    assert affinity.mean == pytest.approx(1.1)
    assert affinity.sigma_feature == pytest.approx(0.1)
    assert affinity.sigma_homogeneity == pytest.approx(0.2)
    single = np.zeros(volume.shape, dtype=bool)
    single[1, 1, 0] = True
    with pytest.raises(ValueError, match="at least 2"):
        estimate_affinity(volume=volume, seeds=single)
