"""Landmark fits: exact recovery of known transforms, proper rotations, refusal of degenerate point sets."""

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.landmarks import fit_affine, fit_rigid, registration_errors, slice_affine
from worker.pipelines.pet_ct.params import PetCtParams, degeneracy


def _random_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points spread over ~50 mm around an offset centre, LPS mm (as a small-animal CT would give)."""
    return rng.uniform(-25.0, 25.0, size=(n, 3)) + np.array([40.0, -70.0, 120.0])


def _map(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _random_affine(rng: np.random.Generator) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = np.eye(3) + rng.uniform(-0.3, 0.3, size=(3, 3))
    matrix[:3, 3] = rng.uniform(-20.0, 20.0, size=3)
    return matrix


def _random_rigid(rng: np.random.Generator) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_rotvec(rng.uniform(-0.5, 0.5, size=3)).as_matrix()
    matrix[:3, 3] = rng.uniform(-20.0, 20.0, size=3)
    return matrix


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_affine_recovers_a_known_affine_exactly(seed):
    rng = np.random.default_rng(seed)
    truth = _random_affine(rng)
    fixed = _random_points(rng, 8)
    matrix = fit_affine(fixed_mm=fixed, moving_mm=_map(truth, fixed))
    assert np.max(np.abs(matrix - truth)) < 1e-9
    assert np.max(registration_errors(matrix, fixed, _map(truth, fixed))) < 1e-6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_rigid_recovers_a_known_rigid_transform_exactly(seed):
    rng = np.random.default_rng(seed)
    truth = _random_rigid(rng)
    fixed = _random_points(rng, 6)
    matrix = fit_rigid(fixed_mm=fixed, moving_mm=_map(truth, fixed))
    assert np.max(np.abs(matrix - truth)) < 1e-9
    assert np.max(registration_errors(matrix, fixed, _map(truth, fixed))) < 1e-6
    assert np.linalg.det(matrix[:3, :3]) == pytest.approx(1.0, abs=1e-12)


def test_fit_affine_with_four_points_is_exact():
    rng = np.random.default_rng(3)
    truth = _random_affine(rng)
    fixed = np.array([[0.0, 0, 0], [30, 0, 0], [0, 30, 0], [0, 0, 30]])
    assert np.max(np.abs(fit_affine(fixed_mm=fixed, moving_mm=_map(truth, fixed)) - truth)) < 1e-9


def test_fit_rigid_returns_a_proper_rotation_for_a_mirrored_point_set():
    rng = np.random.default_rng(4)
    fixed = _random_points(rng, 7)
    mirrored = fixed * np.array([-1.0, 1.0, 1.0])  # best fitted by a reflection, det −1
    matrix = fit_rigid(fixed_mm=fixed, moving_mm=mirrored)
    rotation = matrix[:3, :3]
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-12)
    assert np.max(np.abs(rotation @ rotation.T - np.eye(3))) < 1e-12
    # The unconstrained best fit (a reflection) would have zero error; a rotation cannot.
    assert np.mean(registration_errors(matrix, fixed, mirrored)) > 1.0


def test_registration_errors_measure_each_point_in_mm():
    fixed = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0]])
    moving = fixed + np.array([[3.0, 4, 0], [0, 0, 2], [0, 0, 0]])
    assert registration_errors(np.eye(4), fixed, moving) == pytest.approx([5.0, 2.0, 0.0])


def test_noisy_landmarks_give_a_least_squares_fit_with_small_positive_errors():
    rng = np.random.default_rng(5)
    truth = _random_rigid(rng)
    fixed = _random_points(rng, 12)
    moving = _map(truth, fixed) + rng.normal(0.0, 0.2, size=fixed.shape)
    for fit in (fit_affine, fit_rigid):
        matrix = fit(fixed_mm=fixed, moving_mm=moving)
        errors = registration_errors(matrix, fixed, moving)
        assert 0.0 < errors.mean() < 0.5
        # Least squares: the truth cannot have a smaller sum of squared residuals.
        assert np.sum(errors**2) <= np.sum(registration_errors(truth, fixed, moving) ** 2) + 1e-9


def _coplanar(n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(6)
    points = _random_points(rng, n)
    points[:, 2] = 5.0
    return points


def _collinear(n: int = 5) -> np.ndarray:
    return np.outer(np.arange(n, dtype=float), [1.0, 2.0, 3.0]) + 7.0


@pytest.mark.parametrize(
    ("fit", "points", "words"),
    [
        (fit_affine, _coplanar(), "coplanar"),
        (fit_affine, _collinear(), "collinear"),
        (fit_rigid, _collinear(), "collinear"),
        (fit_rigid, np.ones((4, 3)), "coincide"),
        (fit_affine, _random_points(np.random.default_rng(12), 3), "at least 4"),
    ],
)
def test_degenerate_point_sets_are_refused(fit, points, words):
    with pytest.raises(PipelineError) as caught:
        fit(fixed_mm=points, moving_mm=points + 1.0)
    assert caught.value.code == "degenerate-landmarks"
    assert caught.value.field == "params.landmarks.fixed_mm"
    assert words in caught.value.detail


def test_a_degenerate_moving_set_is_refused_too():
    fixed = _random_points(np.random.default_rng(7), 6)
    with pytest.raises(PipelineError) as caught:
        fit_affine(fixed_mm=fixed, moving_mm=_coplanar())
    assert caught.value.field == "params.landmarks.moving_mm"


def test_rigid_accepts_coplanar_points():
    points = _coplanar()
    truth = _random_rigid(np.random.default_rng(8))
    assert np.max(np.abs(fit_rigid(fixed_mm=points, moving_mm=_map(truth, points)) - truth)) < 1e-9
    assert degeneracy(points, transform="rigid") is None


def test_unequal_counts_are_refused():
    points = _random_points(np.random.default_rng(9), 6)
    with pytest.raises(PipelineError, match="same number"):
        fit_affine(fixed_mm=points, moving_mm=points[:5])


def _landmark_params(fixed, moving, **extra):
    landmarks = {"fixed_mm": np.asarray(fixed).tolist(), "moving_mm": np.asarray(moving).tolist()}
    return {"method": "landmarks", "landmarks": landmarks, **extra}


def _error_of(payload):
    with pytest.raises(ValidationError) as caught:
        PetCtParams.model_validate(payload)
    return caught.value.errors()


def test_params_require_landmarks_for_the_landmark_method():
    (error,) = _error_of({"method": "landmarks"})
    assert error["loc"] == ("landmarks",)
    assert "required" in error["msg"]


def test_params_refuse_fewer_than_four_pairs():
    points = _random_points(np.random.default_rng(10), 3)
    (error,) = _error_of(_landmark_params(points, points, landmark_transform="rigid"))
    assert error["loc"] == ("landmarks",)
    assert "at least 4" in error["msg"]


def test_params_refuse_coplanar_landmarks_for_affine_but_not_for_rigid():
    points = _coplanar()
    (error,) = _error_of(_landmark_params(points, points))
    assert error["loc"] == ("landmarks",)
    assert "coplanar" in error["msg"]
    rigid = PetCtParams.model_validate(_landmark_params(points, points, landmark_transform="rigid"))
    assert rigid.landmarks is not None


def test_params_refuse_collinear_landmarks_for_rigid():
    points = _collinear()
    (error,) = _error_of(_landmark_params(points, points, landmark_transform="rigid"))
    assert "collinear" in error["msg"]


@pytest.mark.parametrize(
    ("landmarks", "loc"),
    [
        ({"fixed_mm": [[0, 0, 0]] * 4, "moving_mm": [[0, 0, 0]] * 5}, ("landmarks",)),
        ({"fixed_mm": [[0, 0]] * 4, "moving_mm": [[0, 0, 0]] * 4}, ("landmarks",)),
        ({"fixed_mm": [[0]] * 4, "moving_mm": [[0, 0, 0]] * 4}, ("landmarks", "fixed_mm", 0)),
        ({"fixed_mm": [[0, 0, 0, 0]] * 4, "moving_mm": [[0, 0, 0]] * 4}, ("landmarks", "fixed_mm", 0)),
        ({"fixed_mm": [[0, 0, float("nan")]] * 4, "moving_mm": [[0, 0, 0]] * 4}, ("landmarks", "fixed_mm", 0, 2)),
        ({"fixed_mm": [[0, 0, 0]] * 4}, ("landmarks", "moving_mm")),
    ],
)
def test_params_name_the_malformed_landmark_field(landmarks, loc):
    errors = _error_of({"method": "landmarks", "landmarks": landmarks})
    assert loc in [error["loc"] for error in errors]


def test_params_keep_valid_landmarks_as_arrays():
    points = _random_points(np.random.default_rng(11), 5)
    params = PetCtParams.model_validate(_landmark_params(points, points + 1.0))
    fixed, moving = params.landmarks.arrays()
    assert fixed.shape == (5, 3)
    assert np.allclose(moving - fixed, 1.0)


def _random_affine_2d(rng: np.random.Generator) -> np.ndarray:
    """A 6-parameter in-plane affine (eq. 2.1) as a 3×3 homogeneous matrix of (x, y), mm."""
    matrix = np.eye(3)
    matrix[:2, :2] = np.eye(2) + rng.uniform(-0.3, 0.3, size=(2, 2))
    matrix[:2, 2] = rng.uniform(-20.0, 20.0, size=2)
    return matrix


def _map_2d(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ matrix[:2, :2].T + matrix[:2, 2]


@pytest.mark.parametrize(("seed", "n"), [(0, 3), (1, 5), (2, 8)])
def test_fit_affine_recovers_a_known_slice_affine_exactly(seed, n):
    rng = np.random.default_rng(seed)
    truth = _random_affine_2d(rng)
    fixed = _random_points(rng, n)[:, :2]
    matrix = fit_affine(fixed_mm=fixed, moving_mm=_map_2d(truth, fixed))
    assert matrix.shape == (3, 3)
    assert np.max(np.abs(matrix - truth)) < 1e-9
    assert np.max(registration_errors(matrix, fixed, _map_2d(truth, fixed))) < 1e-9


def test_noisy_slice_landmarks_fit_within_the_picking_noise():
    """0.2 mm of picking noise per coordinate on 8 pairs (the thesis' error set size): residuals and
    the fitted transform's error at 200 unseen points both stay below 0.4 mm on average."""
    rng = np.random.default_rng(12)
    truth = _random_affine_2d(rng)
    fixed = _random_points(rng, 8)[:, :2]
    noisy_fixed = fixed + rng.normal(0.0, 0.2, size=fixed.shape)
    noisy_moving = _map_2d(truth, fixed) + rng.normal(0.0, 0.2, size=fixed.shape)
    matrix = fit_affine(fixed_mm=noisy_fixed, moving_mm=noisy_moving)
    residuals = registration_errors(matrix, noisy_fixed, noisy_moving)
    assert 0.0 < residuals.mean() < 0.4
    unseen = _random_points(rng, 200)[:, :2]
    assert np.mean(np.linalg.norm(_map_2d(matrix, unseen) - _map_2d(truth, unseen), axis=1)) < 0.4


def test_slice_affine_maps_the_central_slices_onto_each_other():
    matrix_2d = _random_affine_2d(np.random.default_rng(13))
    matrix = slice_affine(matrix_2d, fixed_z_mm=0.25, moving_z_mm=1.0)
    point = np.array([[3.0, -4.0, 0.25], [3.0, -4.0, 10.25]])
    mapped = _map(matrix, point)
    assert mapped[:, :2] == pytest.approx(_map_2d(matrix_2d, point[:, :2]))
    assert mapped[:, 2] == pytest.approx([1.0, 11.0])


def test_fit_affine_refuses_collinear_slice_points():
    line = np.array([[0.0, 0.0], [10.0, 5.0], [20.0, 10.0], [30.0, 15.0]])
    with pytest.raises(PipelineError, match="collinear") as caught:
        fit_affine(fixed_mm=line, moving_mm=line + [[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [2.0, 2.0]])
    assert caught.value.code == "degenerate-landmarks"
    with pytest.raises(PipelineError, match="one dimension"):
        fit_affine(fixed_mm=line, moving_mm=np.c_[line, np.zeros(4)])


def _slice_points(n: int, seed: int = 14) -> list[list[float]]:
    return _random_points(np.random.default_rng(seed), n)[:, :2].tolist()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"landmarks": {"fixed_mm": _slice_points(2), "moving_mm": _slice_points(2)}}, "at least 3 [x, y]"),
        (
            {"landmarks": {"fixed_mm": [[0, 0], [1, 1], [2, 2]], "moving_mm": _slice_points(3)}},
            "fixed_mm: the points are collinear",
        ),
        (
            {"landmarks": {"fixed_mm": _slice_points(3), "moving_mm": [[0, 1], [0, 2], [0, 3]]}},
            "moving_mm: the points are collinear",
        ),
        (
            {"landmarks": {"fixed_mm": [*_slice_points(3), [1.0, 2.0, 3.0]], "moving_mm": _slice_points(4)}},
            "a mix of [2, 3]",
        ),
        (
            {"landmarks": {"fixed_mm": _slice_points(4), "moving_mm": _random_points(np.random.default_rng(1), 4)}},
            "a mix of [2, 3]",
        ),
        (
            {"landmark_transform": "rigid", "landmarks": {"fixed_mm": _slice_points(4), "moving_mm": _slice_points(4)}},
            "must be 'affine'",
        ),
    ],
)
@pytest.mark.parametrize("method", ["landmarks", "mi-3d"])
def test_params_refuse_bad_slice_landmarks_whatever_the_method(extra, message, method):
    (error,) = _error_of({"method": method, **extra})
    assert error["loc"] == ("landmarks",)
    assert message in error["msg"]


def test_params_accept_three_slice_pairs_beside_any_method():
    for method in ("landmarks", "mi-3d", "mi-slice"):
        params = PetCtParams.model_validate(
            {"method": method, "landmarks": {"fixed_mm": _slice_points(3), "moving_mm": _slice_points(3, seed=15)}}
        )
        assert params.landmarks.dimension == 2
        assert params.landmarks.arrays()[0].shape == (3, 2)
