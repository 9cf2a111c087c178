"""Resampling: the moving (PET) image onto the fixed (CT) grid through the fixed→moving matrix.

Each output voxel centre p (CT physical space, LPS mm) takes the moving image's value at
``matrix·p`` (PET physical space) — ITK's resampling convention, so the contract matrix is used
as is. Voxels whose mapped point falls outside the moving image get ``outside`` (0 by default).

The cubic B-spline path does not go through ``sitk.Resample``: the moving image is prefiltered
once to its B-spline coefficients (mirror boundary, as ITK's ``BSplineDecompositionImageFilter``)
and the spline is evaluated at every fixed voxel by the numba kernel
:func:`worker.kernels.bspline.resample_bspline3`, the continuous moving index being affine in the
fixed index. Same values as ITK's ``sitkBSpline3`` (tests/pipelines/pet_ct/test_transforms.py
checks it; at the thesis' size the largest difference was 6e-8 on a 0–3 range). Measured at the
thesis' CT size (108 M voxels from a 128×128×35 PET, 2 cores, load average ≈ 2 from another job):
``sitk.Resample`` 20.9 s, this path 2.4–4.6 s.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

import worker.kernels  # noqa: F401  (sets NUMBA_CACHE_DIR before the kernel compiles)
from worker.imaging.transforms import matrix_to_sitk
from worker.kernels.bspline import PAD, resample_bspline3

_INTERPOLATORS = {
    "bspline": sitk.sitkBSpline3,
    "linear": sitk.sitkLinear,
    "nearest": sitk.sitkNearestNeighbor,
}


def resample_onto(
    *,
    moving: sitk.Image,
    reference: sitk.Image,
    matrix: np.ndarray,
    interpolator: str = "bspline",
    outside: float = 0.0,
) -> sitk.Image:
    """``moving`` resampled on ``reference``'s grid (size, spacing, origin, direction) as float32.

    ``matrix`` is the 4×4 fixed→moving matrix (LPS mm). ``interpolator`` is ``"bspline"`` (cubic
    B-spline, the thesis' choice), ``"linear"`` or ``"nearest"``. Outside the moving image the
    value is ``outside``. A cubic B-spline overshoots below sharp edges; inside the moving image such
    values are clamped at the moving image's minimum so that, e.g., PET activity never turns
    negative. Overshoot above the maximum is left alone (it is bounded and does not change sign).
    """
    if interpolator not in _INTERPOLATORS:
        msg = f"interpolator must be one of {sorted(_INTERPOLATORS)}, got {interpolator!r}"
        raise ValueError(msg)
    for name, image in (("moving", moving), ("reference", reference)):
        if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
            msg = (
                f"{name} must be a 3D scalar image, got {image.GetDimension()}D with "
                f"{image.GetNumberOfComponentsPerPixel()} components"
            )
            raise ValueError(msg)
    transform = matrix_to_sitk(matrix)  # also refuses a malformed matrix
    if interpolator != "bspline":
        return sitk.Resample(
            sitk.Cast(moving, sitk.sitkFloat32),
            reference,
            transform,
            _INTERPOLATORS[interpolator],
            float(outside),
            sitk.sitkFloat32,
        )
    values = sitk.GetArrayViewFromImage(moving).astype(np.float64)  # [z, y, x]
    coefficients = np.pad(ndimage.spline_filter(values, order=3, output=np.float64, mode="mirror"), PAD, mode="reflect")
    start, steps = _index_map(moving=moving, reference=reference, matrix=np.asarray(matrix, dtype=float))
    out = np.empty(reference.GetSize()[::-1], dtype=np.float32)
    resample_bspline3(
        coefficients,
        start,
        steps,
        np.asarray(moving.GetSize(), dtype=np.float64),
        float(values.min()),
        float(outside),
        out,
    )
    result = sitk.GetImageFromArray(out)
    result.CopyInformation(reference)
    return result


def _index_map(*, moving: sitk.Image, reference: sitk.Image, matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The affine map reference index (i, j, k) → continuous moving index (x, y, z): ``start + steps · (i, j, k)``.

    A reference index v is at p = O_r + D_r S_r v (LPS mm), maps to q = M p + m in the moving
    space, which is the continuous moving index (D_m S_m)⁻¹ (q − O_m).
    """

    def index_to_point(image: sitk.Image) -> np.ndarray:
        return np.asarray(image.GetDirection(), dtype=float).reshape(3, 3) * np.asarray(image.GetSpacing())

    to_moving_index = np.linalg.inv(index_to_point(moving))
    steps = to_moving_index @ matrix[:3, :3] @ index_to_point(reference)
    start = to_moving_index @ (
        matrix[:3, :3] @ np.asarray(reference.GetOrigin()) + matrix[:3, 3] - np.asarray(moving.GetOrigin())
    )
    return start, np.ascontiguousarray(steps)
