"""The ``"check"`` test of several views' own poses against the starts' mutual geometry (:func:`mutual_geometry.agreement`)."""

import numpy as np

from worker.imaging.carm import rigid_matrix
from worker.pipelines.dsa_mra.mutual_geometry import agreement


def _along_ray(transform: np.ndarray, points: np.ndarray, distance_mm: float) -> np.ndarray:
    """``transform`` slid by ``distance_mm`` along the ray from the C-arm origin through the points' centroid."""
    centre = (np.c_[points, np.ones(len(points))] @ transform.T)[:, :3].mean(axis=0)
    moved = transform.copy()
    moved[:3, 3] += distance_mm * centre / np.linalg.norm(centre)
    return moved


def _two_views(rng: np.random.Generator) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Vessel points (MRA mm), the true per-view poses of an AP and a lateral view 750 mm from the
    source, and their mutual geometry (view-0 → view-1 C-arm)."""
    points = rng.normal(scale=30.0, size=(400, 3))
    ap = rigid_matrix(params=np.array([0.0, 0.0, 750.0, 2.0, -3.0, 1.0]), center=np.zeros(3))
    turn = rigid_matrix(params=np.array([0.0, 0.0, 0.0, 0.0, 90.0, 0.0]), center=np.array([0.0, 0.0, 750.0]))
    truth = [ap, turn @ ap]
    return points, truth, [np.eye(4), turn]


def test_poses_that_differ_only_along_their_rays_agree_and_the_slides_undo_the_depths():
    points, truth, relative = _two_views(np.random.default_rng(3))
    slid = [_along_ray(truth[0], points, 12.0), _along_ray(truth[1], points, -7.0)]
    found = agreement(transforms=slid, relative=relative, points_mm=points, weights=np.ones(len(points)))
    assert found.disagreement_mm < 0.1
    np.testing.assert_allclose(found.depths_mm, [-12.0, 7.0], atol=0.2)
    np.testing.assert_allclose(found.start, truth[0], atol=0.2)


def test_a_wrong_mutual_geometry_is_not_slid_away():
    """A 3° rotation of the lateral view's start about the vertical axis, or a 5 mm shift across both
    rays, leaves millimetres of disagreement whatever the depths."""
    points, truth, relative = _two_views(np.random.default_rng(4))
    for error in ([0.0, 0.0, 0.0, 3.0, 0.0, 0.0], [0.0, 5.0, 0.0, 0.0, 0.0, 0.0]):
        wrong = rigid_matrix(params=np.array(error), center=np.array([0.0, 0.0, 750.0])) @ relative[1]
        found = agreement(transforms=truth, relative=[np.eye(4), wrong], points_mm=points, weights=np.ones(len(points)))
        assert found.disagreement_mm > 2.0, error
