"""The vessel phantom: reproducible, geometrically exact, vessels bright in MRA and dark in DSA."""

import numpy as np
import pytest
import SimpleITK as sitk

from tests.phantoms.vessels import MAX_RADIUS_MM, MIN_RADIUS_MM, true_vessel_model, vessel_case
from worker.imaging.carm import project_points, reprojection_distances


@pytest.fixture(scope="module")
def case():
    return vessel_case(
        rng=np.random.default_rng(7),
        shape=(64, 64, 48),
        spacing_mm=(1.4, 1.4, 1.4),
        n_views=2,
        dsa_shape=(200, 220),
        pixel_mm=0.7,
        dsa_grid_mm=0.7,
    )


def test_tree_is_a_tapering_bifurcating_tube(case):
    assert len(case.tree) >= 3
    assert case.tree[0].parent == -1 and all(0 <= b.parent < i for i, b in enumerate(case.tree) if i > 0)
    radii = np.concatenate([b.radii_mm for b in case.tree])
    assert radii.max() <= MAX_RADIUS_MM + 1e-9 and radii.min() >= MIN_RADIUS_MM - 1e-9
    assert all(b.radii_mm[-1] <= b.radii_mm[0] for b in case.tree)
    for branch in case.tree[1:]:  # children start where their parent ends
        np.testing.assert_allclose(branch.points_mm[0], case.tree[branch.parent].points_mm[-1])


def test_mra_vessels_are_brightest_but_distractors_exist(case):
    mra = sitk.GetArrayFromImage(case.mra)
    mask = sitk.GetArrayFromImage(case.vessel_mask_true) > 0
    assert mask.sum() > 50
    tissue = np.median(mra[~mask])
    assert np.median(mra[mask]) > 2.0 * tissue
    assert np.sum(mra[~mask] > 0.75 * np.median(mra[mask])) > 0.2 * mask.sum()  # skin, fat blobs


def test_dsa_vessels_are_dark_and_markers_project_exactly(case):
    for view in case.views:
        assert view.dsa.shape == (200, 220) and view.vessel_mask_true.any()
        assert np.median(view.dsa[view.vessel_mask_true]) < np.median(view.dsa[~view.vessel_mask_true]) - 0.05
        pixels = project_points(points_mm=case.markers_mm, geometry=view.geometry, transform=view.transform_true)
        np.testing.assert_allclose(view.markers_px, pixels)
        distances = reprojection_distances(
            points_mm=case.markers_mm, pixels=view.markers_px, geometry=view.geometry, transform=view.transform_true
        )
        np.testing.assert_allclose(distances, 0.0, atol=1e-9)


def test_seeds_are_on_the_vessel(case):
    mask = case.vessel_mask_true
    index = mask.TransformPhysicalPointToIndex(case.mra_seed_mm.tolist())
    assert mask[index] == 1
    for view, seed in zip(case.views, case.dsa_seed_px, strict=True):
        u, v = np.round(seed).astype(int)
        assert view.vessel_mask_true[v, u]


def test_views_differ_and_true_model_matches_mask(case):
    a, b = (view.transform_true[2, :3] for view in case.views)
    assert np.degrees(np.arccos(np.clip(a @ b, -1, 1))) > 30
    model = true_vessel_model(case)
    assert len(model.points_mm) == int(sitk.GetArrayViewFromImage(case.vessel_mask_true).sum())
    pixels = project_points(
        points_mm=model.points_mm, geometry=case.views[0].geometry, transform=case.views[0].transform_true
    )
    inside = np.all((pixels >= 0) & (pixels < [220, 200]), axis=1)
    u, v = np.round(pixels[inside]).astype(int).T
    assert case.views[0].vessel_mask_true[v, u].mean() > 0.95


def test_same_seed_same_case():
    kwargs = dict(shape=(32, 32, 24), spacing_mm=(2.0, 2.0, 2.0), dsa_shape=(64, 64), pixel_mm=1.5, dsa_grid_mm=1.0)
    one = vessel_case(rng=np.random.default_rng(3), **kwargs)
    two = vessel_case(rng=np.random.default_rng(3), **kwargs)
    np.testing.assert_array_equal(one.views[0].dsa, two.views[0].dsa)
    np.testing.assert_array_equal(sitk.GetArrayViewFromImage(one.mra), sitk.GetArrayViewFromImage(two.mra))
