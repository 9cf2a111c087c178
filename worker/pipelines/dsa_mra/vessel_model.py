"""The reconstructed MRA vessel handed from reconstruction (engineer B) to projection (engineer A).

Points are voxel centres in MRA LPS mm; the projection splats each point with a footprint sized
from ``voxel_size_mm`` and its depth in the C-arm frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VesselModel:
    """``points_mm``: (n, 3) float64 voxel centres, MRA LPS mm. ``voxel_size_mm``: (3,) MRA spacing
    (mm). ``membership``: (n,) float32 fuzzy-connectedness strength in [0, 1]."""

    points_mm: np.ndarray
    voxel_size_mm: np.ndarray
    membership: np.ndarray

    def __post_init__(self) -> None:
        points = np.ascontiguousarray(self.points_mm, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            msg = f"points_mm must have shape (n, 3) with n >= 1, got {points.shape}"
            raise ValueError(msg)
        if not np.all(np.isfinite(points)):
            msg = "points_mm must be finite, got NaN or infinite values"
            raise ValueError(msg)
        voxel = np.asarray(self.voxel_size_mm, dtype=np.float64).reshape(-1)
        if voxel.shape != (3,) or not np.all(voxel > 0):
            msg = f"voxel_size_mm must be 3 positive numbers (mm), got {self.voxel_size_mm}"
            raise ValueError(msg)
        membership = np.ascontiguousarray(self.membership, dtype=np.float32).reshape(-1)
        if membership.shape != (len(points),):
            msg = f"membership must have one value per point ({len(points)}), got shape {membership.shape}"
            raise ValueError(msg)
        object.__setattr__(self, "points_mm", points)
        object.__setattr__(self, "voxel_size_mm", voxel)
        object.__setattr__(self, "membership", membership)
