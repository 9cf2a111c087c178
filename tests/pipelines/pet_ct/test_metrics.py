"""Validation-point metrics (thesis eqs. 2.4–2.7) computed in the fixed (CT) frame."""

import numpy as np
import pytest

from worker.pipelines.pet_ct.metrics import point_errors

FIXED = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])
#: Residual misalignments in the CT frame, mm, chosen for round hand-checked numbers.
RESIDUALS = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0], [-1.0, 0.0, 0.0]])


def _anisotropic_matrix() -> np.ndarray:
    """Fixed→moving: PET scaled ×2 along x and shifted by (1, −2, 3) mm, so frames matter."""
    matrix = np.diag([2.0, 1.0, 1.0, 1.0])
    matrix[:3, 3] = [1.0, -2.0, 3.0]
    return matrix


def test_three_point_example_by_hand():
    matrix = _anisotropic_matrix()
    moving = (FIXED + RESIDUALS) @ matrix[:3, :3].T + matrix[:3, 3]
    errors = point_errors(fixed_mm=FIXED, moving_mm=moving, matrix=matrix)
    # |dx| = 3, 0, 1; |dy| = 4, 0, 0; |dz| = 0, 2, 0; in-plane 5, 0, 1; 3D 5, 2, 1.
    assert errors["MD_x"] == pytest.approx(4.0 / 3.0)
    assert errors["MD_y"] == pytest.approx(4.0 / 3.0)
    assert errors["MD_z"] == pytest.approx(2.0 / 3.0)
    assert errors["MDE_xy"] == pytest.approx(2.0)
    assert errors["per_point_mm"] == pytest.approx([5.0, 2.0, 1.0])
    assert errors["mean_3d_mm"] == pytest.approx(8.0 / 3.0)
    assert errors["max_3d_mm"] == pytest.approx(5.0)
    assert errors["n"] == 3


def test_perfect_registration_gives_zero_errors():
    matrix = _anisotropic_matrix()
    moving = FIXED @ matrix[:3, :3].T + matrix[:3, 3]
    errors = point_errors(fixed_mm=FIXED, moving_mm=moving, matrix=matrix)
    for key in ("MD_x", "MD_y", "MD_z", "MDE_xy", "mean_3d_mm", "max_3d_mm"):
        assert errors[key] == pytest.approx(0.0, abs=1e-12)


def test_single_point_is_enough():
    errors = point_errors(fixed_mm=[[1.0, 2.0, 3.0]], moving_mm=[[1.0, 2.0, 4.0]], matrix=np.eye(4))
    assert errors["MD_z"] == pytest.approx(1.0)
    assert errors["MDE_xy"] == pytest.approx(0.0)
    assert errors["n"] == 1


@pytest.mark.parametrize(
    ("fixed", "moving", "matrix"),
    [
        (FIXED, FIXED[:2], np.eye(4)),
        (np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4)),
        (FIXED[:, :2], FIXED[:, :2], np.eye(4)),
        (FIXED, FIXED, np.diag([1.0, 1.0, 0.0, 1.0])),
        (FIXED, FIXED, np.eye(3)),
    ],
)
def test_bad_inputs_are_refused(fixed, moving, matrix):
    with pytest.raises(ValueError, match="got"):
        point_errors(fixed_mm=fixed, moving_mm=moving, matrix=matrix)
