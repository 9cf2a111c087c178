"""Several views registered jointly, each on its own, or both with the ``"check"`` rule (``params.mutual_geometry``)."""

import numpy as np
import pytest
import SimpleITK as sitk

from tests.phantoms.pet_ct import as_input
from tests.phantoms.vessels import small_vessel_case
from worker.imaging.carm import rigid_matrix
from worker.pipelines.base import Progress
from worker.pipelines.dsa_mra.metrics import marker_report
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.pipeline import run


@pytest.fixture(scope="module")
def case():
    return small_vessel_case(rng=np.random.default_rng(21), n_views=2)


def _moved(case, view: int, params: list[float]) -> np.ndarray:
    """View ``view``'s true pose moved by (tx, ty, tz mm, θ, φ, ψ deg) about the MRA volume centre."""
    gold = case.views[view].transform_true
    return rigid_matrix(params=np.asarray(params), center=(gold @ np.r_[case.volume_centre_mm, 1.0])[:3]) @ gold


def _job(case, starts: list[np.ndarray], mode: str, workdir) -> tuple[dict, float]:
    """The job's report and its RMS marker re-projection distance (mm) over both views."""
    params = DsaMraParams.model_validate(
        {
            "geometry": [
                {
                    "source_detector_mm": v.geometry.source_detector_mm,
                    "pixel_spacing_mm": list(v.geometry.pixel_spacing_mm),
                }
                for v in case.views
            ],
            "initial_transform": [s.tolist() for s in starts],
            "mra_seed": case.mra_seed_mm.tolist(),
            "dsa_seed": [s.tolist() for s in case.dsa_seed_px],
            "optimizer": {"sigmas_px": [12, 6, 3, 1.5]},  # half of the 0.3 mm-pixel defaults: these pixels are 0.6 mm
            "mutual_geometry": mode,
        }
    )
    inputs = {
        "mra": as_input(case.mra, modality="MR"),
        "dsa": [
            as_input(sitk.GetImageFromArray(v.dsa.astype(np.float32)), modality="XA", kind="projection")
            for v in case.views
        ],
    }
    summary = run(inputs, params, Progress(), workdir).summary
    transforms = [np.asarray(v["transform"]) for v in summary["views"]]
    rms = marker_report(
        markers_mm=case.markers_mm,
        markers_px=[v.markers_px for v in case.views],
        geometries=[v.geometry for v in case.views],
        transforms=transforms,
    )["rms_mm"]
    return summary["report"], rms


def test_per_view_registers_each_view_from_its_own_start(case, tmp_path):
    """Each view's start off by its own level-1 amount: registered on its own, each view fits, and the
    report says how far the starts' mutual geometry was off."""
    starts = [_moved(case, 0, [0.0, 0.0, 18.0, 3.0, -2.5, 2.0]), _moved(case, 1, [0.0, 0.0, -15.0, -2.0, 3.5, -3.0])]
    report, rms = _job(case, starts, "per-view", tmp_path)
    mutual = report["registration"]["mutual_geometry"]
    assert mutual["setting"] == "per-view" and mutual["used"] == "per-view"
    assert rms < 1.0  # pixels of 0.6 mm
    (inter_view,) = mutual["inter_view_from_starts"]
    assert inter_view["rotation_deg"] > 2.0  # the starts' relative rotation was off by about 6°
    for own in mutual["per_view_depth"]:  # each view's own depth interval, about its own registered pose
        behind, ahead = own["depth_interval_mm"]
        assert behind < 0 < ahead and len(own["params"]) == len(own["center_mm"]) + 3 == 6
    assert len(report["registration"]["selection_refinement"]["per_view"]) == 2


def test_check_keeps_the_joint_result_when_the_starts_mutual_geometry_is_right(case, tmp_path):
    """One shared offset of both views (the positioner readouts of one run): the joint result stands."""
    offset = [0.0, 0.0, 20.0, 3.0, -3.0, 3.0]
    truth0 = case.views[0].transform_true
    moved = _moved(case, 0, offset)
    starts = [moved, case.views[1].transform_true @ np.linalg.inv(truth0) @ moved]
    report, rms = _job(case, starts, "check", tmp_path)
    mutual = report["registration"]["mutual_geometry"]
    assert mutual["used"] == "joint"
    assert len(mutual["joint_energies"]) == len(mutual["per_view_energies"]) == len(mutual["depth_slides_mm"]) == 2
    assert rms < 1.0
