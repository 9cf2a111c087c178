"""Fuzzy-connectedness reconstruction of the extracted vessel into the :class:`VesselModel`.

The extracted voxels (:mod:`~worker.pipelines.dsa_mra.extraction`) seed the fuzzy connectedness
(:mod:`~worker.pipelines.dsa_mra.fuzzy_connectedness`); the vessel is every voxel whose
connectedness is at least ``threshold``, that lies under the MIP selection footprint (dilated
by ``footprint_margin_px``) and within ``wall_voxels`` 6-connected steps of the extracted core, so
the reconstruction refines the selected vessel's wall instead of spreading into the rest of the
tree or into bright tissue the vessel touches.

The defaults (``feature_scale`` 3, ``homogeneity_scale`` 4, ``threshold`` 0.3: the wall's
partial-volume voxels join; ``wall_voxels`` 1: a vessel along the skin shell does not leak into it)
were chosen on the phantoms (benchmarks/README.md, "dsa-mra method settings"). The report records the settings used.
The model's points are the voxel centres in MRA LPS mm (``VoxelGrid.index_to_lps``, i.e. ITK's
``origin + direction @ (spacing * index)``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy import ndimage

from worker.pipelines.dsa_mra.fuzzy_connectedness import AffinityParameters, estimate_affinity, fuzzy_connectedness
from worker.pipelines.dsa_mra.mip import VoxelGrid
from worker.pipelines.dsa_mra.vessel_model import VesselModel


@dataclass(frozen=True)
class ReconstructionSettings:
    """Connectedness ``threshold`` in [0, 1], the affinity spread multipliers (dimensionless) and
    ``wall_voxels``, how many 6-connected voxel steps the vessel may extend from the extracted core."""

    threshold: float = 0.3
    feature_scale: float = 3.0
    homogeneity_scale: float = 4.0
    wall_voxels: int = 1

    def to_dict(self) -> dict[str, float]:
        """JSON form for the job report."""
        return asdict(self)


@dataclass(frozen=True)
class Reconstruction:
    """The vessel model plus what built it: bool ``mask`` and float32 ``connectedness`` (volume
    shape), the affinity parameters used."""

    model: VesselModel
    mask: np.ndarray
    connectedness: np.ndarray
    affinity: AffinityParameters


def reconstruct_vessel(
    *,
    volume: np.ndarray,
    grid: VoxelGrid,
    seeds: np.ndarray,
    domain: np.ndarray,
    settings: ReconstructionSettings,
) -> Reconstruction:
    """Reconstruct the vessel grown from ``seeds`` (bool, volume shape) inside ``domain`` (bool).

    ``volume`` is in array order (z, y, x) on ``grid``. Raises ``ValueError`` when no voxel passes.
    """
    if not 0.0 < settings.threshold <= 1.0:
        msg = f"threshold must be in (0, 1], got {settings.threshold}"
        raise ValueError(msg)
    if settings.wall_voxels < 0:
        msg = f"wall_voxels must be >= 0, got {settings.wall_voxels}"
        raise ValueError(msg)
    affinity = estimate_affinity(
        volume=volume,
        seeds=seeds,
        feature_scale=settings.feature_scale,
        homogeneity_scale=settings.homogeneity_scale,
    )
    strength = fuzzy_connectedness(volume=volume, seeds=seeds, affinity=affinity, min_strength=settings.threshold)
    mask = (strength >= settings.threshold) & domain
    if settings.wall_voxels > 0:
        mask &= ndimage.binary_dilation(seeds, iterations=settings.wall_voxels)
    else:
        mask &= seeds
    index = np.argwhere(mask)
    if len(index) == 0:
        msg = f"no voxel reaches the connectedness threshold {settings.threshold}"
        raise ValueError(msg)
    model = VesselModel(
        points_mm=grid.index_to_lps(index),
        voxel_size_mm=grid.spacing.copy(),
        membership=strength[mask],
    )
    return Reconstruction(model=model, mask=mask, connectedness=strength, affinity=affinity)
