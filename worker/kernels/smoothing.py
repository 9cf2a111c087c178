"""Fused, row-parallel kernel of the smooth registration energy: soft projection, block mean, blur, residual, adjoint.

One call does on a 2D grid what ``worker.pipelines.dsa_mra.energy.SmoothEnergy`` needs per view
and evaluation: the soft binary projection ``1 − exp(−κ·D)`` of the splatted density D, its
``ratio``×``ratio`` block mean onto the level's grid, the truncated Gaussian blur (zero outside
the grid, as ``scipy.ndimage.gaussian_filter(mode="constant")`` with the same weights), the
residual against the blurred DSA mask and its sum of squares, the blur of the residual (the
blur is symmetric, so it is its own adjoint) and the gradient field on the splat grid. Rows are
shared over numba's threads (``parallel=True``: never call it in a process that forks workers
afterwards, docs/hazards.md; the Celery pool children run it).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def _blur(src, weights, tmp, out):
    """``out`` = separable Gaussian ``weights`` (odd length 2r+1) along axis 0 then axis 1 of ``src``; 0 outside."""
    h, w = src.shape
    radius = (len(weights) - 1) // 2
    for i in prange(h):  # along axis 0: whole rows multiply-added
        for j in range(w):
            tmp[i, j] = 0.0
        for k in range(max(0, i - radius), min(h, i + radius + 1)):
            wk = weights[k - i + radius]
            for j in range(w):
                tmp[i, j] += wk * src[k, j]
    for i in prange(h):  # along axis 1: out[i, j] = Σ_d weights[d + r] · tmp[i, j + d]
        for j in range(w):
            out[i, j] = 0.0
        for d in range(-radius, radius + 1):
            wd = weights[d + radius]
            for j in range(max(0, -d), min(w, w - d)):
                out[i, j] += wd * tmp[i, j + d]


@njit(cache=True, parallel=True)
def soft_residual(density, ratio, saturation, target, weights, field_scale, field, coarse, tmp, blurred):
    """Σ (target − G*B(1 − e^(−κD)))²; ``field`` (splat grid) receives ``field_scale``·Bᵀ(G*residual)·e^(−κD).

    ``density`` (h·ratio, w·ratio): splatted D; ``target`` (h, w): the blurred DSA mask; B the
    ``ratio`` block mean; ``weights`` the 1D Gaussian; ``saturation`` κ. ``coarse``, ``tmp`` and
    ``blurred`` are (h, w) scratch arrays; Bᵀ spreads a grid value over its block divided by
    ratio². With ``field_scale = −2κ/norm``, ``field`` is ∂(Σ residual²/norm)/∂D.
    """
    h, w = target.shape
    inverse = 1.0 / (ratio * ratio)
    for i in prange(h):
        for j in range(w):
            coarse[i, j] = 0.0
        for a in range(ratio):
            y = i * ratio + a
            for j in range(w):
                for b in range(ratio):
                    x = j * ratio + b
                    if density[y, x] == 0.0:  # most of the grid: nothing projected there
                        field[y, x] = 1.0
                    else:
                        transparent = math.exp(-saturation * density[y, x])
                        field[y, x] = transparent
                        coarse[i, j] += (1.0 - transparent) * inverse
    _blur(coarse, weights, tmp, blurred)
    row_sums = np.zeros(h)  # summed in row order below: the same total whatever the thread count
    for i in prange(h):
        for j in range(w):
            residual = target[i, j] - blurred[i, j]
            blurred[i, j] = residual
            row_sums[i] += residual * residual
    _blur(blurred, weights, tmp, coarse)
    for i in prange(h):
        for a in range(ratio):
            y = i * ratio + a
            for j in range(w):
                value = field_scale * coarse[i, j] * inverse
                for b in range(ratio):
                    field[y, j * ratio + b] *= value
    return row_sums.sum()
