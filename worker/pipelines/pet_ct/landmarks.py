"""Landmark registration: the closed-form point-pair fit of the thesis' intrinsic-landmark baseline.

The thesis (§2.2.1, eqs. 2.1–2.2) fits an affine transform to corresponding 2D points on the
central slice by least squares (OpenCV). Both forms are here, solved in closed form — no
iterative optimiser — so exact correspondences give the exact transform:

- 3D positions in LPS mm, picked in the fixed (CT) and moving (PET) physical spaces (affine or rigid);
- the thesis' own: ``[x, y]`` LPS mm on the central axial slice of each image, giving the
  6-parameter in-plane affine of eq. 2.1, lifted to 3D by :func:`slice_affine` (the CT's central
  slice maps onto the PET's, z otherwise unchanged).

Every 3D matrix is a 4×4 homogeneous matrix mapping a fixed (CT) point, LPS mm, to the moving
(PET) point, LPS mm: the contract's ``transform.matrix`` (ITK resampling convention); a 2D one is
the 3×3 homogeneous matrix of (x, y).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.params import degeneracy

_FIELD = "params.landmarks"
#: Largest angle, degrees, between an image's slice normal and the LPS z axis for its central
#: slice to count as axial: at 50 mm from the centre 0.1° puts a point 0.09 mm off the plane z = const,
#: about one CT voxel of the thesis (0.08 mm).
AXIAL_TOLERANCE_DEG = 0.1


def fit_affine(*, fixed_mm: np.ndarray, moving_mm: np.ndarray) -> np.ndarray:
    """Least-squares affine mapping ``fixed_mm`` onto ``moving_mm``: 12 parameters in 3D, 6 in 2D (eq. 2.2).

    ``fixed_mm`` and ``moving_mm`` are (n, d) corresponding points in LPS mm (CT and PET), d = 3
    (physical space; n ≥ 4, not coplanar in either set) or d = 2 (x, y on the central slices;
    n ≥ 3, not collinear) — a degenerate moving set would give a singular, non-invertible matrix.
    Returns the (d+1)×(d+1) matrix M minimising Σ |M·fixed_i − moving_i|².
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
    """Fiducial registration error per point, mm: |matrix·fixed_i − moving_i| in moving (PET) space, shape (n,).

    Points (n, 3) with a 4×4 ``matrix``, or (n, 2) slice points with a 3×3 one.
    """
    fixed, moving = _as_points(fixed_mm, "fixed_mm"), _as_points(moving_mm, "moving_mm")
    if fixed.shape != moving.shape:
        msg = f"fixed_mm and moving_mm must have the same shape, got {fixed.shape} and {moving.shape}"
        raise ValueError(msg)
    d = fixed.shape[1]
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (d + 1, d + 1):
        msg = f"matrix must be {d + 1}×{d + 1} for {d}D points, got shape {matrix.shape}"
        raise ValueError(msg)
    mapped = fixed @ matrix[:d, :d].T + matrix[:d, d]
    return np.linalg.norm(mapped - moving, axis=1)


def slice_affine(matrix_2d: np.ndarray, *, fixed_z_mm: float, moving_z_mm: float) -> np.ndarray:
    """The 4×4 fixed→moving matrix of a 2D slice affine: (x, y) by ``matrix_2d``, z shifted slice onto slice.

    ``matrix_2d`` (3×3) maps CT (x, y) to PET (x, y), LPS mm, on the central axial slices at
    ``fixed_z_mm`` (CT) and ``moving_z_mm`` (PET); every CT slice goes to the PET slice at the same
    offset, as the thesis applied its in-plane transform slice by slice.
    """
    matrix = np.eye(4)
    matrix[:2, :2] = matrix_2d[:2, :2]
    matrix[:2, 3] = matrix_2d[:2, 2]
    matrix[2, 3] = moving_z_mm - fixed_z_mm
    return matrix


def central_slice_z_mm(image: sitk.Image, *, role: str) -> float:
    """LPS z, mm, of the central axial slice (index ``size_z // 2``) of a 3D ``image`` whose slices are axial.

    Raises ``PipelineError("not-axial")`` when the slice normal is more than
    :data:`AXIAL_TOLERANCE_DEG` from the z axis (``[x, y]`` on such a slice is not a point of it).
    """
    normal = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)[:, 2]
    angle = float(np.degrees(np.arccos(min(1.0, abs(normal[2]) / np.linalg.norm(normal)))))
    if angle > AXIAL_TOLERANCE_DEG:
        detail = (
            f"[x, y] landmarks need axial slices, but the {role} image's slice normal is {angle:.2f}° from the "
            f"z axis (direction {[round(v, 4) for v in image.GetDirection()]}); give [x, y, z] points instead"
        )
        raise PipelineError("not-axial", detail, field=f"inputs.{role}")
    return float(image.TransformIndexToPhysicalPoint((0, 0, image.GetSize()[2] // 2))[2])


def _pairs(fixed_mm: np.ndarray, moving_mm: np.ndarray, *, transform: str) -> tuple[np.ndarray, np.ndarray]:
    fixed, moving = _as_points(fixed_mm, "fixed_mm"), _as_points(moving_mm, "moving_mm")
    if fixed.shape != moving.shape:
        detail = (
            f"fixed_mm and moving_mm must hold the same number of points of one dimension, "
            f"got shapes {fixed.shape} and {moving.shape}"
        )
        raise PipelineError("degenerate-landmarks", detail, field=_FIELD)
    for name, points in (("fixed_mm", fixed), ("moving_mm", moving)):
        reason = degeneracy(points, transform=transform)
        if reason is not None:
            raise PipelineError("degenerate-landmarks", f"{name}: {reason}", field=f"{_FIELD}.{name}")
    return fixed, moving


def _as_points(points_mm: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        msg = f"{name} must be an (n, 3) or (n, 2) array of LPS mm, got shape {points.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(points)):
        msg = f"{name} must hold finite numbers, got {points.tolist()}"
        raise ValueError(msg)
    return points


def _homogeneous(linear: np.ndarray, translation: np.ndarray) -> np.ndarray:
    d = len(translation)
    matrix = np.eye(d + 1)
    matrix[:d, :d] = linear
    matrix[:d, d] = translation
    return matrix
