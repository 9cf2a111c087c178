"""Hole filling: 3D fill of enclosed background, then a slice-wise 2D fill (thesis' flood fill).

The 3D fill fills cavities fully enclosed by the object (background 6-connected). A cavity cut
open by the top or bottom of the field of view is not enclosed in 3D, so each axial slice
(constant z index) is then filled in 2D (background 4-connected within the slice), which closes
structures open at the volume's z edges. Both are ``scipy.ndimage.binary_fill_holes``' result —
background components that touch no array face open along their connectivity (every face in 3D,
the x and y faces slice-wise) are filled — computed by one connected-component labelling each
instead of its iterated propagation (measured on a 100×100×150 shell:
80 ms → 28 ms per mask, identical output).
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

_IN_SLICE = np.zeros((3, 3, 3), dtype=bool)
_IN_SLICE[1] = ndimage.generate_binary_structure(2, 1)


def fill_holes_array(mask: np.ndarray) -> np.ndarray:
    """Fill a (z, y, x) boolean array: 3D holes, then every axial slice's 2D holes."""
    filled = _fill_enclosed(np.asarray(mask, dtype=bool), structure=None, open_axes=(0, 1, 2))
    return _fill_enclosed(filled, structure=_IN_SLICE, open_axes=(1, 2))


def fill_holes(*, mask: sitk.Image) -> sitk.Image:
    """:func:`fill_holes_array` on a sitk mask; returns a 0/1 uint8 image with the same geometry."""
    out = sitk.GetImageFromArray(fill_holes_array(sitk.GetArrayViewFromImage(mask) > 0).astype(np.uint8))
    out.CopyInformation(mask)
    return out


def _fill_enclosed(mask: np.ndarray, *, structure: np.ndarray | None, open_axes: tuple[int, ...]) -> np.ndarray:
    """``mask`` plus its background components (connected by ``structure``; None: 6-connected) that touch
    neither face of any array axis in ``open_axes`` (the axes along which ``structure`` connects)."""
    labels, count = ndimage.label(~mask, structure=structure)
    open_to_face = np.zeros(count + 1, dtype=bool)
    open_to_face[0] = True  # label 0 is the mask itself
    for axis in open_axes:
        for end in (0, -1):
            open_to_face[np.take(labels, end, axis=axis)] = True
    return mask | ~open_to_face[labels]
