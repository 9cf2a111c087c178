"""Error metrics of a registration at corresponding validation points (thesis §2.2.4, eqs. 2.4–2.7).

The thesis picks 8 corresponding points on CT slices and on the *registered* PET slices — i.e.
both in the CT frame — and reports per axis the mean absolute difference (MD_x, MD_y, MD_z) and
the mean in-plane Euclidean distance MDE_xy, counting CT voxels times the CT voxel size. Here the
points arrive in mm: ``fixed_mm`` in CT physical space and ``moving_mm`` in PET physical space.
So each PET point is mapped into the CT frame with the inverse of the fixed→moving matrix (that
is where the registered PET shows it) and compared with its CT point; all results are in mm.

Axes are the LPS patient axes x, y, z. For an axial CT with identity direction — the thesis'
case — these are the image's column, row and slice axes, so x, y is the axial plane as in eq. 2.7.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from worker.imaging.transforms import apply_matrix


def point_errors(*, fixed_mm: np.ndarray, moving_mm: np.ndarray, matrix: np.ndarray) -> dict[str, Any]:
    """Misalignment of corresponding points after registration, mm, in the fixed (CT) LPS frame.

    ``fixed_mm`` (n, 3) CT points and ``moving_mm`` (n, 3) PET points, LPS mm, n ≥ 1; ``matrix``
    the 4×4 fixed→moving matrix (must be invertible). With d_i = matrix⁻¹·moving_i − fixed_i:

    - ``MD_x``, ``MD_y``, ``MD_z``: mean |d_i| along x, y, z (eqs. 2.4–2.6);
    - ``MDE_xy``: mean √(d_x² + d_y²) (eq. 2.7);
    - ``per_point_mm``: |d_i| in 3D per point, with ``mean_3d_mm`` and ``max_3d_mm``; ``n``.
    """
    fixed = np.asarray(fixed_mm, dtype=float)
    moving = np.asarray(moving_mm, dtype=float)
    if fixed.ndim != 2 or fixed.shape[1:] != (3,) or fixed.shape != moving.shape or len(fixed) == 0:
        msg = f"fixed_mm and moving_mm must both be (n, 3) with n ≥ 1, got {fixed.shape} and {moving.shape}"
        raise ValueError(msg)
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (4, 4) or abs(np.linalg.det(matrix)) < 1e-12:
        msg = f"matrix must be an invertible 4×4 matrix, got {matrix.tolist()}"
        raise ValueError(msg)
    differences = apply_matrix(np.linalg.inv(matrix), moving) - fixed
    per_point = np.linalg.norm(differences, axis=1)
    mean_abs = np.mean(np.abs(differences), axis=0)
    return {
        "MD_x": float(mean_abs[0]),
        "MD_y": float(mean_abs[1]),
        "MD_z": float(mean_abs[2]),
        "MDE_xy": float(np.mean(np.hypot(differences[:, 0], differences[:, 1]))),
        "mean_3d_mm": float(per_point.mean()),
        "max_3d_mm": float(per_point.max()),
        "per_point_mm": per_point.tolist(),
        "n": len(fixed),
    }
