"""A PET/CT pair built from real anatomy: the MNI152 2009a brain that nilearn's wheel ships (the ``bench`` extra).

Source: ``nilearn/datasets/data/mni_icbm152_{t1,gm,wm}_tal_nlin_sym_09a_converted.nii.gz`` (1 mm,
skull-stripped T1 and grey/white-matter probability maps, stored RAS-flipped). Nothing is
downloaded; without nilearn installed :func:`template_dir` raises ImportError.

CT (on the template grid padded by ``PAD_MM``, kept RAS-flipped as the template is stored): brain
8 + 32·p_GM + 22·p_WM HU (CSF where neither), and around the brain surface a synthetic head from the
outside distance d: CSF 0–2 mm, bone (700–1000 HU) 2–8 mm, scalp (40 HU) 8–12 mm; a flat 200 HU
table 2 mm thick, 1–3 mm below the head (posterior, +y); a 0.5 mm Gaussian system blur; Gaussian
noise 20–40 HU; int16, clipped at −1024.

PET (FDG-like, human scale; LPS-identity, 2 mm voxels, 128 × 128 × 96): activity GM 2.5–4,
WM 1 (the background compartment of the count statistics), CSF 0.1, bone 0.2, scalp 0.5,
sampled through the true transform on a 1 mm grid (linear interpolation of the maps), PSF FWHM
4–5 mm plus the voxel box, then :func:`~tests.phantoms.pet_ct_realistic.scanner_pet` (Poisson
with 15–40 counts in WM, ~2 % floor, in-plane reconstruction filter 2–4 mm).

Misalignment as the realistic set: ≤ 5° and ≤ 4 mm per axis about the brain centre, bed offset
60–160 mm along z (``fov_offset_mm``). Object points: 8 random points with p_GM + p_WM > 0.5.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

from tests.phantoms.pet_ct import misalignment_matrix
from tests.phantoms.pet_ct_realistic import (
    CT_STORAGE_MIN_HU,
    RANGES,
    RealisticCase,
    fine_axes,
    psf_and_voxel_box,
    scanner_pet,
    store,
)

TEMPLATE = "mni_icbm152_{}_tal_nlin_sym_09a_converted.nii.gz"
PAD_MM = 24
PET_SIZE, PET_SPACING = (128, 128, 96), (2.0, 2.0, 2.0)
LAYERS_MM = {"csf": 2.0, "bone": 8.0, "scalp": 12.0}  # outer edge of each layer, distance outside the brain


def template_dir() -> Path:
    """The folder of nilearn's packaged MNI152 templates (ImportError when nilearn is not installed)."""
    spec = importlib.util.find_spec("nilearn")  # located, not imported: nilearn's import is slow
    if spec is None or not spec.submodule_search_locations:
        msg = "the real-anatomy pair needs nilearn's packaged MNI152 template: pip install '.[bench]'"
        raise ImportError(msg)
    folder = Path(next(iter(spec.submodule_search_locations))) / "datasets" / "data"
    if not (folder / TEMPLATE.format("t1")).is_file():
        msg = f"nilearn is installed but ships no {TEMPLATE.format('t1')} in {folder}"
        raise ImportError(msg)
    return folder


