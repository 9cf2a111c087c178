"""Pre-alignment: the initial fixed (CT) → moving (PET) translation, and the overlap check.

With ``fov_offset_mm`` (known bed/FOV centres, thesis §2.2.1: a point at CT position p sits near
PET position p + offset) the initial transform is that translation. Without it, the centres of
mass of the two binarised objects are aligned: t = c_PET − c_CT (LPS mm, each in its own image's
physical space). Either way the two fields of view must overlap once the translation is applied,
otherwise ``PipelineError("no-overlap", …, field="params.fov_offset_mm")``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import SimpleITK as sitk

from worker.pipelines.errors import PipelineError


def bounds_mm(image: sitk.Image) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned (min, max) corners (LPS mm) of the image's field of view, voxel edges included."""
    size = np.asarray(image.GetSize(), dtype=float)
    corners = np.array(np.meshgrid(*[(-0.5, s - 0.5) for s in size], indexing="ij")).reshape(3, -1).T
    pts = np.array([image.TransformContinuousIndexToPhysicalPoint(tuple(c)) for c in corners])
    return pts.min(axis=0), pts.max(axis=0)


def centre_of_mass_mm(mask: sitk.Image) -> np.ndarray:
    """Centre of mass (LPS mm) of a 0/1 (or fractional) mask's foreground."""
    arr = sitk.GetArrayViewFromImage(mask).astype(np.float64)
    total = arr.sum()
    if total <= 0:
        msg = f"mask has no foreground, got a total of {total}"
        raise ValueError(msg)
    idx_zyx = [
        np.sum(arr.sum(axis=tuple(a for a in range(3) if a != ax)) * np.arange(arr.shape[ax])) / total
        for ax in range(3)
    ]
    return np.asarray(mask.TransformContinuousIndexToPhysicalPoint(tuple(float(v) for v in idx_zyx[::-1])))


def overlap_fraction(*, fixed: sitk.Image, moving: sitk.Image, translation_mm: Sequence[float]) -> float:
    """Fraction of the fixed FOV's box that lies inside the moving FOV's box after the translation."""
    f_lo, f_hi = bounds_mm(fixed)
    m_lo, m_hi = bounds_mm(moving)
    t = np.asarray(translation_mm, dtype=float)
    inter = np.clip(np.minimum(f_hi + t, m_hi) - np.maximum(f_lo + t, m_lo), 0.0, None)
    return float(np.prod(inter) / np.prod(f_hi - f_lo))


def initial_translation(
    *,
    fixed: sitk.Image,
    moving: sitk.Image,
    fov_offset_mm: Sequence[float] | None,
    fixed_mask: sitk.Image | None = None,
    moving_mask: sitk.Image | None = None,
) -> tuple[np.ndarray, str]:
    """``(t, source)``: the fixed → moving translation (mm, LPS) and how it was obtained.

    ``source`` is ``"fov_offset"`` or ``"centres_of_mass"`` (then both masks are required).
    Raises ``PipelineError("no-overlap")`` when the FOVs do not overlap after the translation.
    """
    if fov_offset_mm is not None:
        t, source = np.asarray(fov_offset_mm, dtype=float), "fov_offset"
    else:
        if fixed_mask is None or moving_mask is None:
            msg = f"centre-of-mass pre-alignment needs both masks, got {fixed_mask is not None} and {moving_mask is not None}"
            raise ValueError(msg)
        t, source = centre_of_mass_mm(moving_mask) - centre_of_mass_mm(fixed_mask), "centres_of_mass"
    if overlap_fraction(fixed=fixed, moving=moving, translation_mm=t) <= 0.0:
        raise PipelineError(
            "no-overlap",
            f"the CT and PET fields of view do not overlap after the pre-alignment translation "
            f"{[round(float(v), 3) for v in t]} mm ({source})",
            field="params.fov_offset_mm",
        )
    return t, source
