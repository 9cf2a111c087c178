"""The realistic DSA/MRA phantom: its ground truth (poses, markers, line integrals, noise, storage) holds."""

import numpy as np
import pytest
import SimpleITK as sitk
from scipy import ndimage

from tests.phantoms.vessels_realistic import (
    MARKER_ERROR_PX,
    MAX_PATIENT_ROTATION_DEG,
    MAX_TILT_DEG,
    TISSUE_LEVEL,
    _storage_direction,
    small_realistic_case,
)
from worker.imaging.carm import pose_from_positioner, projection_matrix

SEED = 5


@pytest.fixture(scope="module")
def case():
    return small_realistic_case(rng=np.random.default_rng(SEED))


@pytest.fixture(scope="module")
def clean():
    """The same case without noise: the MRA is the noisy case's image before its Rician noise."""
    return small_realistic_case(rng=np.random.default_rng(SEED), noise=False)


def _rotation_angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def _background(view) -> np.ndarray:
    """DSA pixels at least 6 px from any vessel shadow."""
    return ~ndimage.binary_dilation(view.path_mm > 0, iterations=6)


def test_marker_projections_land_on_the_rendered_vessel(case):
    assert len(case.markers_mm) == 10
    for view in case.views:
        homogeneous = (
            projection_matrix(geometry=view.geometry, transform=view.transform_true)
            @ np.c_[case.markers_mm, np.ones(10)].T
        )
        pixels = (homogeneous[:2] / homogeneous[2]).T
        np.testing.assert_allclose(pixels, view.markers_px_true, atol=1e-9)
        u, v = np.round(pixels).astype(int).T
        dsa = view.dsa.astype(np.float64)
        background = dsa[_background(view)]
        noise = np.std(background - np.median(background))
        assert np.all(view.path_mm[v, u] > 1.0)  # markers sit on vessels of radius >= 1 mm
        assert np.all(dsa[v, u] < np.median(background) - 3.0 * noise)  # dark polarity
        error = view.markers_px - view.markers_px_true
        assert 0.5 * MARKER_ERROR_PX < error.std() < 2.0 * MARKER_ERROR_PX


def test_bright_polarity_shows_vessels_brighter():
    bright = small_realistic_case(rng=np.random.default_rng(SEED), n_views=1, polarity="bright")
    view = bright.views[0]
    u, v = np.round(view.markers_px_true).astype(int).T
    assert np.all(view.dsa[v, u] > np.median(view.dsa[_background(view)]) + 100)


def test_dsa_is_a_line_integral_in_12_bits(case):
    for view in case.views:
        assert view.dsa.dtype == np.uint16 and view.dsa.max() <= 4095
        dsa = view.dsa.astype(np.float64)
        darkening = np.median(dsa[_background(view)]) - dsa
        edges = [0.5, 1.5, 2.5, 4.0, 6.0]
        medians = [
            np.median(darkening[(view.path_mm > a) & (view.path_mm <= b)])
            for a, b in zip(edges, edges[1:], strict=False)
        ]
        assert np.all(np.diff(medians) > 0), medians  # more vessel along the ray, darker pixel
        assert medians[-1] > 2.5 * medians[0]  # not a binary mask: about proportional to the path length
        assert len(np.unique(view.dsa[view.path_mm > 0.5])) > 200


def test_rician_noise_on_tissue_is_in_the_requested_band(case, clean):
    noisy = sitk.GetArrayFromImage(case.mra).astype(np.float64)
    truth = sitk.GetArrayFromImage(clean.mra).astype(np.float64)
    vessel = ndimage.binary_dilation(sitk.GetArrayFromImage(case.vessel_mask_true) > 0, iterations=2)
    tissue = (truth > 0.8 * TISSUE_LEVEL) & (truth < 1.2 * TISSUE_LEVEL) & ~vessel
    assert tissue.mean() > 0.3
    assert 0.88 * TISSUE_LEVEL < np.median(truth[tissue]) < 1.12 * TISSUE_LEVEL
    assert 12.0 <= case.noise_sigma <= 20.0
    measured = np.std(noisy[tissue] - truth[tissue])
    assert abs(measured - case.noise_sigma) < 0.1 * case.noise_sigma
    vessels = sitk.GetArrayFromImage(case.vessel_mask_true) > 0
    core = ndimage.binary_erosion(vessels)
    ratio = np.median(truth[core]) / np.median(truth[tissue])
    assert 3.0 < ratio < 5.5
    assert np.all(truth[truth > 0] < 6.0 * TISSUE_LEVEL)