def _tissues(pad_mm: int) -> tuple[sitk.Image, dict[str, np.ndarray]]:
    """The padded template grid (float32 image, RAS-flipped as stored) and tissue fractions on it (z, y, x)."""
    folder = template_dir()
    images = {k: sitk.ReadImage(str(folder / TEMPLATE.format(k)), sitk.sitkFloat32) for k in ("t1", "gm", "wm")}
    pad = [pad_mm] * 3
    images = {k: sitk.ConstantPad(v, pad, pad, 0.0) for k, v in images.items()}
    brain = sitk.BinaryFillhole(images["t1"] > 5.0)
    outside = sitk.SignedMaurerDistanceMap(brain, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)
    d = sitk.GetArrayFromImage(outside)
    gm = sitk.GetArrayFromImage(images["gm"]) / np.float32(255.0)
    wm = sitk.GetArrayFromImage(images["wm"]) / np.float32(255.0)
    inside = sitk.GetArrayFromImage(brain) > 0
    gm, wm = np.where(inside, gm, 0.0), np.where(inside, wm, 0.0)
    f = {"gm": gm, "wm": wm, "csf": np.where(inside, np.clip(1.0 - gm - wm, 0.0, 1.0), 0.0)}
    f["csf"] = f["csf"] + ((d > 0) & (d <= LAYERS_MM["csf"]))
    f["bone"] = ((d > LAYERS_MM["csf"]) & (d <= LAYERS_MM["bone"])).astype(np.float32)
    f["scalp"] = ((d > LAYERS_MM["bone"]) & (d <= LAYERS_MM["scalp"])).astype(np.float32)
    return images["t1"], f


def weighted_moments(image: sitk.Image) -> tuple[np.ndarray, np.ndarray]:
    """Intensity-weighted centroid (LPS mm) and covariance (mm², 3×3) of a 3D image's voxel centres.

    From the index moments (one 2D marginal per pair of axes, so no per-voxel coordinate array),
    mapped through the image's direction and spacing.
    """
    a = sitk.GetArrayViewFromImage(image).astype(np.float64)  # (z, y, x)
    total = a.sum()
    idx = [np.arange(n, dtype=np.float64) for n in image.GetSize()]  # x, y, z
    marg = {(0, 1): a.sum(axis=0).T, (0, 2): a.sum(axis=1).T, (1, 2): a.sum(axis=2).T}  # [i_first, i_second]
    single = [marg[(0, 1)].sum(axis=1), marg[(0, 1)].sum(axis=0), marg[(0, 2)].sum(axis=0)]
    mean = np.array([single[i] @ idx[i] for i in range(3)]) / total
    second = np.diag([single[i] @ idx[i] ** 2 for i in range(3)]) / total
    for (i, j), m in marg.items():
        second[i, j] = second[j, i] = idx[i] @ m @ idx[j] / total
    ds = np.asarray(image.GetDirection()).reshape(3, 3) * np.asarray(image.GetSpacing())
    cov = ds @ (second - np.outer(mean, mean)) @ ds.T
    return ds @ mean + np.asarray(image.GetOrigin()), cov


