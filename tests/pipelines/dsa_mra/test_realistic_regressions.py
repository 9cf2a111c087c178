"""Regressions on realistic trees (``tests.phantoms.vessels_realistic``, full 512² size) that failed before.

Tree 102 (the benchmark's rng seed): its DSA seed sits on a trunk running almost along the ray, 7 ×
the median contrast of the tree's true shadow, so a threshold of 0.35 × the seed's contrast kept a
quarter of the shadow and the pose flew off along the ray (14.9 mm RMS from a 20 mm, 3° start).
Tree 105: the same kind of seed; the first pass registered (0.15 mm RMS, 1.0 mm off in depth), but
the selection re-grown around its projection at 0.1 × the seed's contrast lost the faint branches,
and the refined pose ended 0.47 mm RMS and 20.8 mm off along the ray.
Tree 109: a level-4 start ends in a local minimum of the search, which a restart escapes (not all do).
Two-view cases 1105 and 1107 (the benchmark's two-view rng seeds), started at the poses the C-arm
positioner readouts give: the seed-threshold selections (no local contrast window, no link gap)
hold 2423 of view 1's 15926 true-shadow pixels (1105) and 3656 of view 0's 14895 (1107), and the
registration from them ends 62.9 and 326.9 mm RMS off; on 1105 the depth scan slid the pose 45 mm
along view 0's ray.
Two-view case 1101 from per-view level-1 starts: the joint registration, whose mutual geometry
comes from the disagreeing starts, ended at 0.514 mm RPD RMS; ``mutual_geometry: "check"`` (the
default) uses each view's own registration (0.277 mm).
Slow: building one realistic tree takes about half a minute, a registration several seconds.
"""

from dataclasses import replace

import numpy as np
import pytest
import SimpleITK as sitk

from tests.phantoms.pet_ct import as_input
from tests.phantoms.vessels_realistic import realistic_case
from worker.pipelines.base import Progress
from worker.pipelines.dsa_mra.evaluation import perturbation, perturbed_start
from worker.pipelines.dsa_mra.metrics import marker_report
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.pipeline import register_selections, register_views, segment

pytestmark = pytest.mark.slow


def _params(case, segmentation: dict | None = None) -> DsaMraParams:
    """Params of a job on all of ``case``'s views, started at their true poses."""
    return DsaMraParams.model_validate(
        {
            "geometry": [
                {
                    "source_detector_mm": view.geometry.source_detector_mm,
                    "pixel_spacing_mm": list(view.geometry.pixel_spacing_mm),
                    "principal_point_px": list(view.geometry.principal_point_px),
                }
                for view in case.views
            ],
            "initial_transform": [view.transform_true.tolist() for view in case.views],
            "mra_seed": case.mra_seed_mm.tolist(),
            "dsa_seed": [seed.tolist() for seed in case.dsa_seed_px[: len(case.views)]],
            "dsa_polarity": case.polarity,
            "segmentation": segmentation or {},
        }
    )


def _segmented(case, segmentation: dict | None = None):
    params = _params(case, segmentation)
    inputs = {
        "mra": as_input(case.mra, modality="MR"),
        "dsa": [
            as_input(sitk.GetImageFromArray(view.dsa.astype(np.float32)), modality="XA", kind="projection")
            for view in case.views
        ],
    }
    return segment(mra=inputs["mra"], dsa=inputs["dsa"], params=params, progress=Progress()), params


@pytest.fixture(scope="module")
def tree102():
    case = realistic_case(rng=np.random.default_rng(102), n_views=1)
    return case, *_segmented(case)


def _rms_mm(case, *transforms: np.ndarray) -> float:
    """RMS marker re-projection distance (mm) over the first ``len(transforms)`` views."""
    views = case.views[: len(transforms)]
    return marker_report(
        markers_mm=case.markers_mm,
        markers_px=[view.markers_px for view in views],
        geometries=[view.geometry for view in views],
        transforms=list(transforms),
    )["rms_mm"]


def test_local_contrast_keeps_the_shadow_a_bright_end_on_trunk_hid(tree102):
    case, segmentation, _ = tree102
    truth = case.views[0].vessel_mask_true
    region = segmentation.segments[0].region
    contrast = segmentation.segments[0].contrast.image
    assert region.levels[0] > 5 * np.median(contrast[truth])  # the seed is on the end-on trunk
    kept = (region.mask & truth).sum() / truth.sum()
    false = (region.mask & ~truth).sum() / truth.sum()
    assert kept > 0.97 and false < 0.05
    seed_threshold, _ = _segmented(case, {"dsa_local_window_mm": 0.0, "dsa_link_gap_mm": 0.0})
    assert (seed_threshold.segments[0].region.mask & truth).sum() / truth.sum() < 0.3


def _register(tree, delta: list[float], optimizer: dict | None = None):
    """The job's registration passes (the last one is the result) of ``tree`` from the true pose moved by
    the Table 1 parameters ``delta`` (0, 0, δZ mm, δθ, δφ, δψ deg) about the MRA volume centre, with
    the ``optimizer`` parameters given."""
    case, segmentation, params = tree
    params = params.model_copy(update={"optimizer": params.optimizer.model_validate(optimizer or {})})
    start = perturbed_start(
        gold_transform=case.views[0].transform_true, center_mm=case.volume_centre_mm, params=np.array(delta)
    )
    passes, _, _ = register_selections(
        vessel=segmentation.vessel,
        views=[replace(segmentation.views[0], initial_transform=start)],
        segments=segmentation.segments,
        params=params,
        progress=Progress(),
    )
    return passes


