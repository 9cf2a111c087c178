"""Conic (perspective) projection kernels: binary splatting, smooth point score, ray-cast DRR.

Private numba kernels over contiguous float64/uint8 arrays; the validated public wrappers are in
``worker.pipelines.dsa_mra.projection`` and ``worker.pipelines.dsa_mra.energy``. Intrinsics are
passed as ``(fu, fv, cu, cv)`` with ``fu = SID/du`` and ``fv = SID/dv`` (pixels), a pose as the
3×3 rotation ``rot`` and translation ``trans`` of MRA LPS mm → C-arm mm (CONTRACT.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def splat_binary(points, rot, trans, half_extent, fu, fv, cu, cv, out):
    """Set to 1 in ``out`` (H, W) uint8 the footprint of every point of ``points`` (n, 3) LPS mm.

    A point's footprint is the axis-aligned pixel rectangle covering the perspective image of its
    voxel box: half-widths ``fu·hx/z`` and ``fv·hy/z`` pixels, where ``hx``, ``hy`` are the box's
    half extents along the C-arm x, y axes (``half_extent`` (3,), mm, already rotated into the
    C-arm frame) and ``z`` its depth. Pixels whose centres fall inside the rectangle are set; a
    rectangle narrower than a pixel still sets the pixel holding its centre. Points with z ≤ 0 are
    skipped. Returns the number of points that landed at least partly inside the image.
    """
    rows, cols = out.shape
    landed = 0
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        x = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz + trans[0]
        y = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz + trans[1]
        z = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz + trans[2]
        if z <= 0.0:
            continue
        u = cu + fu * x / z
        v = cv + fv * y / z
        hu = fu * half_extent[0] / z
        hv = fv * half_extent[1] / z
        u0 = int(math.ceil(u - hu))
        u1 = int(math.floor(u + hu))
        v0 = int(math.ceil(v - hv))
        v1 = int(math.floor(v + hv))
        if u1 < u0:
            u0 = int(math.floor(u + 0.5))
            u1 = u0
        if v1 < v0:
            v0 = int(math.floor(v + 0.5))
            v1 = v0
        if u1 < 0 or v1 < 0 or u0 >= cols or v0 >= rows:
            continue
        landed += 1
        for vv in range(max(v0, 0), min(v1, rows - 1) + 1):
            for uu in range(max(u0, 0), min(u1, cols - 1) + 1):
                out[vv, uu] = 1
    return landed


@njit(cache=True)
def mismatch_count(a, b):
    """Σ (a − b)² over two binary (H, W) uint8 images: the number of pixels where they differ."""
    rows, cols = a.shape
    total = 0
    for r in range(rows):
        for c in range(cols):
            if a[r, c] != b[r, c]:
                total += 1
    return total


@njit(cache=True)
def score_and_gradient(points, weights, rot, drot, centre, trans, fu, fv, cu, cv, scale, score, grad):
    """Weighted mean of a score image at the projected points, and its gradient in six pose parameters.

    ``points`` (n, 3): the points in the C-arm frame at the reference pose, minus ``centre`` (mm).
    The current pose maps them to ``q = rot·p + centre + trans``. ``drot`` (3, 3, 3) holds
    ∂rot/∂θ, ∂rot/∂φ, ∂rot/∂ψ (per radian). ``score`` (h, w) is sampled bilinearly at
    ``(u, v)·scale`` (``scale`` = score-image pixels per detector pixel; the image is a reduced
    copy of the detector grid whose pixel centres sit at ``(k + 0.5)/scale − 0.5``). Points
    outside the image or at z ≤ 0 score 0 with zero gradient. ``grad`` (6,) receives
    ∂mean/∂(tx, ty, tz) per mm and ∂mean/∂(θ, φ, ψ) per radian. Returns the mean.
    """
    rows, cols = score.shape
    for k in range(6):
        grad[k] = 0.0
    total_w = 0.0
    total = 0.0
    for i in range(points.shape[0]):
        w = weights[i]
        total_w += w
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        x = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz + centre[0] + trans[0]
        y = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz + centre[1] + trans[1]
        z = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz + centre[2] + trans[2]
        if z <= 0.0:
            continue
        u = cu + fu * x / z
        v = cv + fv * y / z
        su = (u + 0.5) * scale - 0.5
        sv = (v + 0.5) * scale - 0.5
        c0 = int(math.floor(su))
        r0 = int(math.floor(sv))
        if c0 < 0 or r0 < 0 or c0 + 1 >= cols or r0 + 1 >= rows:
            continue
        fc = su - c0
        fr = sv - r0
        s00 = score[r0, c0]
        s01 = score[r0, c0 + 1]
        s10 = score[r0 + 1, c0]
        s11 = score[r0 + 1, c0 + 1]
        value = (1 - fr) * ((1 - fc) * s00 + fc * s01) + fr * ((1 - fc) * s10 + fc * s11)
        total += w * value
        ds_du = ((1 - fr) * (s01 - s00) + fr * (s11 - s10)) * scale
        ds_dv = ((1 - fc) * (s10 - s00) + fc * (s11 - s01)) * scale
        # d(u, v)/d(x, y, z)
        gx = w * ds_du * fu / z
        gy = w * ds_dv * fv / z
        gz = -w * (ds_du * fu * x + ds_dv * fv * y) / (z * z)
        grad[0] += gx
        grad[1] += gy
        grad[2] += gz
        for k in range(3):
            dx = drot[k, 0, 0] * px + drot[k, 0, 1] * py + drot[k, 0, 2] * pz
            dy = drot[k, 1, 0] * px + drot[k, 1, 1] * py + drot[k, 1, 2] * pz
            dz = drot[k, 2, 0] * px + drot[k, 2, 1] * py + drot[k, 2, 2] * pz
            grad[3 + k] += gx * dx + gy * dy + gz * dz
    if total_w <= 0.0:
        return 0.0
    for k in range(6):
        grad[k] /= total_w
    return total / total_w


@njit(cache=True)
def raycast(volume, index_rot, index_trans, fu, fv, cu, cv, step, stride, out_sum, out_max):
    """Conic ray-cast of ``volume`` (nz, ny, nx) float32 through the detector pixels.

    Output pixel (r, c) of ``out_sum``/``out_max`` (h, w) is detector pixel
    ``(u, v) = ((c + 0.5)·stride − 0.5, (r + 0.5)·stride − 0.5)``. A C-arm point q (mm) has
    continuous voxel index (x, y, z) = ``index_rot·q + index_trans``. Each ray from the source is
    clipped to the volume's index box and sampled every ``step`` mm with trilinear interpolation;
    ``out_sum`` receives the line integral (value·mm), ``out_max`` the maximum (a conic MIP;
    0 where the ray misses the volume).
    """
    nz, ny, nx = volume.shape
    rows, cols = out_sum.shape
    upper = (nx - 1.0, ny - 1.0, nz - 1.0)
    for r in range(rows):
        for c in range(cols):
            u = (c + 0.5) * stride - 0.5
            v = (r + 0.5) * stride - 0.5
            dx = (u - cu) / fu
            dy = (v - cv) / fv
            norm = math.sqrt(dx * dx + dy * dy + 1.0)
            dx /= norm
            dy /= norm
            dz = 1.0 / norm
            s_lo = 0.0
            s_hi = 1e9
            for a in range(3):
                o = index_trans[a]
                d = index_rot[a, 0] * dx + index_rot[a, 1] * dy + index_rot[a, 2] * dz
                if abs(d) < 1e-12:
                    if o < 0.0 or o > upper[a]:
                        s_hi = -1.0
                    continue
                s0 = (0.0 - o) / d
                s1 = (upper[a] - o) / d
                if s0 > s1:
                    s0, s1 = s1, s0
                s_lo = max(s_lo, s0)
                s_hi = min(s_hi, s1)
            acc = 0.0
            peak = 0.0
            if s_hi > s_lo:
                n = int((s_hi - s_lo) / step) + 1
                for k in range(n):
                    s = s_lo + (k + 0.5) * step
                    if s > s_hi:
                        break
                    qx, qy, qz = s * dx, s * dy, s * dz
                    ix = index_rot[0, 0] * qx + index_rot[0, 1] * qy + index_rot[0, 2] * qz + index_trans[0]
                    iy = index_rot[1, 0] * qx + index_rot[1, 1] * qy + index_rot[1, 2] * qz + index_trans[1]
                    iz = index_rot[2, 0] * qx + index_rot[2, 1] * qy + index_rot[2, 2] * qz + index_trans[2]
                    x0 = min(max(int(math.floor(ix)), 0), nx - 2)
                    y0 = min(max(int(math.floor(iy)), 0), ny - 2)
                    z0 = min(max(int(math.floor(iz)), 0), nz - 2)
                    fx = min(max(ix - x0, 0.0), 1.0)
                    fy = min(max(iy - y0, 0.0), 1.0)
                    fz = min(max(iz - z0, 0.0), 1.0)
                    c00 = volume[z0, y0, x0] * (1 - fx) + volume[z0, y0, x0 + 1] * fx
                    c01 = volume[z0, y0 + 1, x0] * (1 - fx) + volume[z0, y0 + 1, x0 + 1] * fx
                    c10 = volume[z0 + 1, y0, x0] * (1 - fx) + volume[z0 + 1, y0, x0 + 1] * fx
                    c11 = volume[z0 + 1, y0 + 1, x0] * (1 - fx) + volume[z0 + 1, y0 + 1, x0 + 1] * fx
                    value = (c00 * (1 - fy) + c01 * fy) * (1 - fz) + (c10 * (1 - fy) + c11 * fy) * fz
                    acc += value
                    if value > peak:
                        peak = value
            out_sum[r, c] = acc * step
            out_max[r, c] = peak
