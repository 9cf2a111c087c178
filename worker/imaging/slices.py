"""One display slice of a pet-ct result for the slice browser: a plane, a slice index and a layer.

The CT (fixed) and the PET resampled onto the CT grid share one grid, so one slice index serves
both. ``index`` is the ITK voxel index along the index axis normal to the plane
(:func:`worker.imaging.fusion.slice_axis`); the slice is oriented radiologically and resampled
to square pixels exactly as the job's own fusion PNGs (:func:`worker.imaging.fusion.orthogonal_slices`),
with the job's volume windows, so a browsed slice through the fusion centre equals ``fusion_<plane>.png``.

Layers: ``fused`` (thesis eq. 2.3, :func:`fusion.alpha_blend`), ``fixed`` (CT grey), ``moving``
(resampled PET grey), ``checkerboard`` (CT and PET grey tiles, :func:`fusion.checkerboard`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from worker.imaging import fusion

LAYERS = ("fused", "fixed", "moving", "checkerboard")


@dataclass(frozen=True)
class FusionVolumes:
    """A pet-ct result on the CT grid: CT, resampled PET (same grid), their windows and blend weights.

    Windows are ``(low, high)`` in each volume's own units (the job's ``report.fusion``); alphas in [0, 1].
    """

    ct: sitk.Image
    pet: sitk.Image
    ct_window: tuple[float, float]
    pet_window: tuple[float, float]
    alpha_ct: float
    alpha_pet: float
    tiles: int = 8

    def __post_init__(self) -> None:
        same = (
            self.ct.GetSize() == self.pet.GetSize()
            and np.allclose(self.ct.GetSpacing(), self.pet.GetSpacing())
            and np.allclose(self.ct.GetOrigin(), self.pet.GetOrigin())
            and np.allclose(self.ct.GetDirection(), self.pet.GetDirection())
        )
        if not same:
            msg = f"ct and pet must share one grid, got sizes {self.ct.GetSize()} and {self.pet.GetSize()}"
            raise ValueError(msg)

    def slice_count(self, plane: str) -> int:
        """Number of slices of ``plane`` (the CT size along its normal index axis)."""
        return int(self.ct.GetSize()[fusion.slice_axis(self.ct, plane=plane)])

    def nbytes(self) -> int:
        """Memory held by both volumes (bytes)."""
        return sum(image.GetNumberOfPixels() * image.GetSizeOfPixelComponent() for image in (self.ct, self.pet))


def render_slice(
    volumes: FusionVolumes, *, plane: str, index: int, layer: str, alpha_pet: float | None = None
) -> np.ndarray:
    """uint8 picture (grey (h, w) or RGB (h, w, 3)) of slice ``index`` of ``plane`` in ``layer``.

    ``alpha_pet`` (0–1) overrides the fused layer's weights with ``alpha_ct = 1 − alpha_pet`` (the
    browser's opacity control); ``None`` keeps the job's. Raises ``ValueError`` for an unknown
    plane or layer or an index outside ``0 … slice_count(plane) − 1``.
    """
    if layer not in LAYERS:
        msg = f"layer must be one of {list(LAYERS)}, got {layer!r}"
        raise ValueError(msg)
    count = volumes.slice_count(plane)
    if isinstance(index, bool) or not isinstance(index, int | np.integer) or not 0 <= index < count:
        msg = f"{plane} slice index must be an integer in 0…{count - 1}, got {index!r}"
        raise ValueError(msg)
    centre = [(n - 1) // 2 for n in volumes.ct.GetSize()]
    centre[fusion.slice_axis(volumes.ct, plane=plane)] = int(index)
    ct = fusion.orthogonal_slices(volumes.ct, center_index=centre, planes=(plane,))[plane]
    pet = fusion.orthogonal_slices(volumes.pet, center_index=centre, planes=(plane,))[plane]
    if layer == "fixed":
        return fusion.to_uint8(ct, window=volumes.ct_window)
    if layer == "moving":
        return fusion.to_uint8(pet, window=volumes.pet_window)
    if layer == "checkerboard":
        return fusion.checkerboard(
            ct=fusion.to_uint8(ct, window=volumes.ct_window),
            pet=fusion.to_uint8(pet, window=volumes.pet_window),
            tiles=volumes.tiles,
        )
    alphas = (volumes.alpha_ct, volumes.alpha_pet) if alpha_pet is None else (1.0 - alpha_pet, alpha_pet)
    return fusion.alpha_blend(
        ct=ct,
        pet=pet,
        ct_window=volumes.ct_window,
        pet_window=volumes.pet_window,
        alpha_ct=alphas[0],
        alpha_pet=alphas[1],
    )
