"""Hole filling: 3D fill of enclosed background, then a slice-wise 2D fill (thesis' flood fill).

The 3D fill (``scipy.ndimage.binary_fill_holes``, 6-connected background) fills cavities fully
enclosed by the object. A cavity cut open by the top or bottom of the field of view is not
enclosed in 3D, so each axial slice (constant z index) is then filled in 2D (4-connected
background within the slice), which closes structures open at the volume's z edges.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

_IN_SLICE = np.zeros((3, 3, 3), dtype=bool)
_IN_SLICE[1] = ndimage.generate_binary_structure(2, 1)


def fill_holes_array(mask: np.ndarray) -> np.ndarray:
    """Fill a (z, y, x) boolean array: 3D holes, then every axial slice's 2D holes."""
    filled = ndimage.binary_fill_holes(np.asarray(mask, dtype=bool))
    return ndimage.binary_fill_holes(filled, structure=_IN_SLICE)


def fill_holes(*, mask: sitk.Image) -> sitk.Image:
    """:func:`fill_holes_array` on a sitk mask; returns a 0/1 uint8 image with the same geometry."""
    out = sitk.GetImageFromArray(fill_holes_array(sitk.GetArrayViewFromImage(mask) > 0).astype(np.uint8))
    out.CopyInformation(mask)
    return out
