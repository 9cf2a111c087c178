"""warm_up compiles (or loads) exactly the kernel specialisations the jobs call."""

import numpy as np
import SimpleITK as sitk

from tests.phantoms.vessels import small_vessel_case, true_vessel_model
from worker.kernels import bspline, fuzzy, projection, smoothing
from worker.kernels.warmup import warm_up
from worker.pipelines.dsa_mra.energy import SmoothEnergy, binary_energy, blurred_mask
from worker.pipelines.dsa_mra.fuzzy_connectedness import AffinityParameters, fuzzy_connectedness
from worker.pipelines.dsa_mra.projection import ray_cast
from worker.pipelines.pet_ct.resample import resample_onto

KERNELS = {
    "splat_binary": projection.splat_binary,
    "mismatch_count": projection.mismatch_count,
    "splat_density": projection.splat_density,
    "gather_gradient": projection.gather_gradient,
    "raycast": projection.raycast,
    "soft_residual": smoothing.soft_residual,
    "fuzzy_connectedness_kernel": fuzzy.fuzzy_connectedness_kernel,
    "resample_bspline3": bspline.resample_bspline3,
}


def _signatures() -> dict[str, int]:
    return {name: len(kernel.signatures) for name, kernel in KERNELS.items()}


def test_warm_up_covers_every_kernel_with_the_types_the_jobs_use():
    seconds = warm_up()
    assert set(seconds) == {"projection", "smoothing", "fuzzy", "bspline", "total"}
    warmed = _signatures()
    assert all(count >= 1 for count in warmed.values()), warmed
    case = small_vessel_case(rng=np.random.default_rng(0), noise=False)
    view, model = case.views[0], true_vessel_model(case)
    gold = view.transform_true
    energy = SmoothEnergy(
        points_mm=model.points_mm,
        weights=model.membership.astype(np.float64),
        voxel_size_mm=model.voxel_size_mm,
        reference=gold,
        center=(gold @ np.r_[case.volume_centre_mm, 1.0])[:3],
        relative_poses=[np.eye(4)],
        geometries=[view.geometry],
    )
    for sigma in (24.0, 1.5):
        energy.set_level([blurred_mask(mask=view.vessel_mask_true, sigma_px=sigma)])
        energy(np.zeros(6))
    binary_energy(vessel=model, mask=view.vessel_mask_true, geometry=view.geometry, transform=gold)
    ray_cast(volume=case.mra, geometry=view.geometry, transform=gold, step_mm=1.2, stride=2)
    volume = sitk.GetArrayFromImage(case.mra).astype(np.float64)
    seeds = np.zeros(volume.shape, dtype=bool)
    seeds[tuple(np.array(volume.shape) // 2)] = True
    fuzzy_connectedness(
        volume=volume, seeds=seeds, affinity=AffinityParameters(mean=1.0, sigma_feature=1.0, sigma_homogeneity=1.0)
    )
    resample_onto(moving=case.mra, reference=case.mra, matrix=np.eye(4), interpolator="bspline")
    assert _signatures() == warmed  # no new specialisation: the jobs' first calls find warm kernels
    again = warm_up()
    assert again["total"] < seconds["total"] + 1.0
