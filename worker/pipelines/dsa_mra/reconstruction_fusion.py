"""The seed paper's Fig. 8 (§4.3): the 3D reconstruction from ≥ 3 views laid onto MRA slices.

The space-carved reconstruction (:func:`~.navigation.space_carving`, on the MRA grid) is painted
in :data:`COLOUR` with opacity :data:`ALPHA` over the grey MRA, on an axial, a coronal and a
sagittal slice. Each plane goes through the MRA slice holding the most reconstructed voxels.
Slices use the display conventions of the pet-ct fusions and the slices endpoint
(:func:`worker.imaging.fusion.orthogonal_slices`: radiological orientation, square pixels), so
voxel (i, j, k) lands on the same display pixel as it would there. The MRA grey window is its
1–99.5 % percentile window over the whole volume.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import SimpleITK as sitk

from worker.imaging import fusion

#: Colour of the reconstruction (RGB) and its opacity over the MRA.
COLOUR = (255, 200, 0)
ALPHA = 0.6
MRA_PERCENTILES = (1.0, 99.5)


def densest_slices(carved: np.ndarray) -> tuple[int, int, int]:
    """ITK index (i, j, k) of the sagittal, coronal and axial slices of ``carved`` ((z, y, x) bool, the
    MRA's array order) holding the most reconstructed voxels (the volume centre when there are none)."""
    volume = np.asarray(carved, dtype=bool)
    if volume.ndim != 3:
        msg = f"carved must be a 3D (z, y, x) array, got shape {volume.shape}"
        raise ValueError(msg)
    if not volume.any():
        k, j, i = ((n - 1) // 2 for n in volume.shape)
        return i, j, k
    # voxels per slice along array axis 2 (x, index i), 1 (y, j) and 0 (z, k)
    i, j, k = (int(np.argmax(volume.sum(axis=tuple(a for a in range(3) if a != axis)))) for axis in (2, 1, 0))
    return i, j, k


def fused_slices(
    *, mra: sitk.Image, carved: np.ndarray, centre_index: tuple[int, int, int]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{plane: (mra_rgb, fused_rgb)}``: (H, W, 3) uint8 display slices through ``centre_index`` (ITK
    (i, j, k)) of the grey MRA and of the MRA with ``carved`` ((z, y, x) bool on the MRA grid) painted over it."""
    mask_array = np.asarray(carved, dtype=bool)
    if mask_array.shape != sitk.GetArrayViewFromImage(mra).shape:
        msg = f"carved must have the MRA's array shape {sitk.GetArrayViewFromImage(mra).shape}, got {mask_array.shape}"
        raise ValueError(msg)
    mask = sitk.GetImageFromArray(mask_array.astype(np.float32))
    mask.CopyInformation(mra)
    window = fusion.percentile_window(sitk.GetArrayViewFromImage(mra), percentiles=MRA_PERCENTILES)
    greys = fusion.orthogonal_slices(sitk.Cast(mra, sitk.sitkFloat64), center_index=centre_index)
    painted = fusion.orthogonal_slices(mask, center_index=centre_index)
    colour = np.array(COLOUR, dtype=float)
    out = {}
    for plane in fusion.PLANES:
        grey = np.repeat(fusion.rescale(greys[plane], window=window)[..., None], 3, axis=2)
        weight = ALPHA * (painted[plane] >= 0.5)[..., None]  # square-pixel resampling blurs the mask's edge
        fused = grey * (1.0 - weight) + colour * weight
        out[plane] = (np.rint(grey).astype(np.uint8), np.rint(fused).astype(np.uint8))
    return out


def reconstruction_fusion(
    *, mra: sitk.Image, carved: np.ndarray
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], dict[str, Any]]:
    """Fig. 8's slices (see :func:`fused_slices`) through :func:`densest_slices`, and their report entry."""
    centre = densest_slices(carved)
    report = {
        "centre_index_ijk": list(centre),
        "slices": {plane: centre[fusion.slice_axis(mra, plane=plane)] for plane in fusion.PLANES},
        "colour": list(COLOUR),
        "alpha": ALPHA,
        "mra_window": list(fusion.percentile_window(sitk.GetArrayViewFromImage(mra), percentiles=MRA_PERCENTILES)),
        "orientation": "radiological, square pixels (as the pet-ct fusions and the slices endpoint)",
    }
    return fused_slices(mra=mra, carved=carved, centre_index=centre), report
