"""Landmark registration: the closed-form point-pair fit of the thesis' intrinsic-landmark baseline, in 3D.

The thesis (§2.2.1, eqs. 2.1–2.2) fits an affine transform to corresponding 2D points on the
central slice by least squares (OpenCV). Here the points are 3D positions in LPS mm, picked in
the fixed (CT) and moving (PET) physical spaces, and the fit is solved in closed form — no
iterative optimiser — so exact correspondences give the exact transform.

Every matrix is a 4×4 homogeneous matrix mapping a fixed (CT) point, LPS mm, to the moving (PET)
point, LPS mm: the contract's ``transform.matrix`` (ITK resampling convention).
"""

from __future__ import annotations

import numpy as np

from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.params import degeneracy

_FIELD = "params.landmarks"


def fit_affine(*, fixed_mm: np.ndarray, moving_mm: np.ndarray) -> np.ndarray:
    """Least-squares affine (12 degrees of freedom) mapping ``fixed_mm`` onto ``moving_mm``.

    ``fixed_mm`` and ``moving_mm`` are (n, 3) corresponding points in LPS mm (CT and PET physical
    space), n ≥ 4 and not coplanar in either set (a coplanar moving set would give a singular,
    non-invertible matrix). Returns the 4×4 matrix M minimising Σ |M·fixed_i − moving_i|².
    Raises ``PipelineError("degenerate-landmarks")`` otherwise.
    """
    fixed, moving = _pairs(fixed_mm, moving_mm, transform="affine")
    fixed_centre, moving_centre = fixed.mean(axis=0), moving.mean(axis=0)
    # Centring first keeps the normal equations well conditioned for points far from the origin.
    linear_t, *_ = np.linalg.lstsq(fixed - fixed_centre, moving - moving_centre, rcond=None)
    return _homogeneous(linear_t.T, moving_centre - linear_t.T @ fixed_centre)


def fit_rigid(*, fixed_mm: np.ndarray, moving_mm: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform (rotation + translation, no scale) mapping ``fixed_mm`` onto ``moving_mm``.

    Kabsch/Umeyama on (n, 3) corresponding points in LPS mm, n ≥ 3 and not collinear in either set.
    The rotation is always proper (determinant +1): for a point set that a reflection would fit
    best, the closest proper rotation is returned. Returns the 4×4 fixed→moving matrix; raises
    ``PipelineError("degenerate-landmarks")`` on degenerate input.
    """
    fixed, moving = _pairs(fixed_mm, moving_mm, transform="rigid")
    fixed_centre, moving_centre = fixed.mean(axis=0), moving.mean(axis=0)
    covariance = (moving - moving_centre).T @ (fixed - fixed_centre)
    u, _, vt = np.linalg.svd(covariance)
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ flip @ vt
    return _homogeneous(rotation, moving_centre - rotation @ fixed_centre)


def registration_errors(matrix: np.ndarray, fixed_mm: np.ndarray, moving_mm: np.ndarray) -> np.ndarray:
    """Fiducial registration error per point, mm: |matrix·fixed_i − moving_i| in moving (PET) space, shape (n,)."""
    fixed, moving = _as_points(fixed_mm, "fixed_mm"), _as_points(moving_mm, "moving_mm")
    if fixed.shape != moving.shape:
        msg = f"fixed_mm and moving_mm must have the same shape, got {fixed.shape} and {moving.shape}"
        raise ValueError(msg)
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (4, 4):
        msg = f"matrix must be 4×4, got shape {matrix.shape}"
        raise ValueError(msg)
    mapped = fixed @ matrix[:3, :3].T + matrix[:3, 3]
    return np.linalg.norm(mapped - moving, axis=1)


def _pairs(fixed_mm: np.ndarray, moving_mm: np.ndarray, *, transform: str) -> tuple[np.ndarray, np.ndarray]:
    fixed, moving = _as_points(fixed_mm, "fixed_mm"), _as_points(moving_mm, "moving_mm")
    if len(fixed) != len(moving):
        detail = f"fixed_mm and moving_mm must hold the same number of points, got {len(fixed)} and {len(moving)}"
        raise PipelineError("degenerate-landmarks", detail, field=_FIELD)
    for name, points in (("fixed_mm", fixed), ("moving_mm", moving)):
        reason = degeneracy(points, transform=transform)
        if reason is not None:
            raise PipelineError("degenerate-landmarks", f"{name}: {reason}", field=f"{_FIELD}.{name}")
    return fixed, moving


def _as_points(points_mm: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        msg = f"{name} must be an (n, 3) array of LPS mm, got shape {points.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(points)):
        msg = f"{name} must hold finite numbers, got {points.tolist()}"
        raise ValueError(msg)
    return points


def _homogeneous(linear: np.ndarray, translation: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = linear
    matrix[:3, 3] = translation
    return matrix