def anatomy_case(*, rng: np.random.Generator | None = None, n_points: int = 8) -> RealisticCase:
    """The real-anatomy case (CT LPS mm → PET LPS mm truth as in :mod:`tests.phantoms.pet_ct_realistic`)."""
    rng = rng or np.random.default_rng(0)
    d: dict[str, Any] = {"source": TEMPLATE.format("t1") + " (nilearn)"}
    d["rotation_deg"] = [float(v) for v in rng.uniform(*RANGES["rotation_deg"], 3)]
    d["translation_mm"] = [float(v) for v in rng.uniform(*RANGES["translation_mm"], 3)]
    for name in ("bed_offset_mm", "background_counts", "randoms_fraction", "background_kbq_ml", "ct_noise_hu"):
        d[name] = float(rng.uniform(*RANGES[name]))
    d.update(
        psf_fwhm_mm=float(rng.uniform(4.0, 5.0)),
        recon_fwhm_mm=float(rng.uniform(2.0, 4.0)),
        bone_hu=float(rng.uniform(700.0, 1000.0)),
        table_gap_mm=float(rng.uniform(1.0, 3.0)),
    )
    d["activity"] = {"gm": float(rng.uniform(2.5, 4.0)), "wm": 1.0, "csf": 0.1, "bone": 0.2, "scalp": 0.5}

    grid, f = _tissues(PAD_MM)
    hu = 8.0 * f["csf"] + 40.0 * f["gm"] + 30.0 * f["wm"] + d["bone_hu"] * f["bone"] + 40.0 * f["scalp"]
    tissue = f["gm"] + f["wm"] + f["csf"] + f["bone"] + f["scalp"]
    ct_img = sitk.GetImageFromArray((hu + -1000.0 * np.clip(1.0 - tissue, 0.0, 1.0)).astype(np.float32))
    ct_img.CopyInformation(grid)
    direction = np.asarray(grid.GetDirection()).reshape(3, 3)
    idx = np.stack(np.nonzero(tissue > 0.5)[::-1], axis=1).astype(float)  # (x, y, z) voxel indices
    phys = idx * np.asarray(grid.GetSpacing()) @ direction.T + np.asarray(grid.GetOrigin())
    rows_y = np.asarray([ct_img.TransformIndexToPhysicalPoint((0, j, 0))[1] for j in range(grid.GetSize()[1])])
    top = phys[:, 1].max() + d["table_gap_mm"]
    table = (rows_y >= top) & (rows_y <= top + 2.0)  # posterior of the head, whole rows (x, z)
    ct_arr = sitk.GetArrayFromImage(ct_img)
    ct_arr[:, table, :] = 200.0
    ct_arr = sitk.GetArrayFromImage(sitk.SmoothingRecursiveGaussian(sitk.GetImageFromArray(ct_arr), 0.5))
    ct_arr += rng.standard_normal(ct_arr.shape).astype(np.float32) * np.float32(d["ct_noise_hu"])
    ct = sitk.GetImageFromArray(np.round(np.maximum(ct_arr, CT_STORAGE_MIN_HU)).astype(np.int16))
    ct.CopyInformation(grid)

    brain_idx = np.stack(np.nonzero(f["gm"] + f["wm"] > 0.5)[::-1], axis=1).astype(float)
    brain_pts = brain_idx * np.asarray(grid.GetSpacing()) @ direction.T + np.asarray(grid.GetOrigin())
    centre = brain_pts.mean(axis=0)
    offset = np.array([0.0, 0.0, d["bed_offset_mm"]])
    m_true = misalignment_matrix(centre, np.asarray(d["rotation_deg"]), np.asarray(d["translation_mm"]), offset)

    spacing = np.asarray(PET_SPACING)
    pet_origin = centre + offset - spacing * (np.asarray(PET_SIZE) - 1) / 2.0
    sub = [2, 2, 2]
    axes = fine_axes(size=PET_SIZE, spacing=spacing, origin=pet_origin, sub=sub)
    activity = sum(d["activity"][k] * f[k] for k in ("gm", "wm", "csf", "bone", "scalp"))
    act_img = sitk.GetImageFromArray(activity.astype(np.float32))
    act_img.CopyInformation(grid)
    centroid, covariance = weighted_moments(act_img)  # CT LPS mm, for the tests
    d["activity_centroid_mm"], d["activity_covariance_mm2"] = centroid.tolist(), covariance.tolist()
    to_ct = sitk.AffineTransform(3)
    inv = np.linalg.inv(m_true)
    to_ct.SetMatrix(tuple(inv[:3, :3].ravel()))
    to_ct.SetTranslation(tuple(inv[:3, 3]))
    fine_img = sitk.Resample(
        act_img,
        [a.size for a in axes],
        to_ct,
        sitk.sitkLinear,
        [float(a[0]) for a in axes],
        tuple(float(v) for v in spacing / np.asarray(sub)),
        (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        0.0,
        sitk.sitkFloat32,
    )
    act = psf_and_voxel_box(sitk.GetArrayFromImage(fine_img), spacing=spacing, sub=sub, psf_fwhm_mm=d["psf_fwhm_mm"])
    pet = store(scanner_pet(act, drawn=d, spacing=spacing, rng=rng), spacing=spacing, origin=pet_origin, flipped=False)

    pf = brain_pts[rng.choice(len(brain_pts), n_points, replace=False)] + rng.uniform(-0.5, 0.5, (n_points, 3))
    d["ct_flipped"], d["pet_flipped"] = True, False
    return RealisticCase.from_truth(ct=ct, pet=pet, matrix_true=m_true, points_fixed_mm=pf, centre_mm=centre, drawn=d)
