"""Registration energies: the binary quadratic distance of eq. (1) and the smooth surrogate that drives HSA.

Eq. (1) of the seed paper is ``Σ_ij (P_ij − P'_ij)²`` between the binary DSA vessel selection P
and the binary conic projection P' of the reconstructed vessel: the number of pixels where the two
masks differ. It is piecewise constant in the pose (no gradient), so the optimiser minimises the
same quadratic distance between smoothed masks:

``E_σ = Σ (G_σ * P − G_σ * P̃')² / Σ (G_σ * P)²``

where ``P̃' = 1 − exp(−κ·D)`` is a soft binary projection: D(pixel) is the weighted area of the
pixel covered by the footprints of the projected vessel points (each voxel's perspective
rectangle, as in the binary projection; weights are the fuzzy memberships), i.e. the number of
voxels stacked along that ray, so P̃' saturates where the vessel is thicker than a voxel along the
ray, like the binary P', and has the same silhouette. κ = 3 (``SATURATION``): one voxel's full
footprint covers a pixel to 95 %. Unlike a one-sided score of the projected points, this keeps
eq. (1)'s penalty for leaving DSA pixels uncovered, so moving the vessel away from the source (a
smaller projection that fits inside the mask) is not rewarded. The gradient in the six pose
parameters is analytic: ∂E/∂D = −2κ·G_σ*(G_σ*P − G_σ*P̃')·(1 − P̃') on the grid, gathered at the
points through the footprint overlaps, their 1/depth size and the perspective Jacobian
(``kernels.gather_gradient``), plus the footprint's own change with rotation. Each level works on
a grid reduced by the largest power of two f with σ/f ≥ 1.5 grid pixels (area-averaged mask), so
coarse levels are cheap; the projection is splatted and saturated on a grid of at most 2 detector
pixels before being averaged down to it. Gaussians are truncated at 3σ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

import worker.kernels  # noqa: F401  (sets NUMBA_CACHE_DIR before the kernels compile)
from worker.imaging.carm import CArmGeometry
from worker.kernels import projection as kernels
from worker.kernels import smoothing
from worker.pipelines.dsa_mra.projection import footprint_half_extent, splat_into
from worker.pipelines.dsa_mra.vessel_model import VesselModel

# How the constants were chosen: benchmarks/README.md, "dsa-mra method settings".
TRUNCATE = 3.0  # Gaussian support in σ
SATURATION = 3.0  # κ of the soft projection 1 − exp(−κ·D)


CROP_MAX_FACTOR = 2  # levels on grids this fine work in a window around the DSA mask only
CROP_MARGIN_PX = 24  # … widened by max(24, 4σ) detector pixels
LOST_WEIGHT = 1.0  # energy of the projection falling outside the grid, per unit fraction of its area


@dataclass(frozen=True)
class BlurredMask:
    """``G_σ * P`` for one view at one level.

    ``image`` (h, w): the DSA mask area-averaged by ``factor`` detector pixels and blurred by
    ``sigma_grid`` = σ/factor grid pixels (σ = ``sigma_px`` detector pixels); ``norm`` = Σ image².
    The projection is splatted and saturated on a finer grid of ``splat_factor`` detector pixels
    (``factor`` is a multiple of it), then area-averaged to ``image``'s grid: saturating a coarse
    average would overstate how much of a coarse pixel a thin vessel covers. The splat grid is
    ``factor`` itself up to 2, else max(2, factor/4). Fine levels (``factor`` ≤ 2) cover only a
    window around the mask whose first pixel is detector pixel ``origin_px`` = (row, col); the
    share of the projection that falls outside costs ``LOST_WEIGHT`` × that share (no gradient).
    ``weights``: the 1D Gaussian of ``sigma_grid`` (:func:`gaussian_weights`).
    """

    image: np.ndarray
    factor: int
    splat_factor: int
    sigma_px: float
    sigma_grid: float
    norm: float
    weights: np.ndarray
    origin_px: tuple[int, int] = (0, 0)

    @property
    def splat_shape(self) -> tuple[int, int]:
        """(rows, cols) of the splat grid."""
        ratio = self.factor // self.splat_factor
        return self.image.shape[0] * ratio, self.image.shape[1] * ratio


def block_mean(*, image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over ``factor``×``factor`` blocks; the image is zero-padded to a multiple of ``factor``."""
    if factor == 1:
        return np.asarray(image, dtype=np.float64)
    rows, cols = image.shape
    padded = np.zeros((-(-rows // factor) * factor, -(-cols // factor) * factor))
    padded[:rows, :cols] = image
    return padded.reshape(padded.shape[0] // factor, factor, padded.shape[1] // factor, factor).mean(axis=(1, 3))


def gaussian_weights(*, sigma: float) -> np.ndarray:
    """The normalised 1D Gaussian of ``sigma`` (grid pixels) truncated at ``TRUNCATE``·σ, as scipy.ndimage builds it."""
    radius = int(TRUNCATE * sigma + 0.5)
    weights = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    return weights / weights.sum()


def blurred_mask(*, mask: np.ndarray, sigma_px: float) -> BlurredMask:
    """The DSA mask area-averaged to the level's grid (the largest power-of-two factor f with
    σ/f ≥ 1.5) and blurred by σ (detector pixels)."""
    binary = np.asarray(mask, dtype=bool)
    if binary.ndim != 2 or not binary.any():
        msg = f"mask must be a non-empty 2D boolean image, got shape {binary.shape} with {int(binary.sum())} pixels set"
        raise ValueError(msg)
    if not sigma_px > 0:
        msg = f"sigma_px must be positive, got {sigma_px}"
        raise ValueError(msg)
    factor = 1
    while sigma_px / (2 * factor) >= 1.5:
        factor *= 2
    origin = (0, 0)
    if factor <= CROP_MAX_FACTOR:
        margin = int(np.ceil(max(CROP_MARGIN_PX, 4.0 * sigma_px)))
        rows, cols = np.nonzero(binary)
        lo = [max(int(rows.min()) - margin, 0) // factor * factor, max(int(cols.min()) - margin, 0) // factor * factor]
        hi = [min(int(rows.max()) + margin + 1, binary.shape[0]), min(int(cols.max()) + margin + 1, binary.shape[1])]
        binary = binary[lo[0] : hi[0], lo[1] : hi[1]]
        origin = (lo[0], lo[1])
    sigma_grid = sigma_px / factor
    weights = gaussian_weights(sigma=sigma_grid)
    image = ndimage.correlate1d(block_mean(image=binary, factor=factor), weights, axis=0, mode="constant")
    image = ndimage.correlate1d(image, weights, axis=1, mode="constant")
    return BlurredMask(
        image=image,
        factor=factor,
        splat_factor=factor if factor <= 2 else max(2, factor // 4),
        sigma_px=float(sigma_px),
        sigma_grid=sigma_grid,
        norm=float(np.sum(image**2)),
        weights=weights,
        origin_px=origin,
    )


def _rotation_and_derivatives(angles_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R = Rz(ψ)·Ry(φ)·Rx(θ) and its (3, 3, 3) derivatives ∂R/∂θ, ∂R/∂φ, ∂R/∂ψ per radian."""
    theta, phi, psi = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    ct, st, cp, sp, cs, ss = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi), np.cos(psi), np.sin(psi)
    rx = np.array([[1, 0, 0], [0, ct, -st], [0, st, ct]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cs, -ss, 0], [ss, cs, 0], [0, 0, 1]])
    drx = np.array([[0, 0, 0], [0, -st, -ct], [0, ct, -st]])
    dry = np.array([[-sp, 0, cp], [0, 0, 0], [-cp, 0, -sp]])
    drz = np.array([[-ss, -cs, 0], [cs, -ss, 0], [0, 0, 0]])
    return rz @ ry @ rx, np.stack((rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx))


class SmoothEnergy:
    """``E_σ`` of a pose, averaged over views, with its gradient in the six pose parameters.

    The pose is ``rigid_matrix(params, center) @ reference`` in view 0's C-arm frame (params:
    tx, ty, tz mm, θ, φ, ψ degrees; rotation about ``center``, C-arm view-0 mm). View k sees
    ``relative_poses[k] @ pose``. ``points_mm`` (n, 3) are MRA LPS vessel points with ``weights``
    (n,) and ``voxel_size_mm`` (3,) their voxel size. Call :meth:`set_level` before evaluating.
    The gradient is per mm and per degree; ``n_evaluations`` counts calls.
    """

    def __init__(
        self,
        *,
        points_mm: np.ndarray,
        weights: np.ndarray,
        voxel_size_mm: np.ndarray,
        reference: np.ndarray,
        center: np.ndarray,
        relative_poses: list[np.ndarray],
        geometries: list[CArmGeometry],
    ) -> None:
        reference = np.asarray(reference, dtype=np.float64)
        self.center = np.asarray(center, dtype=np.float64)
        self._points = np.ascontiguousarray(
            np.asarray(points_mm, dtype=np.float64) @ reference[:3, :3].T + reference[:3, 3] - self.center
        )
        self._weights = np.ascontiguousarray(weights, dtype=np.float64)
        self._relative = [np.asarray(pose, dtype=np.float64) for pose in relative_poses]
        self._voxel_size = np.asarray(voxel_size_mm, dtype=np.float64)
        self._half_voxel = 0.5 * self._voxel_size
        self._reference_rot = reference[:3, :3]
        self._intrinsics = []
        for geometry in geometries:
            k = geometry.intrinsics()
            self._intrinsics.append((float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])))
        self._targets: list[BlurredMask] = []
        self._grad = np.zeros(8)
        self.n_evaluations = 0

    def set_level(self, targets: list[BlurredMask]) -> None:
        """Compare with ``targets`` (one blurred DSA mask per view, in view order) from now on."""
        if len(targets) != len(self._relative):
            msg = f"need one blurred mask per view ({len(self._relative)}), got {len(targets)}"
            raise ValueError(msg)
        self._targets = targets

    def __call__(self, params: np.ndarray) -> tuple[float, np.ndarray]:
        """(energy, gradient (6,)) at ``params`` (tx, ty, tz mm, θ, φ, ψ deg)."""
        self.n_evaluations += 1
        values = np.asarray(params, dtype=np.float64)
        rot, drot = _rotation_and_derivatives(values[3:])
        total, gradient = 0.0, np.zeros(6)
        for relative, (fu, fv, cu, cv), target in zip(self._relative, self._intrinsics, self._targets, strict=True):
            rel_rot = relative[:3, :3]
            view_rot = rel_rot @ rot
            view_drot = np.einsum("ij,kjl->kil", rel_rot, drot)
            # footprint half extents along C-arm x, y of the voxel box: Σ_k |M[a, k]|·h_k, M = rotation from MRA axes
            to_view = view_rot @ self._reference_rot
            half_x, half_y, _ = footprint_half_extent(voxel_size_mm=self._voxel_size, transform=to_view)
            d_half = np.sign(to_view[:2])[None] * np.einsum("kij,jl->kil", view_drot[:, :2], self._reference_rot)
            d_half = d_half @ self._half_voxel  # (3 angles, 2 axes) per radian
            pose = (
                np.ascontiguousarray(view_rot),
                np.ascontiguousarray(rel_rot @ self.center + relative[:3, 3]),
                np.ascontiguousarray(rel_rot @ values[:3]),
            )
            scale = 1.0 / target.splat_factor
            ratio = target.factor // target.splat_factor
            # the grid starts at detector pixel origin_px: shift the principal point accordingly
            cu_grid, cv_grid = cu - target.origin_px[1], cv - target.origin_px[0]
            density = np.zeros(target.splat_shape)
            area, inside = kernels.splat_density(
                self._points, self._weights, *pose, fu, fv, cu_grid, cv_grid, scale, half_x, half_y, density
            )
            # soft projection, block mean, blur, residual and ∂E/∂D on the splat grid in one kernel
            field = np.empty(target.splat_shape)
            squares = smoothing.soft_residual(
                density,
                ratio,
                SATURATION,
                target.image,
                target.weights,
                -2.0 * SATURATION / target.norm,
                field,
                *(np.empty(target.image.shape) for _ in range(3)),
            )
            total += squares / target.norm + LOST_WEIGHT * (1.0 - inside / area if area > 0 else 1.0)
            kernels.gather_gradient(
                self._points,
                self._weights,
                pose[0],
                np.ascontiguousarray(view_drot),
                pose[1],
                pose[2],
                fu,
                fv,
                cu_grid,
                cv_grid,
                scale,
                half_x,
                half_y,
                field,
                self._grad,
            )
            gradient[:3] += rel_rot.T @ self._grad[:3]
            gradient[3:] += (self._grad[3:6] + d_half @ self._grad[6:8]) * (np.pi / 180.0)
        count = len(self._relative)
        return total / count, gradient / count


def binary_energy(*, vessel: VesselModel, mask: np.ndarray, geometry: CArmGeometry, transform: np.ndarray) -> int:
    """Eq. (1): Σ (P − P')² between the binary DSA ``mask`` (H, W) and the binary conic projection of
    ``vessel`` through ``transform`` (MRA LPS → this view's C-arm frame) — the count of differing pixels."""
    binary = np.asarray(mask, dtype=bool)
    if binary.shape != tuple(geometry.shape):
        msg = f"mask shape must match the view geometry {geometry.shape}, got {binary.shape}"
        raise ValueError(msg)
    projection = np.zeros(geometry.shape, dtype=np.uint8)
    splat_into(
        points_mm=vessel.points_mm,
        voxel_size_mm=vessel.voxel_size_mm,
        geometry=geometry,
        transform=transform,
        out=projection,
    )
    return int(kernels.mismatch_count(np.ascontiguousarray(binary, dtype=np.uint8), projection))
