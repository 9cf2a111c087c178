"""Seeded 2D region growing on hand-checkable toy images."""

from dataclasses import replace

import numpy as np
import pytest

from worker.pipelines.dsa_mra.region_growing import (
    GrowthSettings,
    automatic_seed,
    contrast_image,
    grow_region,
    refine_to_projection,
    vessel_positive,
)
from worker.pipelines.errors import PipelineError

TOY = GrowthSettings(smoothing_px=0.0, background_window_mm=3, max_fraction=0.5)


def _noisy(shape, rng, amplitude=0.02):
    return rng.uniform(-amplitude, amplitude, size=shape)


def test_bright_cross_grows_to_exactly_the_cross():
    rng = np.random.default_rng(0)
    image = _noisy((7, 7), rng)
    cross = np.zeros((7, 7), dtype=bool)
    cross[3, :] = cross[:, 3] = True
    image[cross] += 1.0
    region = grow_region(
        contrast=contrast_image(image=image, pixel_mm=1.0, settings=TOY),
        seeds_rc=np.array([[3, 1]]),
        settings=TOY,
        field="params.mra_seed",
    )
    np.testing.assert_array_equal(region.mask, cross)


def test_diagonal_pixels_join_by_eight_connectivity_and_separate_objects_do_not():
    rng = np.random.default_rng(1)
    image = _noisy((12, 12), rng)
    diagonal = np.eye(8, dtype=bool)
    image[2:10, 2:10][diagonal] += 1.0
    image[1, 10] += 1.0  # an isolated bright pixel, not touching the diagonal
    region = grow_region(
        contrast=contrast_image(image=image, pixel_mm=1.0, settings=TOY),
        seeds_rc=np.array([[2, 2]]),
        settings=TOY,
        field="f",
    )
    assert region.mask.sum() == 8
    assert not region.mask[1, 10]


def test_seed_snaps_to_the_vessel_and_seed_lists_unite_branches():
    rng = np.random.default_rng(2)
    image = _noisy((20, 20), rng)
    image[5, 2:18] += 1.0
    image[14, 2:18] += 0.5  # a second, fainter vessel: its own seed, its own threshold
    settings = GrowthSettings(smoothing_px=0.0, background_window_mm=3, seed_search_px=2)
    contrast = contrast_image(image=image, pixel_mm=1.0, settings=settings)
    region = grow_region(contrast=contrast, seeds_rc=np.array([[6, 9], [14, 3]]), settings=settings, field="f")
    np.testing.assert_array_equal(region.seeds[0], [5, 9])
    assert region.mask.sum() == 32
    assert region.mask[5, 2:18].all() and region.mask[14, 2:18].all()


def test_dark_polarity_is_negated():
    image = np.array([[1.0, 0.2], [1.0, 1.0]])
    np.testing.assert_array_equal(vessel_positive(image=image, polarity="dark"), -image)
    np.testing.assert_array_equal(vessel_positive(image=image, polarity="bright"), image)
    with pytest.raises(ValueError, match="polarity"):
        vessel_positive(image=image, polarity="grey")


def test_seed_in_background_is_a_pipeline_error_naming_the_field():
    rng = np.random.default_rng(3)
    image = _noisy((30, 30), rng)
    image[15, 3:27] += 1.0
    contrast = contrast_image(image=image, pixel_mm=1.0, settings=TOY)
    with pytest.raises(PipelineError) as caught:
        grow_region(
            contrast=contrast,
            seeds_rc=np.array([[4, 4]]),
            settings=TOY,
            field="params.dsa_seed[0]",
            seed_labels=["[4, 4]"],
        )
    assert caught.value.code == "seed-outside-vessel"
    assert caught.value.field == "params.dsa_seed[0]"
    assert "[4, 4]" in caught.value.detail
    with pytest.raises(PipelineError, match="outside the image"):
        grow_region(contrast=contrast, seeds_rc=np.array([[40, 4]]), settings=TOY, field="f")


def test_region_exploding_into_the_background_is_refused():
    rng = np.random.default_rng(4)
    image = _noisy((30, 30), rng)
    image[:, :12] += 1.0  # a plateau over 40 % of the image, not a vessel
    settings = GrowthSettings(smoothing_px=0.0, background_window_mm=61)
    with pytest.raises(PipelineError, match="covers"):
        grow_region(
            contrast=contrast_image(image=image, pixel_mm=1.0, settings=settings),
            seeds_rc=np.array([[15, 10]]),
            settings=settings,
            field="f",
        )


def test_automatic_seed_is_on_the_widest_vessel_not_on_a_brighter_speck():
    rng = np.random.default_rng(5)
    image = _noisy((80, 80), rng)
    image[20, 20] += 3.0  # a single very bright pixel (noise spike)
    image[40:43, 5:75] += 0.4  # a thin vessel
    image[58:65, 5:75] += 0.6  # the widest vessel
    settings = GrowthSettings(auto_smoothing_mm=2.0)
    r, c = automatic_seed(image=image, pixel_mm=1.0, settings=settings)
    assert 58 <= r <= 64 and 5 <= c < 75
    volume = np.zeros((20, 20, 20))
    volume[10, 10, 3:17] = 1.0
    volume[4:7, 4:7, 3:17] = 0.8
    assert automatic_seed(image=volume, pixel_mm=[0.5, 0.5, 0.5], settings=settings)[:2] == (5, 5)


