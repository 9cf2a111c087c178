"""Registration recovers a perturbed pose from one view and from two views jointly; multiview geometry; Table 1 protocol."""

import numpy as np
import pytest

from tests.phantoms.vessels import small_vessel_case, true_vessel_model
from worker.imaging.carm import invert_rigid, rigid_matrix
from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.energy import SmoothEnergy, blurred_mask
from worker.pipelines.dsa_mra.evaluation import evaluate, evaluation_plot, perturbation, perturbed_start
from worker.pipelines.dsa_mra.metrics import marker_report
from worker.pipelines.dsa_mra.multiview import relative_poses, view_separation_deg, view_transforms
from worker.pipelines.dsa_mra.registration import View, depth_interval, depth_scan, register


@pytest.fixture(scope="module")
def case():
    return small_vessel_case(rng=np.random.default_rng(21), n_views=2)


def _views(case, count):
    reference = case.views[0].transform_true
    return [
        View(mask=v.vessel_mask_true, geometry=v.geometry, relative_pose=v.transform_true @ invert_rigid(reference))
        for v in case.views[:count]
    ]


def _perturbed(case, params):
    gold = case.views[0].transform_true
    centre = (gold @ np.r_[case.volume_centre_mm, 1.0])[:3]
    return rigid_matrix(params=params, center=centre) @ gold


def _rms(case, registration, count):
    return marker_report(
        markers_mm=case.markers_mm,
        markers_px=[v.markers_px for v in case.views[:count]],
        geometries=[v.geometry for v in case.views[:count]],
        transforms=registration.view_transforms,
    )["rms_mm"]


def test_moderate_perturbation_is_recovered_from_one_view(case):
    start = _perturbed(case, [0, 0, 10, 3, -3, 3])
    fractions = []
    result = register(
        vessel=true_vessel_model(case),
        views=_views(case, 1),
        initial_transform=start,
        settings=AnnealingSettings(),
        rng=np.random.default_rng(0),
        progress=fractions.append,
    )
    before = marker_report(
        markers_mm=case.markers_mm,
        markers_px=[case.views[0].markers_px],
        geometries=[case.views[0].geometry],
        transforms=[start],
    )["rms_mm"]
    assert before > 2.0
    assert _rms(case, result, 1) < 1.0
    assert fractions[-1] == 1.0 and fractions == sorted(fractions)
    assert len(result.energies) == 1 and result.energies[0] >= 0
    assert result.n_evaluations > 0 and len(result.history) == 4 * AnnealingSettings().trajectories_per_level


def test_two_views_register_jointly_and_keep_their_mutual_geometry(case):
    views = _views(case, 2)
    result = register(
        vessel=true_vessel_model(case),
        views=views,
        initial_transform=_perturbed(case, [0, 0, 30, -6, 5, 6]),
        settings=AnnealingSettings(view_sigmas_px=()),
        rng=np.random.default_rng(1),
    )
    assert _rms(case, result, 2) < 1.0
    np.testing.assert_allclose(result.view_transforms[1], views[1].relative_pose @ result.transform)
    assert result.view_corrections == [] and result.inter_view == []


def test_a_start_at_the_truth_stays_there_with_two_views():
    """Regression: view 0 alone drifts tens of mm in depth on this phantom; without the depth scan
    the joint stage used to start from that drift and end far away. The joint stage now starts
    from the start when that has the lower joint energy, and no pose worse than the start is kept."""
    case = small_vessel_case(rng=np.random.default_rng(41), n_views=2)
    result = register(
        vessel=true_vessel_model(case),
        views=_views(case, 2),
        initial_transform=case.views[0].transform_true,
        settings=AnnealingSettings(depth_scan_mm=0.0),
        rng=np.random.default_rng(0),
    )
    assert _rms(case, result, 2) < 1.0


