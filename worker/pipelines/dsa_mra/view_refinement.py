"""Per-view pose refinement after the joint stage of a several-view registration.

The joint stage optimises one rigid MRA pose and keeps the views' mutual geometry from their
initial transforms (``multiview.relative_poses``). When those disagree with the acquisition — the
positioner readouts of two runs and a table move between them do not match — no single pose fits
every view, and the joint pose is a compromise with a residual in each view. The paper registers
each view in the common frame, so each view's pose is then refined on its own DSA selection:
view k's transform becomes ``rigid_matrix(δ_k, c_k) @ T_k`` with ``T_k`` its transform from the
joint pose and δ_k (tx, ty, tz mm, θ, φ, ψ deg) about ``c_k``, the weighted vessel centroid in
view k's C-arm frame. One view hardly sees its own depth (a depth change only magnifies the
projection), so δ_k is regularised towards the joint pose: the energy is

``E_σ,k(δ_k) + PRIOR_WEIGHT · Σ_i (δ_k,i / prior_i)²``

with ``prior`` (``AnnealingSettings.view_prior``) the expected size of a per-view correction per
parameter. In-plane shifts and rotations are seen by view k itself; its depth (tz) only through
the magnification, so where view k's energy is flat in depth the prior holds the depth the other
views gave it in the joint stage, while a clear magnification mismatch (a wrong depth in the
initial transform of view k, which the joint stage inherits) still moves it. (How the
default was chosen: benchmarks/README.md, "dsa-mra method settings".) HSA over ``AnnealingSettings.view_sigmas_px`` and the
BFGS polish minimise it (the polish keeps its start when it cannot lower the energy, so a
correction is never worse than none on the regularised energy). The change of the views' mutual
geometry it implies is reported (:func:`inter_view_corrections`), and so is each view's own depth
interval: how far its pose may slide along its own ray before its own energy rises by
``settings.depth_rise``. When the starts' mutual geometry is wrong in depth, nothing in the images
says so: a view's depth error along its own ray leaves its projection unchanged but for the
magnification, and the other views see that view's depth only through the mutual geometry that is
wrong. The joint depth interval (``registration.depth_interval``, which assumes that geometry) is
then far narrower than the true error; the view's own interval is what its image alone fixes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from worker.imaging.carm import invert_rigid, rigid_matrix
from worker.pipelines.dsa_mra.annealing import AnnealingSettings, anneal_level
from worker.pipelines.dsa_mra.energy import BlurredMask, SmoothEnergy

# the weight of one prior unit² against the smooth energy (which lies in [0, 2]; about 0.01–0.05
# at a registered pose): a correction of one prior unit costs about as much as a good fit's energy
PRIOR_WEIGHT = 0.01


@dataclass(frozen=True)
class ViewCorrection:
    """The refinement of one view: ``params`` δ (tx, ty, tz mm, θ, φ, ψ deg) about ``center_mm``
    (view-k C-arm mm), and the smooth energy of that view at ``settings.refine_sigma_px`` before
    and after (without the prior term)."""

    params: np.ndarray
    center_mm: np.ndarray
    energy_before: float
    energy_after: float
    depth_interval_mm: tuple[float, float] = (0.0, 0.0)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "params": self.params.tolist(),
            "center_mm": self.center_mm.tolist(),
            "smooth_energy_before": self.energy_before,
            "smooth_energy_after": self.energy_after,
            "depth_interval_mm": list(self.depth_interval_mm),
        }


class _Regularised:
    """``energy(δ) + PRIOR_WEIGHT·Σ(δ/prior)²`` with its gradient."""

    def __init__(self, energy: SmoothEnergy, prior: np.ndarray) -> None:
        self.energy = energy
        self.prior = prior

    def __call__(self, params: np.ndarray) -> tuple[float, np.ndarray]:
        value, gradient = self.energy(params)
        scaled = np.asarray(params, dtype=np.float64) / self.prior
        return value + PRIOR_WEIGHT * float(scaled @ scaled), gradient + 2.0 * PRIOR_WEIGHT * scaled / self.prior


def refine_view(
    *,
    points_mm: np.ndarray,
    weights: np.ndarray,
    voxel_size_mm: np.ndarray,
    transform: np.ndarray,
    geometry,
    level: Callable[[float], BlurredMask],
    sensitivity: Callable[[np.ndarray, np.ndarray], np.ndarray],
    settings: AnnealingSettings,
    rng: np.random.Generator,
    polish: Callable[..., tuple[np.ndarray, float]],
    interval: Callable[[SmoothEnergy, np.ndarray, np.ndarray], tuple[float, float]],
) -> tuple[np.ndarray, ViewCorrection]:
    """Refine one view's ``transform`` (MRA LPS → this view's C-arm) on its own DSA selection.

    ``points_mm`` (n, 3) MRA LPS vessel points with ``weights``; ``level(σ)`` the view's blurred
    mask at σ detector pixels; ``sensitivity(points_carm, centre)`` the (6,) pixel sensitivity of
    the parameters in this view (``registration.pixel_sensitivity``); ``polish`` the BFGS polish
    (``registration.polish``); ``interval(energy, params, scales)`` the depth interval along the
    ray of ``energy``'s frame (``registration.depth_interval`` with the settings' rise; ``scales``
    the six parameters' units: the polish blur over their pixel sensitivity). Returns the refined
    transform and the correction found.
    """
    matrix = np.asarray(transform, dtype=np.float64)
    carm = points_mm @ matrix[:3, :3].T + matrix[:3, 3]
    center = np.average(carm, axis=0, weights=weights)
    energy = SmoothEnergy(
        points_mm=points_mm,
        weights=weights,
        voxel_size_mm=voxel_size_mm,
        reference=matrix,
        center=center,
        relative_poses=[np.eye(4)],
        geometries=[geometry],
    )
    regularised = _Regularised(energy, np.asarray(settings.view_prior, dtype=np.float64))
    units = sensitivity(carm, center)
    energy.set_level([level(settings.refine_sigma_px)])
    before = energy(np.zeros(6))[0]
    params = np.zeros(6)
    scales = settings.refine_sigma_px / units
    if before <= settings.restart_energy:
        # The joint pose already fits this view as well as a registered pose does: the views' mutual
        # geometry is right, and a refinement could only trade the views' consistency (their epipolar
        # geometry, the depth the other views fix) for noise in this view's own fit.
        return matrix, ViewCorrection(
            params=params,
            center_mm=center,
            energy_before=float(before),
            energy_after=float(before),
            depth_interval_mm=interval(energy, params, scales),
        )
    for sigma in settings.view_sigmas_px:
        energy.set_level([level(sigma)])
        result = anneal_level(energy=regularised, x0=params, scales=sigma / units, settings=settings, rng=rng)
        params = result.x
    energy.set_level([level(settings.refine_sigma_px)])
    if regularised(params)[0] > regularised(np.zeros(6))[0]:
        params = np.zeros(6)  # never accept a correction worse than none
    if settings.refine_iterations > 0:
        params, _ = polish(regularised, params, scales, settings.refine_iterations)
    after = energy(params)[0]
    refined = rigid_matrix(params=params, center=center) @ matrix
    return refined, ViewCorrection(
        params=params,
        center_mm=center,
        energy_before=float(before),
        energy_after=float(after),
        depth_interval_mm=interval(energy, params, scales),
    )


def inter_view_corrections(*, before: list[np.ndarray], after: list[np.ndarray]) -> list[dict]:
    """How the views' mutual geometry changed: for each view k ≥ 1, ``C_k = R'_k · R_k⁻¹`` with
    ``R_k = T_k · T_0⁻¹`` the view-0 → view-k C-arm pose before and ``R'_k`` after the per-view
    refinement (``before``/``after``: per-view MRA → C-arm transforms). Returns per view k ≥ 1
    the translation (mm, view-k C-arm frame) and rotation angle (degrees) of ``C_k``."""
    inverse0, inverse0_after = invert_rigid(before[0]), invert_rigid(after[0])
    corrections = []
    for index in range(1, len(before)):
        change = after[index] @ inverse0_after @ invert_rigid(before[index] @ inverse0)
        cosine = np.clip((np.trace(change[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        corrections.append(
            {
                "view": index,
                "translation_mm": change[:3, 3].tolist(),
                "translation_norm_mm": float(np.linalg.norm(change[:3, 3])),
                "rotation_deg": float(np.degrees(np.arccos(cosine))),
            }
        )
    return corrections
