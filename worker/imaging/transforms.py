"""Linear transforms: 4×4 homogeneous matrices to and from SimpleITK transforms and ITK ``.tfm`` files.

A matrix here is always a 4×4 row-major homogeneous matrix acting on column vectors
``[x, y, z, 1]`` in LPS mm. In the pet-ct contract it maps a fixed (CT) point to the moving (PET)
point — the same direction as an ITK transform used for resampling, so no inversion happens in
either conversion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import SimpleITK as sitk

#: How far the bottom row of a homogeneous matrix may stray from [0, 0, 0, 1].
_BOTTOM_ROW_TOLERANCE = 1e-9
#: Probe length, mm, used to read the linear part of a transform off mapped points.
_PROBE_MM = 100.0


def matrix_to_sitk(matrix4: np.ndarray) -> sitk.AffineTransform:
    """A 3D ``sitk.AffineTransform`` (centre 0) applying ``matrix4``: x ↦ A·x + t, LPS mm.

    ``matrix4`` is 4×4 with finite entries and bottom row [0, 0, 0, 1]; for pet-ct it is the
    fixed→moving matrix, which is what ``sitk.Resample`` expects.
    """
    matrix = _checked(matrix4)
    transform = sitk.AffineTransform(3)
    transform.SetMatrix(matrix[:3, :3].ravel().tolist())
    transform.SetTranslation(matrix[:3, 3].tolist())
    return transform


def sitk_to_matrix(transform: sitk.Transform, *, dimension: int = 3) -> np.ndarray:
    """The (dimension+1)² homogeneous matrix of a linear SimpleITK transform (4×4 by default).

    Works for any linear transform — Translation, Euler, Versor, Similarity, ScaleSkewVersor,
    Affine, whatever its centre of rotation, and composites of those — by mapping the origin and
    three probe points, so fixed parameters and composition order are handled by ITK itself. A 2D
    transform asked for with ``dimension=3`` (e.g. the central-slice registration) is embedded as
    the identity along z. Non-linear transforms (B-spline, displacement field) raise ValueError.
    """
    if dimension not in (2, 3):
        msg = f"dimension must be 2 or 3, got {dimension}"
        raise ValueError(msg)
    own = transform.GetDimension()
    if own > dimension:
        msg = f"a {own}D transform does not fit a {dimension}D matrix, got dimension={dimension}"
        raise ValueError(msg)
    if not transform.IsLinear():
        msg = f"only linear transforms have a matrix, got {transform.GetName()}"
        raise ValueError(msg)
    origin = np.array(transform.TransformPoint((0.0,) * own))
    probes = np.array([transform.TransformPoint(tuple(_PROBE_MM * axis)) for axis in np.eye(own)])
    matrix = np.eye(dimension + 1)
    matrix[:own, :own] = (probes - origin).T / _PROBE_MM
    matrix[:own, dimension] = origin
    return matrix


def write_itk_transform(matrix4: np.ndarray, path: Path | str) -> Path:
    """Write ``matrix4`` as an ITK transform file (``.tfm``; ``sitk.ReadTransform`` reads it back); returns the path."""
    path = Path(path)
    sitk.WriteTransform(matrix_to_sitk(matrix4), str(path))
    return path


def apply_matrix(matrix4: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (n, 3) points (LPS mm) through ``matrix4``; returns (n, 3) LPS mm."""
    matrix = _checked(matrix4)
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        msg = f"points must be an (n, 3) array, got shape {points.shape}"
        raise ValueError(msg)
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _checked(matrix4: np.ndarray) -> np.ndarray:
    matrix = np.asarray(matrix4, dtype=float)
    if matrix.shape != (4, 4):
        msg = f"matrix must be 4×4, got shape {matrix.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(matrix)):
        msg = f"matrix must hold finite numbers, got {matrix.tolist()}"
        raise ValueError(msg)
    if np.max(np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0])) > _BOTTOM_ROW_TOLERANCE:
        msg = f"matrix bottom row must be [0, 0, 0, 1], got {matrix[3].tolist()}"
        raise ValueError(msg)
    return matrix