def test_per_view_offsets_of_the_initial_transforms_are_recovered(case):
    """Each view's start off by its own Table 1 level-1 amount: their mutual geometry is wrong, the
    joint pose fits neither view; the per-view refinement fits each and reports the correction."""
    offsets = [[0.0, 0.0, 18.0, 3.0, -2.5, 2.0], [0.0, 0.0, -15.0, -2.0, 3.5, -3.0]]
    starts = [
        perturbed_start(gold_transform=v.transform_true, center_mm=case.volume_centre_mm, params=np.asarray(o))
        for v, o in zip(case.views, offsets, strict=True)
    ]
    views = [
        View(mask=v.vessel_mask_true, geometry=v.geometry, relative_pose=r)
        for v, r in zip(case.views, relative_poses(transforms=starts), strict=True)
    ]
    result = register(
        vessel=true_vessel_model(case),
        views=views,
        initial_transform=starts[0],
        settings=AnnealingSettings(),
        rng=np.random.default_rng(0),
    )
    for index in range(2):
        rms = marker_report(
            markers_mm=case.markers_mm,
            markers_px=[case.views[index].markers_px],
            geometries=[case.views[index].geometry],
            transforms=[result.view_transforms[index]],
        )["rms_mm"]
        assert rms < 1.0
    assert len(result.view_corrections) == 2 and len(result.inter_view) == 1
    assert result.inter_view[0]["rotation_deg"] > 1.0 and result.inter_view[0]["translation_norm_mm"] > 5.0

    # The rotation of the views' mutual geometry shows in both views' projections: the refinement removes part of it.
    def angle_deg(rigid):
        return float(np.degrees(np.arccos(np.clip((np.trace(rigid[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))

    def relative(transforms):
        return transforms[1] @ invert_rigid(transforms[0])

    true_relative = relative([v.transform_true for v in case.views])
    before = angle_deg(true_relative @ invert_rigid(relative(starts)))
    after = angle_deg(true_relative @ invert_rigid(relative(result.view_transforms)))
    assert before > 3.0 and after < 0.75 * before  # measured: 6.1° → 3.4° (out of plane, each view sees it weakly)
    # Each view's depth error along its own ray is invisible to the other view (their mutual geometry
    # is what is wrong): the view's own depth interval covers it.
    for view, transform, correction in zip(case.views, result.view_transforms, result.view_corrections, strict=True):
        moved = np.asarray(correction["center_mm"]) + np.asarray(correction["params"][:3])
        ray = moved / np.linalg.norm(moved)
        truth = (view.transform_true @ invert_rigid(transform) @ np.r_[moved, 1.0])[:3]
        behind, ahead = correction["depth_interval_mm"]
        assert behind <= float(ray @ (truth - moved)) <= ahead


def test_same_rng_same_result(case):
    kwargs = dict(
        vessel=true_vessel_model(case),
        views=_views(case, 1),
        initial_transform=_perturbed(case, [0, 0, 5, 1, 1, 1]),
        settings=AnnealingSettings(sigmas_px=(6.0,), trajectories_per_level=3, refine_iterations=2),
    )
    one = register(rng=np.random.default_rng(3), **kwargs)
    two = register(rng=np.random.default_rng(3), **kwargs)
    np.testing.assert_array_equal(one.transform, two.transform)


def test_empty_mask_is_refused(case):
    view = _views(case, 1)[0]
    empty = View(mask=np.zeros_like(view.mask), geometry=view.geometry, relative_pose=view.relative_pose)
    with pytest.raises(ValueError, match="empty"):
        register(
            vessel=true_vessel_model(case),
            views=[empty],
            initial_transform=case.views[0].transform_true,
            settings=AnnealingSettings(),
            rng=np.random.default_rng(0),
        )


def test_relative_poses_and_view_separation(case):
    transforms = [v.transform_true for v in case.views]
    relative = relative_poses(transforms=transforms)
    np.testing.assert_allclose(relative[0], np.eye(4), atol=1e-12)
    for expected, got in zip(transforms, view_transforms(transform=transforms[0], relative=relative), strict=True):
        np.testing.assert_allclose(got, expected, atol=1e-9)
    a, b = (t[2, :3] for t in transforms)
    np.testing.assert_allclose(view_separation_deg(relative_pose=relative[1]), np.degrees(np.arccos(a @ b)), atol=1e-6)


def test_table1_perturbations_stay_in_range_and_turn_about_the_volume_centre(case):
    rng = np.random.default_rng(0)
    draws = np.array([perturbation(level=3, rng=rng) for _ in range(200)])
    assert np.all(draws[:, :2] == 0) and np.abs(draws[:, 2]).max() <= 75 and np.abs(draws[:, 3:]).max() <= 12
    assert np.abs(draws[:, 2]).max() > 60 and np.abs(draws[:, 3:]).max() > 10
    gold = case.views[0].transform_true
    start = perturbed_start(gold_transform=gold, center_mm=case.volume_centre_mm, params=np.r_[0, 0, 0, 5, -7, 9])
    np.testing.assert_allclose(
        start @ np.r_[case.volume_centre_mm, 1], gold @ np.r_[case.volume_centre_mm, 1], atol=1e-9
    )
    with pytest.raises(ValueError, match="got 5"):
        perturbation(level=5, rng=rng)


def test_evaluation_protocol_reports_success_and_plots(case, tmp_path):
    result = evaluate(
        vessel=true_vessel_model(case),
        views=_views(case, 1),
        gold_transform=case.views[0].transform_true,
        markers_mm=case.markers_mm,
        markers_px=[case.views[0].markers_px],
        center_mm=case.volume_centre_mm,
        levels=[1],
        starts=2,
        settings=AnnealingSettings(),
        rng=np.random.default_rng(4),
    )
    assert result["gold_rms_mm"] < 1e-9
    row = result["levels"][0]
    assert row["level"] == 1 and row["starts"] == 2 and len(row["rms_mm"]) == 2
    assert row["successes"] == 2 and row["mean_rms_success_mm"] < 1.0
    png = evaluation_plot(result, path=tmp_path / "fig5.png")
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "fig5.png").read_bytes() == png


def test_bad_relative_pose_is_refused(case):
    view = _views(case, 1)[0]
    bad = View(mask=view.mask, geometry=view.geometry, relative_pose=np.eye(3))
    with pytest.raises(ValueError, match="relative_pose"):
        register(
            vessel=true_vessel_model(case),
            views=[bad],
            initial_transform=case.views[0].transform_true,
            settings=AnnealingSettings(),
            rng=np.random.default_rng(0),
        )


def test_restarts_only_when_the_final_energy_is_high(case):
    kwargs = dict(
        vessel=true_vessel_model(case),
        views=_views(case, 1),
        initial_transform=_perturbed(case, [0, 0, 5, 1, 1, 1]),
        rng=np.random.default_rng(2),
    )
    quick = dict(sigmas_px=(6.0,), trajectories_per_level=2, refine_iterations=2)
    never = register(settings=AnnealingSettings(restart_energy=10.0, **quick), **kwargs)
    always = register(settings=AnnealingSettings(restart_energy=1e-9, restarts=1, **quick), **kwargs)
    assert never.attempts == 1 and always.attempts == 2
    assert len(always.history) == 2 * len(never.history)


def test_restarts_stop_once_two_attempts_agree_on_the_energy(case):
    """Above restart_energy every attempt is followed by another until one ends within
    restart_agreement of the best earlier one: an agreement of 100 % stops after the first restart,
    one of 1e-12 (no two annealing runs end at the same energy) uses every restart."""
    kwargs = dict(
        vessel=true_vessel_model(case),
        views=_views(case, 1),
        initial_transform=_perturbed(case, [0, 0, 5, 1, 1, 1]),
        rng=np.random.default_rng(3),
    )
    quick = dict(sigmas_px=(6.0,), trajectories_per_level=2, refine_iterations=2, restart_energy=1e-9, restarts=3)
    agreeing = register(settings=AnnealingSettings(restart_agreement=1.0, **quick), **kwargs)
    strict = register(settings=AnnealingSettings(restart_agreement=1e-12, **quick), **kwargs)
    assert agreeing.attempts == 2 and strict.attempts == 4
    assert len(strict.history) == 2 * len(agreeing.history)


def test_two_views_recover_the_depth_one_view_leaves_free():
    """On this phantom view 0 alone drifts ~50 mm in depth from a 10 mm start; the joint stage finds
    it back (the per-view refinement, off here, may then trade some depth for each view's fit)."""
    case = small_vessel_case(rng=np.random.default_rng(41), n_views=2)
    result = register(
        vessel=true_vessel_model(case),
        views=_views(case, 2),
        initial_transform=_perturbed(case, [0, 0, 10, 3, -3, 3]),
        settings=AnnealingSettings(view_sigmas_px=()),
        rng=np.random.default_rng(0),
    )
    assert _rms(case, result, 2) < 1.0
    centre = np.r_[case.volume_centre_mm, 1.0]
    assert np.linalg.norm((result.transform @ centre)[:3] - (case.views[0].transform_true @ centre)[:3]) < 2.0


def _energy_at_truth(case, views) -> tuple[SmoothEnergy, np.ndarray]:
    """The smooth energy of ``views`` about the true pose, rotating about the volume centre, and view 0's
    unit ray through that centre (view-0 C-arm frame)."""
    model = true_vessel_model(case)
    gold = case.views[0].transform_true
    centre = (gold @ np.r_[case.volume_centre_mm, 1.0])[:3]
    energy = SmoothEnergy(
        points_mm=model.points_mm,
        weights=model.membership.astype(float),
        voxel_size_mm=model.voxel_size_mm,
        reference=gold,
        center=centre,
        relative_poses=[v.relative_pose for v in views],
        geometries=[v.geometry for v in views],
    )
    return energy, centre / np.linalg.norm(centre)


def test_depth_scan_slides_along_the_view_0_ray_to_the_lowest_energy(case):
    views = _views(case, 2)
    energy, ray = _energy_at_truth(case, views)
    energy.set_level([blurred_mask(mask=v.mask, sigma_px=6.0) for v in views])
    off = np.r_[40.0 * ray, 0, 0, 0]
    found, value = depth_scan(energy=energy, params=off, step_mm=1.0, range_mm=60.0, source_detector_mm=1000.0)
    assert energy.n_evaluations == 122 and value <= energy(off)[0]
    assert np.linalg.norm(found[:3]) < 1.0 and np.all(found[3:] == 0)
    same, _ = depth_scan(energy=energy, params=np.zeros(6), step_mm=1.0, range_mm=0.0, source_detector_mm=1000.0)
    np.testing.assert_array_equal(same, np.zeros(6))


# parameter units of depth_interval (tx, ty, tz mm, θ, φ, ψ deg): its slide steps 0.5 mm along the ray
SCALES = np.array([0.5, 0.5, 1.0, 0.3, 0.3, 0.3])


class _Quadratic:
    """``E(x) = 1 + ½ xᵀ H x`` with its gradient, rotation centre 750 mm down the C-arm's z axis."""

    center = np.array([0.0, 0.0, 750.0])

    def __init__(self, hessian: np.ndarray) -> None:
        self.hessian = hessian

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        return 1.0 + 0.5 * float(x @ self.hessian @ x), self.hessian @ x


def test_depth_interval_follows_the_profile_where_a_rotation_undoes_depth():
    """Depth (tz, along the ray) coupled to the rotation θ: the slide alone rises to 1.25 at
    sqrt(0.5 / a), the profile (θ following) at sqrt(0.5 / (a − c²/b)); the interval ends there,
    within the last bisection (half of the last doubling) outside."""
    a, b, c = 4.0e-4, 2.0e-3, 8.0e-4
    hessian = np.diag([1e-2, 1e-2, a, b, 5e-3, 5e-3])
    hessian[2, 3] = hessian[3, 2] = c
    profile_end = np.sqrt(0.5 / (a - c**2 / b))
    behind, ahead = depth_interval(
        energy=_Quadratic(hessian), params=np.zeros(6), scales=SCALES, rise=0.25, max_steps=80
    )
    for end in (-behind, ahead):
        assert profile_end <= end <= 1.5 * profile_end
    hessian[2, 3] = hessian[3, 2] = 0.0
    behind, ahead = depth_interval(
        energy=_Quadratic(hessian), params=np.zeros(6), scales=SCALES, rise=0.25, max_steps=80
    )
    assert ahead == -behind == pytest.approx(np.ceil(np.sqrt(0.5 / a) / 0.5) * 0.5)  # the slide's first step out


def test_depth_interval_covers_the_true_depth_and_narrows_with_a_second_view(case):
    widths = []
    for count in (1, 2):
        views = _views(case, count)
        energy, ray = _energy_at_truth(case, views)
        energy.set_level([blurred_mask(mask=v.mask, sigma_px=1.5) for v in views])
        off = np.r_[3.0 * ray, 0, 0, 0]  # 3 mm too far from the source along view 0's ray
        behind, ahead = depth_interval(energy=energy, params=off, scales=SCALES, rise=0.25, max_steps=40)
        assert behind <= -3.0 <= ahead  # the truth lies inside
        widths.append(ahead - behind)
    assert widths[1] < widths[0]
