"""Fuzzy connectedness of a bright vessel from seed voxels (Udupa & Samarasekera, the paper's [12]).

Affinity between 6-adjacent voxels c, d with intensities f(c), f(d):

    μ(c, d) = exp(−½ (|f(c) − f(d)| / σ_h)²) · φ((f(c) + f(d)) / 2),
    φ(a) = 1 if a ≥ m else exp(−½ ((a − m) / s)²)

— a homogeneity term (neighbours of similar intensity hang together) times a feature term (the
pair looks like the seed voxels: mean m, spread s). The feature term is one-sided: in a TOF MRA a
pair brighter than the seed mean is still vessel (the bright lumen centre), so only pairs darker
than the seed mean are penalised — a choice, since the paper only cites [12]. The strength of a
path is its smallest affinity, the connectedness of a voxel the largest strength over all paths
from the seeds (seeds have connectedness 1), computed by max–min Dijkstra propagation
(:mod:`worker.kernels.fuzzy`).

m and s are the mean and standard deviation of the seed intensities; σ_h is the root mean
square of the intensity differences between 6-adjacent seed voxels (the noise and texture
inside the vessel). Both spreads can be scaled by a setting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import worker.kernels  # noqa: F401  (sets NUMBA_CACHE_DIR before the kernel compiles)
from worker.kernels.fuzzy import fuzzy_connectedness_kernel


@dataclass(frozen=True)
class AffinityParameters:
    """Affinity parameters in image intensity units: seed mean ``mean``, feature spread
    ``sigma_feature`` (s) and homogeneity spread ``sigma_homogeneity`` (σ_h)."""

    mean: float
    sigma_feature: float
    sigma_homogeneity: float

    def to_dict(self) -> dict[str, float]:
        """JSON form for the job report."""
        return {"mean": self.mean, "sigma_feature": self.sigma_feature, "sigma_homogeneity": self.sigma_homogeneity}


def estimate_affinity(
    *, volume: np.ndarray, seeds: np.ndarray, feature_scale: float = 1.0, homogeneity_scale: float = 1.0
) -> AffinityParameters:
    """Affinity parameters from the seed voxels (``seeds``: bool mask, volume shape).

    ``feature_scale`` and ``homogeneity_scale`` multiply s and σ_h (dimensionless).
    """
    mask = np.asarray(seeds, dtype=bool)
    if mask.shape != volume.shape:
        msg = f"seeds must have the volume shape {volume.shape}, got {mask.shape}"
        raise ValueError(msg)
    if mask.sum() < 2:
        msg = f"need at least 2 seed voxels to estimate the affinity, got {int(mask.sum())}"
        raise ValueError(msg)
    values = np.asarray(volume, dtype=np.float64)
    inside = values[mask]
    differences = []
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        both = mask[tuple(lo)] & mask[tuple(hi)]
        differences.append((values[tuple(hi)] - values[tuple(lo)])[both])
    diffs = np.concatenate(differences)
    floor = max(1e-6 * float(np.abs(inside).max()), np.finfo(np.float64).tiny)
    spread = float(inside.std())
    sigma_h = float(np.sqrt(np.mean(diffs**2))) if len(diffs) else spread
    return AffinityParameters(
        mean=float(inside.mean()),
        sigma_feature=max(feature_scale * spread, floor),
        sigma_homogeneity=max(homogeneity_scale * sigma_h, floor),
    )


def fuzzy_connectedness(
    *, volume: np.ndarray, seeds: np.ndarray, affinity: AffinityParameters, min_strength: float = 0.0
) -> np.ndarray:
    """Connectedness map (float32 in [0, 1], volume shape) of every voxel to the ``seeds`` (bool mask).

    ``min_strength`` stops the propagation below that connectedness (those voxels stay 0): the map
    is exact wherever it is ≥ ``min_strength``, and exact everywhere with the default 0.
    """
    mask = np.asarray(seeds, dtype=bool)
    if volume.ndim != 3 or mask.shape != volume.shape:
        msg = f"volume must be 3D and seeds of its shape, got {volume.shape} and {mask.shape}"
        raise ValueError(msg)
    if not mask.any():
        msg = "seeds must hold at least one voxel, got an empty mask"
        raise ValueError(msg)
    if not 0.0 <= min_strength <= 1.0:
        msg = f"min_strength must be in [0, 1], got {min_strength}"
        raise ValueError(msg)
    return fuzzy_connectedness_kernel(
        np.ascontiguousarray(volume, dtype=np.float64),
        np.flatnonzero(mask).astype(np.int64),
        float(affinity.mean),
        float(affinity.sigma_feature),
        float(affinity.sigma_homogeneity),
        float(min_strength),
    )