def test_a_start_that_flew_off_along_the_ray_now_registers(tree102):
    transform = _register(tree102, [0.0, 0.0, 20.0, 3.0, -3.0, 3.0])[-1].transform
    assert _rms_mm(tree102[0], transform) < 0.5


def test_the_refined_selection_keeps_the_faint_branches_and_the_depth():
    case = realistic_case(rng=np.random.default_rng(105), n_views=1)
    transform = _register((case, *_segmented(case)), [0.0, 0.0, 10.0, 2.0, -2.0, 2.0])[-1].transform
    centre = np.r_[case.volume_centre_mm, 1.0]
    ray = (transform @ centre)[:3] / np.linalg.norm((transform @ centre)[:3])
    depth_error = float(ray @ ((transform - case.views[0].transform_true) @ centre)[:3])
    assert _rms_mm(case, transform) < 0.3 and abs(depth_error) < 8.0


def test_a_start_that_ends_in_a_local_minimum_escapes_by_a_restart():
    """Tree 109, a level-4 start (δZ −83.8 mm, 0.5°, 11.2°, 9.0°; the second draw of
    ``perturbation(level=4)`` from rng 1109): one attempt ends 8.9 mm RMS off at a smooth energy of
    0.37 (good fits of this tree end near 0.016); the restart from the start registers. Not every
    trap is escaped: from the same start rounded to 0.01 mm / 0.01° both restarts, from the start
    and from the kicked best pose, fall back to energy 0.35 and agree on it."""
    case = realistic_case(rng=np.random.default_rng(109), n_views=1)
    tree = (case, *_segmented(case))
    rng = np.random.default_rng(1109)
    perturbation(level=4, rng=rng)
    delta = perturbation(level=4, rng=rng).tolist()
    trapped = _register(tree, delta, {"restarts": 0})[-1]
    assert _rms_mm(case, trapped.transform) > 4.0 and trapped.smooth_energy > 0.1
    escaped = _register(tree, delta)
    assert escaped[0].attempts >= 2  # the first pass' first attempt was trapped too
    assert _rms_mm(case, escaped[-1].transform) < 0.5 and escaped[-1].smooth_energy < 0.05


@pytest.mark.parametrize(("seed", "partial_view"), [(1105, 1), (1107, 0)])
def test_two_views_from_the_positioner_readouts_register(seed, partial_view):
    """Both views started at the positioner-readout poses (isocentre at the MRA centre, patient
    rotation unknown: 8.2 and 8.8 mm RMS off): every selection keeps at least 90 % of its view's
    true shadow (the seed threshold kept under 30 % of ``partial_view``'s) and the job registers
    both views to ≤ 0.5 mm RMS and a marker TRE ≤ 1.5 mm (the benchmark's two-view criteria)."""
    case = realistic_case(rng=np.random.default_rng(seed), n_views=2)
    segmentation, params = _segmented(case)
    for view, dsa_segment in zip(case.views, segmentation.segments, strict=True):
        truth = view.vessel_mask_true
        assert (dsa_segment.region.mask & truth).sum() > 0.9 * truth.sum()
        assert (dsa_segment.region.mask & ~truth).sum() < 0.05 * truth.sum()
    seed_threshold, _ = _segmented(case, {"dsa_local_window_mm": 0.0, "dsa_link_gap_mm": 0.0})
    truth = case.views[partial_view].vessel_mask_true
    assert (seed_threshold.segments[partial_view].region.mask & truth).sum() < 0.3 * truth.sum()
    starts = [view.start_transform for view in case.views]
    assert _rms_mm(case, *starts) > 5.0
    passes, _, _ = register_selections(
        vessel=segmentation.vessel,
        views=[replace(v, initial_transform=s) for v, s in zip(segmentation.views, starts, strict=True)],
        segments=segmentation.segments,
        params=params,
        progress=Progress(),
    )
    transforms = passes[-1].view_transforms
    markers = np.c_[case.markers_mm, np.ones(len(case.markers_mm))]
    tre = [
        np.linalg.norm((markers @ (t - view.transform_true).T)[:, :3], axis=1).mean()
        for t, view in zip(transforms, case.views, strict=True)
    ]
    assert _rms_mm(case, *transforms) < 0.5 and np.mean(tre) < 1.5


def test_two_views_from_per_view_level1_starts_are_checked_and_registered_each_on_its_own():
    """Two-view case 1101 (the benchmark's rng seed), each view started off by its own Table 1 level-1
    amount: the starts' mutual geometry is 70 mm and 6° off, and the joint registration ended at
    0.514 mm RPD RMS (over the 0.5 mm target). With the default ``mutual_geometry`` (``"check"``) a
    view's own registration fits its selection clearly better than the joint compromise from where
    the views agree, the per-view result is used, and both views are within 0.5 mm."""
    rng = np.random.default_rng(1101)
    case = realistic_case(rng=rng, n_views=2)
    starts = [
        perturbed_start(
            gold_transform=view.transform_true, center_mm=case.volume_centre_mm, params=perturbation(level=1, rng=rng)
        )
        for view in case.views
    ]
    segmentation, params = _segmented(case)
    passes, _, _, mutual = register_views(
        vessel=segmentation.vessel,
        views=[replace(v, initial_transform=s) for v, s in zip(segmentation.views, starts, strict=True)],
        segments=segmentation.segments,
        params=params,
        progress=Progress(),
    )
    assert mutual["setting"] == "check" and mutual["used"] == "per-view"
    assert mutual["per_view_energies"][1] < (1.0 - mutual["tolerance"]) * mutual["joint_energies"][1]
    assert _rms_mm(case, *passes[-1].view_transforms) < 0.5