def test_direction_is_oblique_or_flipped_as_drawn(case):
    direction = np.array(case.mra.GetDirection()).reshape(3, 3)
    np.testing.assert_allclose(direction.T @ direction, np.eye(3), atol=1e-9)
    flips = np.diag([1.0, 1.0, 1.0] if case.storage == "LPS" else [-1.0, -1.0, 1.0])
    assert 0.0 < case.tilt_deg <= MAX_TILT_DEG
    assert _rotation_angle_deg(direction @ flips.T) == pytest.approx(case.tilt_deg, abs=1e-6)
    assert case.mra.GetSpacing() == (1.2, 1.2, 1.6)
    storages = {_storage_direction(np.random.default_rng(s))[1] for s in range(12)}
    assert storages == {"LPS", "RAS"}
    mask = case.vessel_mask_true  # the LPS tree lies in the stored mask through the stored direction
    centreline = np.concatenate([b.points_mm for b in case.tree])
    hits = [mask[mask.TransformPhysicalPointToIndex(p.tolist())] for p in centreline]
    assert np.mean(hits) > 0.99
    index = mask.TransformPhysicalPointToIndex(case.mra_seed_mm.tolist())
    assert mask[index] == 1


def test_geometry_poses_and_starts_are_in_range(case):
    assert len(case.views) == 2
    for number, view in enumerate(case.views):
        geometry, readout = view.geometry, view.positioner
        assert 950.0 <= geometry.source_detector_mm <= 1100.0
        du, dv = geometry.pixel_spacing_mm
        assert du == dv and 2 * 0.30 <= du <= 2 * 0.40  # the small case doubles the pixel
        centre = (np.array(geometry.shape[::-1]) - 1) / 2.0
        assert np.all(np.abs(np.array(geometry.principal_point_px) - centre) <= 6.0)
        assert 700.0 <= readout["source_patient_mm"] <= 800.0
        if number == 0:
            assert abs(readout["primary_deg"]) <= 25.0 and abs(readout["secondary_deg"]) <= 20.0
        else:
            assert 75.0 <= readout["primary_deg"] <= 105.0
        start = pose_from_positioner(
            primary_deg=readout["primary_deg"],
            secondary_deg=readout["secondary_deg"],
            source_patient_mm=readout["source_patient_mm"],
            isocenter_lps=case.volume_centre_mm,
        )
        np.testing.assert_allclose(view.start_transform, start)
        turn = _rotation_angle_deg(view.transform_true[:3, :3] @ start[:3, :3].T)
        assert turn <= np.sqrt(3) * MAX_PATIENT_ROTATION_DEG + 1e-6
        assert turn > 0.1  # the patient is not lying exactly as the MRA was stored
        u, v = np.round(case.dsa_seed_px[number]).astype(int)
        assert view.vessel_mask_true[v, u]
        rows, cols = geometry.shape
        assert np.all((view.markers_px_true >= 0) & (view.markers_px_true <= [cols - 1, rows - 1]))
    assert np.all(np.abs(case.patient_rotation_deg) <= MAX_PATIENT_ROTATION_DEG)
    assert 1 <= len(case.blobs_mm) <= 2


def test_same_seed_same_case(case):
    again = small_realistic_case(rng=np.random.default_rng(SEED))
    np.testing.assert_array_equal(again.views[1].dsa, case.views[1].dsa)
    np.testing.assert_array_equal(sitk.GetArrayViewFromImage(again.mra), sitk.GetArrayViewFromImage(case.mra))
    np.testing.assert_array_equal(again.views[0].markers_px, case.views[0].markers_px)
