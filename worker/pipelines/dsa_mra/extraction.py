"""3D extraction of the vessel selected on the MIP (the seed paper's Fig. 2).

"The comparison of the segmented MIP image resulting from the selection with all the MRA slices
enables us to extract the vascular structure": every selected MIP pixel names the voxel that
carried its maximum (:class:`~worker.pipelines.dsa_mra.mip.Mip` ``argmax``). Those voxels are
grown in 3D (``connectivity`` 6 or 26) through voxels that

- lie under the selection (its footprint along the MIP axis, dilated by ``footprint_margin_px``
  so the vessel wall is not cut where the 2D region edge was drawn), and
- match the MIP value of their own ray: ``f(v) >= M(p) − tolerance · (M(p) − background)``, with
  ``M(p)`` the MIP value of the voxel's pixel (for the dilated margin, the largest MIP value of
  the selection within the margin) and ``background`` the median of the whole volume (mostly
  non-vessel voxels in an angiogram).

The tolerance is tight (a quarter of the contrast by default): the result is the *seed set* of the
fuzzy-connectedness reconstruction, which recovers the vessel wall; a loose tolerance would let
bright non-vessel tissue that touches the vessel (skin, fat) into the seeds and so into the
affinity statistics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from worker.pipelines.dsa_mra.mip import Mip


@dataclass(frozen=True)
class ExtractionSettings:
    """Settings of the 3D extraction (fraction of the contrast, voxel connectivity, pixels)."""

    tolerance: float = 0.25
    connectivity: int = 26
    footprint_margin_px: int = 1

    def to_dict(self) -> dict[str, float]:
        """JSON form for the job report."""
        return asdict(self)


@dataclass(frozen=True)
class Extraction:
    """``mask``: extracted voxels (bool, volume shape); ``ray_maxima``: (n, 3) array indices of the
    MIP-maximum voxels of the selected pixels; ``threshold``: the per-pixel intensity threshold
    (MIP shape, ``inf`` outside the dilated selection)."""

    mask: np.ndarray
    ray_maxima: np.ndarray
    threshold: np.ndarray


def footprint(*, mip: Mip, selection: np.ndarray, shape: tuple[int, int, int], margin_px: int) -> np.ndarray:
    """Bool volume of the voxels whose MIP pixel is in ``selection`` dilated by ``margin_px`` (8-connected)."""
    region = np.asarray(selection, dtype=bool)
    if margin_px > 0:
        region = ndimage.binary_dilation(region, structure=np.ones((3, 3), dtype=bool), iterations=margin_px)
    return np.broadcast_to(np.expand_dims(region, mip.axis), shape)


def extract_vessel(*, volume: np.ndarray, mip: Mip, selection: np.ndarray, settings: ExtractionSettings) -> Extraction:
    """Voxels of the vessel selected on ``mip`` (``selection``: bool, MIP shape) in ``volume`` (z, y, x)."""
    if settings.connectivity not in (6, 26):
        msg = f"connectivity must be 6 or 26, got {settings.connectivity}"
        raise ValueError(msg)
    select = np.asarray(selection, dtype=bool)
    if select.shape != mip.image.shape or not select.any():
        msg = f"selection must be a non-empty mask of the MIP shape {mip.image.shape}, got {select.shape}"
        raise ValueError(msg)
    pixels = np.argwhere(select)
    maxima = mip.voxel_indices(pixels)
    background = float(np.median(volume))
    level = np.where(select, mip.image, -np.inf)
    if settings.footprint_margin_px > 0:
        size = 2 * settings.footprint_margin_px + 1
        level = ndimage.grey_dilation(level, size=(size, size))
    inside = np.isfinite(level)
    threshold = np.full(level.shape, np.inf)
    threshold[inside] = level[inside] - settings.tolerance * (level[inside] - background)
    candidates = volume >= np.expand_dims(threshold, mip.axis)
    structure = ndimage.generate_binary_structure(3, 1 if settings.connectivity == 6 else 3)
    components, _ = ndimage.label(candidates, structure=structure)
    hit = np.unique(components[tuple(maxima.T)])
    mask = np.isin(components, hit[hit > 0])
    return Extraction(mask=mask, ray_maxima=maxima, threshold=threshold)
