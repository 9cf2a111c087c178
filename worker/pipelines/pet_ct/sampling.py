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


def object_box(*objects: sitk.Image, margin_mm: float) -> tuple[list[int], list[int]]:
    """(index, size) of the voxel box holding every ``objects`` mask plus ``margin_mm`` on each side.

    All masks share one grid; the box is clipped to it. An empty union gives the whole grid.
    """
    union = np.zeros(sitk.GetArrayViewFromImage(objects[0]).shape, dtype=bool)
    for mask in objects:
        union |= sitk.GetArrayViewFromImage(mask) > 0
    grid = objects[0].GetSize()
    index, size = [], []
    for axis, (n, spacing) in enumerate(zip(grid, objects[0].GetSpacing(), strict=True)):  # x, y, z
        occupied = np.flatnonzero(union.any(axis=tuple(a for a in range(3) if a != 2 - axis)))
        if occupied.size == 0:
            return [0, 0, 0], list(grid)
        pad = int(np.ceil(margin_mm / spacing))
        first, last = max(0, int(occupied[0]) - pad), min(n - 1, int(occupied[-1]) + pad)
        index.append(first)
        size.append(last - first + 1)
    return index, size


def surface_distance(largest: sitk.Image) -> sitk.Image:
    """Signed distance (mm, negative inside) to the surface of ``largest`` (:func:`largest_component`).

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
