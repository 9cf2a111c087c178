"""The ``"check"`` test of several views' own poses against the starts' mutual geometry (:func:`mutual_geometry.agreement`)."""

import numpy as np

from worker.imaging.carm import rigid_matrix
from worker.pipelines.dsa_mra.mutual_geometry import agreement, own_poses_win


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


# (joint energies, own energies, disagreement mm, rotation deg, own poses win): the energies and
# disagreements of jobs measured on the benchmark's and the tests' phantoms (benchmarks/README.md,
# "mutual_geometry"); the rotations as measured on the clean and test phantoms, and values under the
# bound for the realistic ones; the last row is made up from the clean one with view 1's own pose worse
DECISIONS = [
    ([542, 315], [529, 278], 0.36, 1.0, False),  # realistic 1101 from the true poses: 11.7 %, views agree
    ([795, 370], [567, 273], 2.52, 6.0, True),  # realistic 1101, per-view level-1 starts: 28.7 %
    ([1889, 741], [1379, 717], 0.60, 5.0, True),  # realistic 1100, per-view level-1 starts, views close: 27 %
    ([961, 1336], [907, 1175], 3.26, 7.7, True),  # clean 1100, per-view level-1 starts: 12 %, 3.3 mm apart
    ([1292, 1304], [1129, 1316], 2.76, 7.2, True),  # clean 1105: 12.6 % in view 0, 0.9 % worse in view 1
    ([582, 213], [530, 216], 1.77, 5.2, False),  # small clean test phantom, one shared offset: 9 %
    ([71, 203], [74, 156], 4.56, 16.9, False),  # service tests' phantom: view 1 alone 17° off, 23 % better
    ([961, 1336], [907, 1575], 3.26, 7.7, False),  # a view whose own registration failed (18 % worse)
]


def test_own_poses_win_where_the_mutual_geometry_is_wrong():
    for joint, own, disagreement, rotation, expected in DECISIONS:
        decided = own_poses_win(
            joint_energies=joint, own_energies=own, disagreement_mm=disagreement, rotations_deg=[rotation]
        )
        assert decided is expected, (joint, own, disagreement, rotation)
