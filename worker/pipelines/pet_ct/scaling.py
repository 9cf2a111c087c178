"""Scaling: correct the PET header spacing, then resample PET into the CT's physical space.

``scale = [sx, sy, sz]`` is the factor that MULTIPLIES the PET header spacing to give the true
voxel size (thesis' magnification case: a header that says 1 mm for a true voxel of 1/3.4 mm
needs ``scale = [1/3.4, 1/3.4, …]``). The correction keeps the geometric centre of the PET
volume fixed in space (the FOV centre is what the bed pre-alignment knows; the header origin of a
mis-scaled volume is not trusted). :func:`header_from_true` is the matching 4×4 so a transform
found in the corrected ("true") space can be reported in the uploaded PET's header space.

Registration works on a *working grid*: the CT block-averaged by integer factors (``BinShrink``)
to about ``working_spacing_mm``; the PET is resampled onto that grid with a cubic B-spline.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import SimpleITK as sitk

from worker.pipelines.pet_ct.resample import resample_onto


def _centre(image: sitk.Image) -> np.ndarray:
    """Physical centre (LPS mm) of the image's voxel-centre bounding box."""
    size = np.asarray(image.GetSize(), dtype=float)
    return np.asarray(image.TransformContinuousIndexToPhysicalPoint(tuple((size - 1) / 2.0)))


def apply_scale(*, image: sitk.Image, scale: Sequence[float] | None) -> sitk.Image:
    """A copy of ``image`` whose spacing is ``header spacing × scale``, centre kept (mm, LPS)."""
    if scale is None:
        return image
    s = np.asarray(scale, dtype=float)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        msg = f"scale must be three positive factors, got {list(np.atleast_1d(s))}"
        raise ValueError(msg)
    centre = _centre(image)
    out = sitk.Image(image)
    out.SetSpacing(tuple(float(v) for v in np.asarray(image.GetSpacing()) * s))
    shift = centre - _centre(out)
    out.SetOrigin(tuple(float(v) for v in np.asarray(out.GetOrigin()) + shift))
    return out


def header_from_true(*, image: sitk.Image, scale: Sequence[float] | None) -> np.ndarray:
    """4×4 mapping a point of the scale-corrected PET (LPS mm) to the uploaded header's space.

    With ``c`` the volume centre and D the direction matrix: h = c + D diag(1/s) Dᵀ (q − c).
    Identity when ``scale`` is None.
    """
    out = np.eye(4)
    if scale is None:
        return out
    d = np.asarray(image.GetDirection(), dtype=float).reshape(3, 3)
    a = d @ np.diag(1.0 / np.asarray(scale, dtype=float)) @ d.T
    c = _centre(image)
    out[:3, :3] = a
    out[:3, 3] = c - a @ c
    return out


def working_grid(*, image: sitk.Image, spacing_mm: float) -> sitk.Image:
    """``image`` block-averaged by integer factors so its spacing is close to ``spacing_mm``.

    Factors are ``max(1, round(spacing_mm / spacing))`` per axis; block averaging keeps the
    partial-volume information and lowers noise. Returns float32.
    """
    if not np.isfinite(spacing_mm) or spacing_mm <= 0:
        msg = f"working spacing must be a positive number of mm, got {spacing_mm}"
        raise ValueError(msg)
    factors = [max(1, int(round(spacing_mm / s))) for s in image.GetSpacing()]
    img = sitk.Cast(image, sitk.sitkFloat32)
    return sitk.BinShrink(img, factors) if any(f > 1 for f in factors) else img


def resample_into(*, moving: sitk.Image, reference: sitk.Image, translation_mm: Sequence[float]) -> sitk.Image:
    """``moving`` resampled (cubic B-spline, float32) onto ``reference``'s grid.

    The reference point p takes the moving value at p + ``translation_mm`` (LPS mm): the
    pre-alignment's fixed → moving translation. Outside the moving FOV the value is the moving
    image's minimum, and so is the floor of the spline's overshoot inside (:func:`.resample.resample_onto`).
    """
    matrix = np.eye(4)
    matrix[:3, 3] = translation_mm
    background = float(sitk.GetArrayViewFromImage(moving).min())
    return resample_onto(moving=moving, reference=reference, matrix=matrix, outside=background)
