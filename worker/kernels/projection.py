"""Conic (perspective) projection kernels: binary splatting, soft density splat and its gradient, ray-cast DRR.

Private numba kernels over contiguous float64/uint8 arrays; the validated public wrappers are in
``worker.pipelines.dsa_mra.projection`` and ``worker.pipelines.dsa_mra.energy``. Intrinsics are
passed as ``(fu, fv, cu, cv)`` with ``fu = SID/du`` and ``fv = SID/dv`` (pixels), a pose as the
3×3 rotation ``rot`` and translation ``trans`` of MRA LPS mm → C-arm mm (docs/api.md).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

#: Fixed chunks of points :func:`gather_gradient` shares over threads (partial sums added in order).
GATHER_CHUNKS = 16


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


@njit(cache=True, inline="always")
def _project(points, i, rot, centre, trans, fu, fv, cu, cv):
    """C-arm (x, y, z) and pixel (u, v) of ``points[i]`` moved by ``q = rot·p + centre + trans``."""
    px, py, pz = points[i, 0], points[i, 1], points[i, 2]
    x = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz + centre[0] + trans[0]
    y = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz + centre[1] + trans[1]
    z = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz + centre[2] + trans[2]
    if z <= 0.0:
        return x, y, z, 0.0, 0.0
    return x, y, z, cu + fu * x / z, cv + fv * y / z


@njit(cache=True, inline="always")
def _overlap(centre, half, k):
    """Overlap length of [centre − half, centre + half] with pixel [k − 0.5, k + 0.5], and its
    derivatives with respect to ``centre`` and ``half``."""
    lo_edge = centre - half > k - 0.5
    hi_edge = centre + half < k + 0.5
    lo = centre - half if lo_edge else k - 0.5
    hi = centre + half if hi_edge else k + 0.5
    if hi <= lo:
        return 0.0, 0.0, 0.0
    d_centre = (1.0 if hi_edge else 0.0) - (1.0 if lo_edge else 0.0)
    d_half = (1.0 if hi_edge else 0.0) + (1.0 if lo_edge else 0.0)
    return hi - lo, d_centre, d_half


@njit(cache=True, inline="always")
def _footprint(u, v, z, fu, fv, scale, half_x, half_y, rows, cols):
    """A point's footprint on a grid ``scale`` times the detector's: centre (su, sv) and half widths
    (hu, hv) in grid pixels, and the clipped pixel range c0..c1 × r0..r1 it may overlap."""
    su = (u + 0.5) * scale - 0.5
    sv = (v + 0.5) * scale - 0.5
    hu = fu * half_x * scale / z
    hv = fv * half_y * scale / z
    c0 = max(int(math.floor(su - hu + 0.5)), 0)
    c1 = min(int(math.floor(su + hu + 0.5)), cols - 1)
    r0 = max(int(math.floor(sv - hv + 0.5)), 0)
    r1 = min(int(math.floor(sv + hv + 0.5)), rows - 1)
    return su, sv, hu, hv, c0, c1, r0, r1


@njit(cache=True)
def splat_density(points, weights, rot, centre, trans, fu, fv, cu, cv, scale, half_x, half_y, density):
    """Add to ``density`` (h, w) the area each point's footprint rectangle covers in every grid pixel.

    ``points`` (n, 3): C-arm points at the reference pose minus ``centre`` (mm); the current pose
    maps them to ``q = rot·p + centre + trans``. The grid is the detector reduced by ``1/scale``
    (grid pixel k is centred on detector pixel ``(k + 0.5)/scale − 0.5``). A point's footprint is
    the rectangle of half widths ``fu·half_x·scale/z`` × ``fv·half_y·scale/z`` grid pixels
    (``half_x``, ``half_y``: its voxel's half extents along C-arm x, y, mm) centred on its
    projection; pixel (r, c) gets ``weights[i]`` × the overlap area (grid pixels²). So a pixel
    inside the shadow of k stacked voxels has density k. Points at z ≤ 0 add nothing. Returns
    ``(total, inside)``: the weighted footprint area of all points (z > 0) and the part of it that
    fell on the grid.
    """
    rows, cols = density.shape
    total = 0.0
    inside = 0.0
    for i in range(points.shape[0]):
        x, y, z, u, v = _project(points, i, rot, centre, trans, fu, fv, cu, cv)
        if z <= 0.0:
            continue
        su, sv, hu, hv, c0, c1, r0, r1 = _footprint(u, v, z, fu, fv, scale, half_x, half_y, rows, cols)
        total += weights[i] * 4.0 * hu * hv
        for r in range(r0, r1 + 1):
            ov, _, _ = _overlap(sv, hv, r)
            if ov == 0.0:
                continue
            for c in range(c0, c1 + 1):
                ou, _, _ = _overlap(su, hu, c)
                density[r, c] += weights[i] * ou * ov
                inside += weights[i] * ou * ov
    return total, inside


@njit(cache=True, parallel=True)
def gather_gradient(points, weights, rot, drot, centre, trans, fu, fv, cu, cv, scale, half_x, half_y, field, grad):
    """Gradient of ``Σ_pixels field·density`` (density as built by :func:`splat_density`).

    ``field`` (h, w) is ∂E/∂density on the grid, so the result is ∂E/∂pose by the chain rule
    through the footprint overlaps, their 1/z size and the perspective projection. ``drot``
    (3, 3, 3) holds ∂rot/∂θ, ∂rot/∂φ, ∂rot/∂ψ (per radian). ``grad`` (8,) receives ∂E/∂(tx, ty,
    tz) per mm, ∂E/∂(θ, φ, ψ) per radian with the footprint sizes held fixed, and ∂E/∂half_x,
    ∂E/∂half_y per mm (the caller adds the footprint's own dependence on the rotation).
    The points are shared over numba's threads in ``GATHER_CHUNKS`` fixed chunks whose partial
    sums are added in order, so the result does not depend on the thread count.
    """
    rows, cols = field.shape
    n = points.shape[0]
    partial = np.zeros((GATHER_CHUNKS, 8))
    for chunk in prange(GATHER_CHUNKS):
        for i in range(chunk * n // GATHER_CHUNKS, (chunk + 1) * n // GATHER_CHUNKS):
            _gather_point(
                points,
                weights,
                i,
                rot,
                drot,
                centre,
                trans,
                fu,
                fv,
                cu,
                cv,
                scale,
                half_x,
                half_y,
                field,
                rows,
                cols,
                partial[chunk],
            )
    for k in range(8):
        grad[k] = partial[:, k].sum()


@njit(cache=True, inline="always")
def _gather_point(
    points, weights, i, rot, drot, centre, trans, fu, fv, cu, cv, scale, half_x, half_y, field, rows, cols, grad
):
    """Add point ``i``'s share of :func:`gather_gradient` to ``grad`` (8,)."""
    x, y, z, u, v = _project(points, i, rot, centre, trans, fu, fv, cu, cv)
    if z <= 0.0:
        return
    su, sv, hu, hv, c0, c1, r0, r1 = _footprint(u, v, z, fu, fv, scale, half_x, half_y, rows, cols)
    e_su = 0.0
    e_sv = 0.0
    e_hu = 0.0
    e_hv = 0.0
    for r in range(r0, r1 + 1):
        ov, dv_c, dv_h = _overlap(sv, hv, r)
        if ov == 0.0:
            continue
        for c in range(c0, c1 + 1):
            ou, du_c, du_h = _overlap(su, hu, c)
            f = field[r, c]
            e_su += f * du_c * ov
            e_sv += f * ou * dv_c
            e_hu += f * du_h * ov
            e_hv += f * ou * dv_h
    w = weights[i]
    e_u = w * e_su * scale
    e_v = w * e_sv * scale
    e_hu *= w
    e_hv *= w
    gx = e_u * fu / z
    gy = e_v * fv / z
    gz = -(e_u * fu * x + e_v * fv * y) / (z * z) - (e_hu * hu + e_hv * hv) / z
    grad[0] += gx
    grad[1] += gy
    grad[2] += gz
    px, py, pz = points[i, 0], points[i, 1], points[i, 2]
    for k in range(3):
        dx = drot[k, 0, 0] * px + drot[k, 0, 1] * py + drot[k, 0, 2] * pz
        dy = drot[k, 1, 0] * px + drot[k, 1, 1] * py + drot[k, 1, 2] * pz
        dz = drot[k, 2, 0] * px + drot[k, 2, 1] * py + drot[k, 2, 2] * pz
        grad[3 + k] += gx * dx + gy * dy + gz * dz
    grad[6] += e_hu * hu / half_x
    grad[7] += e_hv * hv / half_y


@njit(cache=True, parallel=True)
def raycast(volume, index_rot, index_trans, fu, fv, cu, cv, step, stride, out_sum, out_max):
    """Conic ray-cast of ``volume`` (nz, ny, nx) float32 through the detector pixels.

    Output pixel (r, c) of ``out_sum``/``out_max`` (h, w) is detector pixel
    ``(u, v) = ((c + 0.5)·stride − 0.5, (r + 0.5)·stride − 0.5)``. A C-arm point q (mm) has
    continuous voxel index (x, y, z) = ``index_rot·q + index_trans``. Each ray from the source is
    clipped to the volume's index box and sampled every ``step`` mm with trilinear interpolation;
    ``out_sum`` receives the line integral (value·mm), ``out_max`` the maximum (a conic MIP;
    0 where the ray misses the volume). Rows are shared over numba's threads (every pixel is
    independent: the result does not depend on the thread count).
    """
    nz, ny, nx = volume.shape
    rows, cols = out_sum.shape
    upper = (nx - 1.0, ny - 1.0, nz - 1.0)
    for r in prange(rows):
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
