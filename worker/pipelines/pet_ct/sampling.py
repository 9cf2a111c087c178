"""Where the MI passes look: the objects' box, the CT surface's distance map, sampling masks, a slice.

All images are on the working grid (LPS mm); masks are 0/1 uint8. elastix samples a fixed
mask's voxels inside its bounding box, so these keep the sampled regions compact.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk


def largest_component(mask: sitk.Image) -> sitk.Image:
    """The mask's largest connected component (0/1 uint8): the object without isolated noise voxels."""
    return sitk.RelabelComponent(sitk.ConnectedComponent(mask), sortByObjectSize=True) == 1


def overlapping_component(mask: sitk.Image, reference: sitk.Image) -> sitk.Image:
    """The connected component of ``mask`` that overlaps ``reference`` most (0/1 uint8, same grid).

    The CT object is the CT component under the PET activity: the largest CT component can be
    something else — the scanner table spans the whole field of view and may outweigh a small
    object. Without any overlap (a pre-alignment that missed) the largest component is returned.
    """
    labels = sitk.ConnectedComponent(mask)
    label_array = sitk.GetArrayViewFromImage(labels)
    votes = np.bincount(label_array[sitk.GetArrayViewFromImage(reference) > 0], minlength=2)
    votes[0] = 0
    if votes.max() == 0:
        return largest_component(mask)
    return labels == int(np.argmax(votes))


#: Least fraction of its bounding box a sampling mask must fill for elastix's RandomCoordinate
#: sampler, which draws points in that box and gives up ("Could not find enough image samples")
#: after about ten draws per sample; the band around a head-sized surface fills ~4 %.
MIN_BOX_FILL = 0.2


def sampler_for(mask: sitk.Image | None) -> str:
    """elastix sampler for a pass sampled in ``mask`` (None: everywhere).

    ``RandomCoordinate`` (off-grid points, no grid-alignment artifacts) unless the mask fills less
    than :data:`MIN_BOX_FILL` of its bounding box; then ``RandomSparseMask`` (random mask voxels).
    """
    if mask is None:
        return "RandomCoordinate"
    inside = sitk.GetArrayViewFromImage(mask) > 0
    if not inside.any():
        return "RandomCoordinate"  # elastix reports the empty mask
    extent = [
        np.flatnonzero(inside.any(axis=tuple(a for a in range(inside.ndim) if a != axis)))
        for axis in range(inside.ndim)
    ]
    box = np.prod([e[-1] - e[0] + 1 for e in extent], dtype=np.float64)
    return "RandomCoordinate" if inside.sum() / box >= MIN_BOX_FILL else "RandomSparseMask"


def object_box(mask: sitk.Image, *, margin_mm: float) -> tuple[list[int], list[int]]:
    """(index, size) of the voxel box (x, y, z) holding ``mask``'s foreground plus ``margin_mm`` on each side.

    Clipped to the grid; an empty mask gives the whole grid.
    """
    occupied_any = sitk.GetArrayViewFromImage(mask) > 0
    grid = mask.GetSize()
    index, size = [], []
    for axis, (n, spacing) in enumerate(zip(grid, mask.GetSpacing(), strict=True)):  # x, y, z
        occupied = np.flatnonzero(occupied_any.any(axis=tuple(a for a in range(3) if a != 2 - axis)))
        if occupied.size == 0:
            return [0, 0, 0], list(grid)
        pad = int(np.ceil(margin_mm / spacing))
        first, last = max(0, int(occupied[0]) - pad), min(n - 1, int(occupied[-1]) + pad)
        index.append(first)
        size.append(last - first + 1)
    return index, size


def surface_distance(largest: sitk.Image) -> sitk.Image:
    """Signed distance (mm, negative inside) to the surface of ``largest`` (one connected component).

    Without isolated noise voxels the band and region stay compact (elastix samples inside a mask's
    bounding box). One Maurer distance map gives both; it replaced a dilation and an erosion
    (measured 165 → 58 ms on a 100×100×150 mask, the half-size working grid).
    """
    return sitk.SignedMaurerDistanceMap(largest, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)


def band(distance: sitk.Image, width_mm: float | None) -> sitk.Image | None:
    """Voxels within ``width_mm`` of the surface (``distance`` from :func:`surface_distance`), or None (everywhere).

    That is where a binary image has gradient.
    """
    if width_mm is None:
        return None
    return sitk.Abs(distance) <= width_mm


def region(distance: sitk.Image, margin_mm: float | None) -> sitk.Image | None:
    """The object and its surroundings up to ``margin_mm`` outside its surface, or None (everywhere)."""
    if margin_mm is None:
        return None
    return distance <= margin_mm


def central_slice(image: sitk.Image, k: int) -> sitk.Image:
    """Axial slice ``k`` (z index) as a 2D image keeping x/y spacing and origin (LPS mm)."""
    size = list(image.GetSize())
    return sitk.Extract(image, [size[0], size[1], 0], [0, 0, k])
