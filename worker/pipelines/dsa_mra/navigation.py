"""Navigation between registered DSA views and the MRA (the seed paper's §4.2–4.3).

- Epipolar geometry of two registered views: the fundamental matrix ``F`` from their projection
  matrices (``x₂ᵀ F x₁ = 0`` for homogeneous pixels ``[u, v, 1]``), and the epipolar line in view 2
  of a pixel of view 1.
- Triangulation of corresponding pixels in two or more views by the linear DLT (least-squares
  null vector of the stacked ``u·P₃ − P₁``, ``v·P₃ − P₂`` rows, each row normalised), giving a point
  in MRA LPS mm (then in MRA voxel indices through :class:`~worker.pipelines.dsa_mra.mip.VoxelGrid`).
- DSA → MRA navigation with one view: the MRA point of maximum intensity along a pixel's ray
  (what a clinician points at in a DSA is the brightest vessel the ray crosses in the MRA).
- 3D reconstruction from ≥ 3 views: *space carving* — the MRA-grid voxels whose centre projects
  into every view's DSA vessel mask. Chosen over triangulating matched centreline points because
  it needs no point correspondences between views (the fragile step of feature-based
  reconstruction) and is exact for the projection model the registration already uses; with few
  views it over-estimates (the visual hull), which the report states with the voxel count.

Pixels are ``[u, v]`` (u the column), 0-based, centres at integers (docs/api.md).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from worker.imaging.carm import CArmGeometry, pixel_rays, project_points
from worker.pipelines.dsa_mra.mip import VoxelGrid


def _as_projection(matrix: np.ndarray) -> np.ndarray:
    projection = np.asarray(matrix, dtype=np.float64)
    if projection.shape != (3, 4) or not np.all(np.isfinite(projection)):
        msg = f"a projection matrix must be a finite 3x4 array, got shape {projection.shape}"
        raise ValueError(msg)
    return projection


def camera_centre(*, projection: np.ndarray) -> np.ndarray:
    """(4,) homogeneous centre (the X-ray source, MRA LPS mm) of a 3×4 projection: its null vector."""
    _, _, vt = np.linalg.svd(_as_projection(projection))
    return vt[-1]


def fundamental_matrix(*, projection_1: np.ndarray, projection_2: np.ndarray) -> np.ndarray:
    """3×3 F with ``x₂ᵀ F x₁ = 0``: ``F = [e₂]ₓ P₂ P₁⁺``, ``e₂ = P₂ C₁`` (Hartley & Zisserman 9.2.2), scaled to unit norm."""
    p1, p2 = _as_projection(projection_1), _as_projection(projection_2)
    epipole = p2 @ camera_centre(projection=p1)
    cross = np.array([[0.0, -epipole[2], epipole[1]], [epipole[2], 0.0, -epipole[0]], [-epipole[1], epipole[0], 0.0]])
    fundamental = cross @ p2 @ np.linalg.pinv(p1)
    return fundamental / np.linalg.norm(fundamental)


def epipolar_line(*, fundamental: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """(3,) line ``(a, b, c)`` in view 2, ``a·u + b·v + c = 0`` with ``a² + b² = 1`` (so ``c`` and the
    residual of a pixel are distances in pixels), of ``pixel`` ``[u, v]`` in view 1."""
    u, v = np.asarray(pixel, dtype=np.float64).reshape(2)
    line = np.asarray(fundamental, dtype=np.float64) @ np.array([u, v, 1.0])
    norm = np.hypot(line[0], line[1])
    if norm == 0.0:
        msg = f"pixel {pixel} is the epipole: its epipolar line is undefined"
        raise ValueError(msg)
    return line / norm


def triangulate(*, projections: list[np.ndarray], pixels: np.ndarray) -> np.ndarray:
    """(3,) MRA LPS mm point whose projections best match ``pixels`` ((k, 2) ``[u, v]``, one per view, k ≥ 2)."""
    pix = np.asarray(pixels, dtype=np.float64)
    if len(projections) < 2 or pix.shape != (len(projections), 2):
        msg = f"need one [u, v] pixel per projection and at least 2 views, got {len(projections)} views and pixels {pix.shape}"
        raise ValueError(msg)
    rows = []
    for projection, (u, v) in zip(projections, pix, strict=True):
        p = _as_projection(projection)
        for row in (u * p[2] - p[0], v * p[2] - p[1]):
            rows.append(row / np.linalg.norm(row))
    _, _, vt = np.linalg.svd(np.asarray(rows))
    point = vt[-1]
    if abs(point[3]) < 1e-12:
        msg = "the rays of these pixels are parallel: no finite intersection"
        raise ValueError(msg)
    return point[:3] / point[3]


def ray_maximum(
    *,
    pixel: np.ndarray,
    geometry: CArmGeometry,
    transform: np.ndarray,
    volume: np.ndarray,
    grid: VoxelGrid,
    step_mm: float,
) -> tuple[np.ndarray, float]:
    """The MRA point (LPS mm, (3,)) of maximum intensity along the ray of ``pixel`` ``[u, v]``, and that intensity.

    The ray (source → detector, C-arm frame) is mapped into MRA LPS with the inverse of
    ``transform`` and sampled every ``step_mm`` mm by trilinear interpolation of ``volume``
    (array order (z, y, x) on ``grid``). Raises ``ValueError`` when the ray misses the volume.
    """
    matrix = np.asarray(transform, dtype=np.float64)
    rotation, translation = matrix[:3, :3], matrix[:3, 3]
    source = -rotation.T @ translation
    direction = rotation.T @ pixel_rays(pixels=np.asarray(pixel, dtype=np.float64).reshape(1, 2), geometry=geometry)[0]
    corners = grid.index_to_lps(
        np.array(np.meshgrid(*[[0, n - 1] for n in grid.shape], indexing="ij")).reshape(3, -1).T
    )
    depths = (corners - source) @ direction
    reach = np.linalg.norm(corners - source, axis=1).max()
    start = max(float(depths.min()) - 1.0, 0.0)
    t = np.arange(start, min(float(depths.max()) + 1.0, reach) + step_mm, step_mm)
    points = source + t[:, None] * direction
    index = grid.lps_to_index(points)
    inside = np.all((index >= 0) & (index <= np.asarray(grid.shape) - 1), axis=1)
    if not inside.any():
        msg = f"the ray of pixel {list(np.asarray(pixel).reshape(2))} does not cross the MRA volume"
        raise ValueError(msg)
    values = ndimage.map_coordinates(volume, index[inside].T, order=1)
    best = int(np.argmax(values))
    return points[inside][best], float(values[best])


def space_carving(
    *, masks: list[np.ndarray], geometries: list[CArmGeometry], transforms: list[np.ndarray], grid: VoxelGrid
) -> np.ndarray:
    """Bool volume on ``grid`` (array order (z, y, x)): voxels whose centre projects inside every
    view's ``masks[k]`` ((H, W) bool) through ``transforms[k]`` (MRA LPS → C-arm k)."""
    if not len(masks) == len(geometries) == len(transforms) or len(masks) < 1:
        msg = f"need as many masks, geometries and transforms (>= 1), got {len(masks)}, {len(geometries)}, {len(transforms)}"
        raise ValueError(msg)
    carved = np.ones(grid.shape, dtype=bool)
    flat = carved.reshape(-1)
    index = np.argwhere(carved)
    for mask, geometry, transform in zip(masks, geometries, transforms, strict=True):
        alive = np.flatnonzero(flat)
        pixels = np.rint(
            project_points(points_mm=grid.index_to_lps(index[alive]), geometry=geometry, transform=transform)
        )
        rows, cols = geometry.shape
        ok = np.isfinite(pixels).all(axis=1)
        ok[ok] = (pixels[ok, 0] >= 0) & (pixels[ok, 0] < cols) & (pixels[ok, 1] >= 0) & (pixels[ok, 1] < rows)
        hit = np.zeros(len(alive), dtype=bool)
        hit[ok] = np.asarray(mask, dtype=bool)[pixels[ok, 1].astype(np.int64), pixels[ok, 0].astype(np.int64)]
        flat[alive[~hit]] = False
    return carved