def test_refinement_takes_the_faint_branch_the_projection_covers_and_nothing_far_away():
    rng = np.random.default_rng(6)
    image = _noisy((40, 40), rng, amplitude=0.01)
    image[10:13, 2:38] += 1.0  # main vessel: the seed's
    image[13:30, 20] += 0.2  # faint branch, below half the seed contrast
    image[35, 2:38] += 0.2  # faint vessel far from the projection
    settings = GrowthSettings(smoothing_px=0.0, background_window_mm=9, refine_margin_mm=2.0, refine_fraction=0.1)
    contrast = contrast_image(image=image, pixel_mm=1.0, settings=settings)
    first = grow_region(contrast=contrast, seeds_rc=np.array([[11, 5]]), settings=settings, field="f")
    assert not first.mask[20, 20]
    projection = np.zeros(image.shape, dtype=bool)
    projection[10:13, 2:38] = True
    projection[13:30, 21] = True  # the registered projection of the branch, one pixel off
    refined = refine_to_projection(
        contrast=contrast, projection=projection, seed_level=float(first.levels[0]), settings=settings
    )
    assert refined[13:30, 20].all() and refined[10:13, 2:38].all()
    assert not refined[35].any()


def _fading_vessel(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A DSA-like toy (1 mm pixels): a vessel along row 30 whose contrast falls from 5 at its end-on
    trunk (column 2) to 1 along the rest of it, as a trunk running along the ray looks beside its
    tree; and its true shadow."""
    image = _noisy((60, 80), rng, amplitude=0.01)
    truth = np.zeros(image.shape, dtype=bool)
    truth[29:32, 2:78] = True
    columns = np.arange(2, 78)
    image[29:32, 2:78] += 1.0 + 4.0 * np.exp(-(columns - 2) / 4.0)
    return image, truth


LOCAL = GrowthSettings(
    smoothing_px=0.0, background_window_mm=15, dsa_edge_margin_mm=0.0, dsa_link_gap_mm=0.0, max_fraction=0.5
)


def test_local_contrast_keeps_the_faint_tree_a_bright_trunk_hides_from_the_seed_threshold():
    image, truth = _fading_vessel(np.random.default_rng(7))
    contrast = contrast_image(image=image, pixel_mm=1.0, settings=LOCAL)
    seed = np.array([[30, 2]])
    local = grow_region(contrast=contrast, seeds_rc=seed, settings=LOCAL, field="f", projection=True)
    global_ = grow_region(
        contrast=contrast, seeds_rc=seed, settings=replace(LOCAL, dsa_local_window_mm=0.0), field="f", projection=True
    )
    # 0.35 × 5 cuts the vessel where 1 + 4·exp(-x/4) falls below 1.75 (x > 6.7 columns)
    assert global_.mask.sum() == 3 * 7
    np.testing.assert_array_equal(local.mask, truth)
    assert local.thresholds[0] == global_.thresholds[0]  # the seed's own threshold is unchanged
    mip = grow_region(contrast=contrast, seeds_rc=seed, settings=LOCAL, field="f")
    np.testing.assert_array_equal(mip.mask, global_.mask)  # a MIP is grown with the seed's threshold


def test_pieces_are_linked_across_small_gaps_and_specks_are_not():
    """0.25 mm pixels: 2 mm² is 32 pixels, a 3 mm gap 12 pixels."""
    rng = np.random.default_rng(8)
    image = _noisy((80, 160), rng, amplitude=0.01)
    image[40:44, 5:60] += 1.0  # the seed's piece
    image[40:44, 68:120] += 1.0  # after an 8-pixel (2 mm) gap: linked
    image[40:44, 140:158] += 1.0  # after a 20-pixel (5 mm) gap: not linked
    image[50:52, 64:66] += 1.0  # a 4-pixel speck 1.5 mm from the first piece: too small to link
    settings = GrowthSettings(smoothing_px=0.0, background_window_mm=10, dsa_edge_margin_mm=0.0, max_fraction=0.5)
    contrast = contrast_image(image=image, pixel_mm=0.25, settings=settings)
    region = grow_region(
        contrast=contrast, seeds_rc=np.array([[42, 10]]), settings=settings, field="f", projection=True
    )
    expected = np.zeros(image.shape, dtype=bool)
    expected[40:44, 5:60] = expected[40:44, 68:120] = True
    np.testing.assert_array_equal(region.mask, expected)
    unlinked = replace(settings, dsa_link_gap_mm=0.0)
    alone = grow_region(contrast=contrast, seeds_rc=np.array([[42, 10]]), settings=unlinked, field="f", projection=True)
    assert alone.mask.sum() == 4 * 55


def test_refinement_cuts_a_faint_branch_at_its_own_contrast_not_at_the_bright_trunk_seeds():
    rng = np.random.default_rng(9)
    image = _noisy((30, 40), rng, amplitude=0.01)
    image[10:13, 2:8] += 5.0  # an end-on trunk, the seed's
    image[11, 8:38] += 0.3  # a faint branch below refine_fraction × the trunk's contrast
    projection = np.zeros(image.shape, dtype=bool)
    projection[10:13, 2:8] = projection[11, 8:38] = True
    settings = GrowthSettings(smoothing_px=0.0, background_window_mm=9, refine_margin_mm=2.0, refine_fraction=0.1)
    contrast = contrast_image(image=image, pixel_mm=1.0, settings=settings)
    seed_level = float(contrast.image[11, 4])
    local = refine_to_projection(contrast=contrast, projection=projection, seed_level=seed_level, settings=settings)
    global_ = refine_to_projection(
        contrast=contrast,
        projection=projection,
        seed_level=seed_level,
        settings=replace(settings, dsa_local_window_mm=0.0),
    )
    assert local[11, 12:38].all() and local[10:13, 2:8].all()
    assert not global_[11, 8:38].any()
    assert not (local & ~projection).any()
