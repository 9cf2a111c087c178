"""Conic projection of the vessel model (binary, eq. 1's P') and ray-cast DRR/MIP of a volume.

Both follow the contract geometry: a C-arm point (x, y, z) mm lands on pixel
``u = cu + SID·x/(z·du)``, ``v = cv + SID·y/(z·dv)``.
"""

from __future__ import annotations

import numpy as np
import SimpleITK as sitk

import worker.kernels  # noqa: F401  (sets NUMBA_CACHE_DIR before the kernels compile)
from worker.imaging.carm import CArmGeometry
from worker.kernels import projection as kernels
from worker.pipelines.dsa_mra.vessel_model import VesselModel


def _intrinsics(geometry: CArmGeometry) -> tuple[float, float, float, float]:
    k = geometry.intrinsics()
    return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])


def footprint_half_extent(*, voxel_size_mm: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(3,) half extents (mm) along the C-arm x, y, z axes of one MRA voxel box seen through ``transform``
    (4×4 MRA → C-arm, or just its 3×3 rotation).

    The voxel box has half sizes ``voxel_size_mm / 2`` along the MRA axes (the model's points are
    in LPS, the MRA grid axes are assumed aligned with LPS up to a rotation absorbed by
    ``transform``); the extent along a C-arm axis a is Σ_k |R[a, k]|·h_k.
    """
    half = 0.5 * np.asarray(voxel_size_mm, dtype=np.float64)
    return np.abs(np.asarray(transform, dtype=np.float64)[:3, :3]) @ half


def binary_projection(*, vessel: VesselModel, geometry: CArmGeometry, transform: np.ndarray) -> np.ndarray:
    """(H, W) bool: the binary conic projection P' of the vessel model through K·[R|t].

    Every vessel point (MRA LPS mm) is projected and splats the rectangle covering its voxel's
    perspective image (voxel size × SID / depth, in pixels); see ``kernels.splat_binary``.
    """
    image = np.zeros(geometry.shape, dtype=np.uint8)
    splat_into(
        points_mm=vessel.points_mm,
        voxel_size_mm=vessel.voxel_size_mm,
        geometry=geometry,
        transform=transform,
        out=image,
    )
    return image.astype(bool)


def splat_into(
    *, points_mm: np.ndarray, voxel_size_mm: np.ndarray, geometry: CArmGeometry, transform: np.ndarray, out: np.ndarray
) -> int:
    """Splat (n, 3) LPS points into ``out`` ((H, W) uint8, modified in place); returns how many landed."""
    matrix = np.asarray(transform, dtype=np.float64)
    fu, fv, cu, cv = _intrinsics(geometry)
    return int(
        kernels.splat_binary(
            np.ascontiguousarray(points_mm, dtype=np.float64),
            np.ascontiguousarray(matrix[:3, :3]),
            np.ascontiguousarray(matrix[:3, 3]),
            footprint_half_extent(voxel_size_mm=voxel_size_mm, transform=matrix),
            fu,
            fv,
            cu,
            cv,
            out,
        )
    )


def ray_cast(
    *,
    volume: sitk.Image,
    geometry: CArmGeometry,
    transform: np.ndarray,
    step_mm: float,
    stride: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Conic ray-cast of a 3D image: ``(line_integral, mip)``, each (ceil(H/stride), ceil(W/stride)) float64.

    ``transform`` maps the volume's LPS space to the C-arm frame. Rays from the source go through
    detector pixel centres (every ``stride``-th pixel block's centre, so ``stride=2`` is a half
    resolution DRR of the same field of view) and are sampled every ``step_mm`` mm with trilinear
    interpolation. ``line_integral`` is Σ value·step (value·mm), ``mip`` the maximum along the ray.
    """
    if volume.GetDimension() != 3 or min(volume.GetSize()) < 2:
        msg = f"volume must be 3D with at least 2 voxels per axis, got size {volume.GetSize()}"
        raise ValueError(msg)
    if not step_mm > 0:
        msg = f"step_mm must be positive, got {step_mm}"
        raise ValueError(msg)
    if int(stride) < 1:
        msg = f"stride must be a positive integer, got {stride}"
        raise ValueError(msg)
    matrix = np.asarray(transform, dtype=np.float64)
    direction = np.array(volume.GetDirection()).reshape(3, 3)
    inv_spacing = np.diag(1.0 / np.array(volume.GetSpacing()))
    # LPS p = Rᵀ (q − t); index = S⁻¹ Dᵀ (p − origin)  ⇒  index = A q + b
    index_rot = inv_spacing @ direction.T @ matrix[:3, :3].T
    index_trans = -index_rot @ matrix[:3, 3] - inv_spacing @ direction.T @ np.array(volume.GetOrigin())
    rows, cols = geometry.shape
    shape = (-(-rows // int(stride)), -(-cols // int(stride)))
    line_integral = np.zeros(shape)
    mip = np.zeros(shape)
    fu, fv, cu, cv = _intrinsics(geometry)
    kernels.raycast(
        np.ascontiguousarray(sitk.GetArrayViewFromImage(volume), dtype=np.float32),
        np.ascontiguousarray(index_rot),
        np.ascontiguousarray(index_trans),
        fu,
        fv,
        cu,
        cv,
        float(step_mm),
        float(stride),
        line_integral,
        mip,
    )
    return line_integral, mip
