"""Cubic B-spline evaluation of a 3D volume at the voxels of another grid mapped through an affine map.

Private numba kernel over contiguous float64 arrays; the validated public wrapper is
:func:`worker.pipelines.pet_ct.resample.resample_onto`. The source is given as its cubic B-spline
coefficients, padded by :data:`PAD` mirrored samples on every side, indexed ``[z, y, x]``;
positions are continuous source indices ``(x, y, z)`` (voxel centres at integers), affine in the
output index ``(i, j, k)``: ``c = start + steps · (i, j, k)``.
"""

from __future__ import annotations

import math

from numba import njit, prange

#: Samples of mirrored padding the kernel expects on each side of the coefficient array.
PAD = 2


@njit(cache=True, inline="always")
def _weights(t):
    """The four cubic B-spline weights for fractional offset ``t`` in [0, 1) (taps −1 … +2)."""
    w3 = t * t * t / 6.0
    w0 = 1.0 / 6.0 + 0.5 * t * (t - 1.0) - w3
    w2 = t + w0 - 2.0 * w3
    return w0, 1.0 - w0 - w2 - w3, w2, w3


@njit(cache=True, inline="always")
def _line(flat, p, w0, w1, w2, w3):
    """Weighted sum of the four consecutive coefficients ``flat[p : p + 4]`` (one x row)."""
    return w0 * flat[p] + w1 * flat[p + 1] + w2 * flat[p + 2] + w3 * flat[p + 3]


@njit(cache=True, inline="always")
def _plane(flat, p, sy, wx0, wx1, wx2, wx3, wy0, wy1, wy2, wy3):
    """Weighted sum over the 4×4 coefficients of one z plane starting at flat index ``p`` (row stride ``sy``)."""
    return (
        wy0 * _line(flat, p, wx0, wx1, wx2, wx3)
        + wy1 * _line(flat, p + sy, wx0, wx1, wx2, wx3)
        + wy2 * _line(flat, p + 2 * sy, wx0, wx1, wx2, wx3)
        + wy3 * _line(flat, p + 3 * sy, wx0, wx1, wx2, wx3)
    )


@njit(cache=True, parallel=True)
def resample_bspline3(coefficients, start, steps, size, floor, outside, out):
    """Fill ``out`` (nk, nj, ni) float32 with the cubic B-spline of ``coefficients`` at each mapped voxel.

    ``coefficients``: (nz + 2·PAD, ny + 2·PAD, nx + 2·PAD) float64, the B-spline coefficients of
    the (nx, ny, nz) source, mirror-padded. ``start`` (3,): the continuous source index (x, y, z)
    of output voxel (0, 0, 0); ``steps`` (3, 3): column ``a`` is the change of that index per unit
    step of output index axis ``a`` (i, j, k). ``size`` (3,): (nx, ny, nz). An output voxel whose
    continuous index lies outside [−0.5, n − 0.5) on any axis (ITK's inside-buffer rule) gets
    ``outside``; inside, values below ``floor`` are raised to ``floor``. Rows are split over threads by ``k``.
    """
    nk, nj, ni = out.shape
    sy = coefficients.shape[2]
    sz = coefficients.shape[1] * sy
    flat = coefficients.ravel()
    hx, hy, hz = size[0] - 0.5, size[1] - 0.5, size[2] - 0.5
    for k in prange(nk):
        for j in range(nj):
            rx = start[0] + steps[0, 1] * j + steps[0, 2] * k
            ry = start[1] + steps[1, 1] * j + steps[1, 2] * k
            rz = start[2] + steps[2, 1] * j + steps[2, 2] * k
            for i in range(ni):
                x = rx + steps[0, 0] * i
                y = ry + steps[1, 0] * i
                z = rz + steps[2, 0] * i
                if not (-0.5 <= x < hx and -0.5 <= y < hy and -0.5 <= z < hz):
                    out[k, j, i] = outside
                    continue
                fx, fy, fz = math.floor(x), math.floor(y), math.floor(z)
                p = (int(fz) + PAD - 1) * sz + (int(fy) + PAD - 1) * sy + int(fx) + PAD - 1
                wx0, wx1, wx2, wx3 = _weights(x - fx)
                wy0, wy1, wy2, wy3 = _weights(y - fy)
                wz0, wz1, wz2, wz3 = _weights(z - fz)
                total = (
                    wz0 * _plane(flat, p, sy, wx0, wx1, wx2, wx3, wy0, wy1, wy2, wy3)
                    + wz1 * _plane(flat, p + sz, sy, wx0, wx1, wx2, wx3, wy0, wy1, wy2, wy3)
                    + wz2 * _plane(flat, p + 2 * sz, sy, wx0, wx1, wx2, wx3, wy0, wy1, wy2, wy3)
                    + wz3 * _plane(flat, p + 3 * sz, sy, wx0, wx1, wx2, wx3, wy0, wy1, wy2, wy3)
                )
                out[k, j, i] = max(total, floor)
