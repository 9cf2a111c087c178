"""Maximum intensity projection of the MRA along the volume axis closest to the X-ray view direction.

The seed paper selects the reference vessel "on a MIP image reconstructed from a MRA dataset"
(Fig. 1). The MIP here is an axis-aligned (parallel) projection of the voxel array along the
axis whose LPS direction is closest to the C-arm viewing direction (C-arm +z expressed in MRA
LPS), so the selection looks roughly like the DSA. For every MIP pixel the index of the voxel that
carried the maximum is kept: the 3D extraction (the paper's Fig. 2) starts from those voxels.

Array conventions: volumes are numpy arrays in SimpleITK order ``(z, y, x)`` ("array axes"); a
MIP drops one array axis and keeps the other two in order as ``(row, col)``. :class:`VoxelGrid`
maps between array indices and LPS mm exactly as ITK's ``TransformIndexToPhysicalPoint`` does
(``p = origin + direction @ (spacing * (x, y, z))``), vectorised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk


@dataclass(frozen=True)
class VoxelGrid:
    """Geometry of a 3D image: ``shape`` in array order (z, y, x); ``origin``/``spacing`` (mm) and
    ``direction`` (3×3, columns are the LPS directions of the x, y, z index axes) in ITK order."""

    shape: tuple[int, int, int]
    origin: np.ndarray
    spacing: np.ndarray
    direction: np.ndarray

    @classmethod
    def from_image(cls, image: sitk.Image) -> VoxelGrid:
        """Grid of a 3D SimpleITK image (LPS mm)."""
        if image.GetDimension() != 3:
            msg = f"expected a 3D image, got dimension {image.GetDimension()}"
            raise ValueError(msg)
        size = image.GetSize()
        return cls(
            shape=(int(size[2]), int(size[1]), int(size[0])),
            origin=np.asarray(image.GetOrigin(), dtype=np.float64),
            spacing=np.asarray(image.GetSpacing(), dtype=np.float64),
            direction=np.asarray(image.GetDirection(), dtype=np.float64).reshape(3, 3),
        )

    def index_to_lps(self, array_index: np.ndarray) -> np.ndarray:
        """LPS mm (n, 3) of array indices (n, 3) in (z, y, x) order (voxel centres at integers)."""
        ijk = np.asarray(array_index, dtype=np.float64)[:, ::-1]
        return self.origin + (ijk * self.spacing) @ self.direction.T

    def lps_to_index(self, points_mm: np.ndarray) -> np.ndarray:
        """Continuous array indices (n, 3) in (z, y, x) order of LPS points (n, 3) mm."""
        pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        ijk = np.linalg.solve(self.direction * self.spacing, (pts - self.origin).T).T
        return ijk[:, ::-1]

    def axis_direction_lps(self, array_axis: int) -> np.ndarray:
        """Unit LPS direction of increasing index along ``array_axis`` (0 = z, 1 = y, 2 = x)."""
        return self.direction[:, 2 - array_axis]

    def center_lps(self) -> np.ndarray:
        """LPS mm of the volume centre (the centre of the voxel index box)."""
        centre = (np.asarray(self.shape, dtype=np.float64) - 1.0) / 2.0
        return self.index_to_lps(centre[None, :])[0]


@dataclass(frozen=True)
class Mip:
    """A MIP along ``axis`` (array axis of the volume): ``image[r, c]`` is the maximum along the ray
    and ``argmax[r, c]`` the index along ``axis`` of the voxel that carried it."""

    image: np.ndarray
    argmax: np.ndarray
    axis: int

    def voxel_indices(self, pixels: np.ndarray) -> np.ndarray:
        """Array indices (n, 3) (z, y, x) of the maximum voxels of MIP pixels (n, 2) (row, col)."""
        px = np.asarray(pixels, dtype=np.int64).reshape(-1, 2)
        depth = self.argmax[px[:, 0], px[:, 1]]
        return np.insert(px, self.axis, depth, axis=1)

    def pixel_of_index(self, array_index: np.ndarray) -> np.ndarray:
        """MIP pixels (n, 2) (row, col) — continuous — of array indices (n, 3) (z, y, x)."""
        return np.delete(np.atleast_2d(np.asarray(array_index, dtype=np.float64)), self.axis, axis=1)


def closest_axis(*, grid: VoxelGrid, view_direction_lps: np.ndarray) -> int:
    """Array axis (0 = z, 1 = y, 2 = x) whose LPS direction is most nearly parallel (either sign)
    to ``view_direction_lps`` (the C-arm +z axis expressed in MRA LPS)."""
    view = np.asarray(view_direction_lps, dtype=np.float64)
    norm = np.linalg.norm(view)
    if view.shape != (3,) or not np.isfinite(norm) or norm == 0.0:
        msg = f"view_direction_lps must be a finite non-zero 3-vector, got {view_direction_lps!r}"
        raise ValueError(msg)
    cosines = [abs(float(grid.axis_direction_lps(axis) @ view)) / norm for axis in range(3)]
    return int(np.argmax(cosines))


def maximum_intensity_projection(*, volume: np.ndarray, axis: int) -> Mip:
    """MIP of ``volume`` (array order (z, y, x)) along array ``axis``, with the argmax depth map."""
    if volume.ndim != 3:
        msg = f"volume must be 3D, got shape {volume.shape}"
        raise ValueError(msg)
    if axis not in (0, 1, 2):
        msg = f"axis must be 0, 1 or 2, got {axis}"
        raise ValueError(msg)
    argmax = np.argmax(volume, axis=axis)
    image = np.take_along_axis(volume, np.expand_dims(argmax, axis), axis=axis).squeeze(axis)
    return Mip(image=image.astype(np.float32), argmax=argmax.astype(np.int64), axis=axis)
