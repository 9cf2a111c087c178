"""Resampling: the moving (PET) image onto the fixed (CT) grid through the fixed→moving matrix.

Each output voxel centre p (CT physical space, LPS mm) takes the moving image's value at
``matrix·p`` (PET physical space) — ITK's resampling convention, so the contract matrix is used
as is. Voxels whose mapped point falls outside the moving image get 0.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

from worker.imaging.transforms import matrix_to_sitk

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
) -> sitk.Image:
    """``moving`` resampled on ``reference``'s grid (size, spacing, origin, direction) as float32.

    ``matrix`` is the 4×4 fixed→moving matrix (LPS mm). ``interpolator`` is ``"bspline"`` (cubic
    B-spline, the thesis' choice), ``"linear"`` or ``"nearest"``. Outside the moving image the
    value is 0. A cubic B-spline overshoots below sharp edges; inside the moving image such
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
    transform = matrix_to_sitk(matrix)
    moving = sitk.Cast(moving, sitk.sitkFloat32)
    result = sitk.Resample(moving, reference, transform, _INTERPOLATORS[interpolator], 0.0, sitk.sitkFloat32)
    if interpolator != "bspline":
        return result
    floor = float(sitk.GetArrayViewFromImage(moving).min())
    values = sitk.GetArrayFromImage(result)
    if floor <= 0.0:
        # Outside the moving image the value is 0 >= floor, so clamping everywhere changes only the
        # overshoot inside; this skips resampling an inside mask (~3 s at the thesis' CT size).
        np.maximum(values, floor, out=values)
        clamped = sitk.GetImageFromArray(values)
        clamped.CopyInformation(result)
        return clamped
    ones = sitk.Image(moving.GetSize(), sitk.sitkUInt8) + 1
    ones.CopyInformation(moving)
    inside = sitk.Resample(ones, reference, transform, sitk.sitkNearestNeighbor, 0, sitk.sitkUInt8)
    np.maximum(values, floor, out=values, where=sitk.GetArrayViewFromImage(inside) > 0)
    clamped = sitk.GetImageFromArray(values)
    clamped.CopyInformation(result)
    return clamped
