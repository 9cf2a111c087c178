"""Phantom 2 (:mod:`tests.phantoms.pet_ct`) with scanner-like statistics: the realistic PET/CT benchmark set.

Same anatomy and the same truth convention as the clean set (``matrix_true`` maps a CT point p,
LPS mm, to the PET point ``R (p − c0) + c0 + t + fov_offset``), rendered as scanners deliver it.
Every parameter below is drawn per case from the seed (``case.drawn`` records them):

PET
  activity on a fine grid (≤ ``fine_mm`` per axis) at concentrations C2 = 1 (background) and A2,
  B2 each 2–6× background, none in the PE walls; blurred by an isotropic Gaussian PSF of FWHM
  1.1–1.3 mm, then averaged over the PET voxel box onto a 0.4 × 0.4 × 1.35 mm grid; expected
  counts ``λ = b · activity + f · b`` with b = 15–40 counts per voxel in C2 and a uniform
  randoms/scatter floor f = 1.5–2.5 % of b; Poisson counts (:func:`poisson_counts`); an in-plane
  Gaussian of FWHM 0.6–1.0 mm (a reconstruction filter); stored as float32 kBq/ml (the C2
  concentration 5–50 kBq/ml).
CT
  materials at air −1000, PE −90, water 0 HU, rendered with ``ct_supersample`` sub-voxels per axis
  (partial volume at every edge); a flat carbon-fibre table (100–300 HU, 1.5–2.5 mm thick) under
  the phantom (posterior, +y), 0–1 mm below the body, across the whole FOV; Gaussian noise of
  20–40 HU; stored as int16 HU clipped at −1024.
Geometry
  rotation ≤ 5° per axis about the phantom centre, translation ≤ 4 mm per axis, and a bed offset of
  60–160 mm along +z between the CT and the PET field of view, which the job is given as
  ``fov_offset_mm``; each image stored either LPS-identity or RAS-flipped (direction
  diag(−1, −1, 1): columns run towards the patient's right, rows towards anterior), each voxel at
  the same physical (LPS mm) position either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import SimpleITK as sitk
from scipy.ndimage import gaussian_filter

from tests.phantoms.pet_ct import (
    BODY_HALF_HEIGHT_MM,
    BODY_RADIUS_MM,
    HU_AIR,
    PORT_HEIGHT_MM,
    SIZES,
    PetCtCase,
    activity_values,
    chamber_points,
    hu_values,
    labels,
    misalignment_matrix,
)

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
CT_STORAGE_MIN_HU = -1024.0
FLIPPED_DIRECTION = (-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0)  # RAS storage, LPS physical space

#: Grids per size: the CT as in the clean set, the PET on 0.4 × 0.4 × 1.35 mm (coarser for tests).
REALISTIC_SIZES: dict[str, dict[str, Any]] = {
    "full": {**SIZES["full"], "pet_size": (128, 128, 35), "pet_spacing": (0.4, 0.4, 1.35), "fine_mm": 0.2},
    "half": {**SIZES["half"], "pet_size": (128, 128, 35), "pet_spacing": (0.4, 0.4, 1.35), "fine_mm": 0.2},
    "small": {**SIZES["small"], "pet_size": (64, 64, 35), "pet_spacing": (0.8, 0.8, 1.35), "fine_mm": 0.4},
}

#: The ranges every case draws from (uniform), see the module docstring.
RANGES: dict[str, tuple[float, float]] = {
    "rotation_deg": (-5.0, 5.0),
    "translation_mm": (-4.0, 4.0),
    "bed_offset_mm": (60.0, 160.0),
    "psf_fwhm_mm": (1.1, 1.3),
    "background_counts": (15.0, 40.0),
    "randoms_fraction": (0.015, 0.025),
    "hot_ratio": (2.0, 6.0),
    "recon_fwhm_mm": (0.6, 1.0),
    "background_kbq_ml": (5.0, 50.0),
    "ct_noise_hu": (20.0, 40.0),
    "table_hu": (100.0, 300.0),
    "table_thickness_mm": (1.5, 2.5),
    "table_gap_mm": (0.0, 1.0),
}


@dataclass(frozen=True)
class RealisticCase(PetCtCase):
    """One realistic case (fields as :class:`~tests.phantoms.pet_ct.PetCtCase`, ``scale`` None).

    ``points_fixed_mm`` (N, 3) are object points inside chamber C2 (CT LPS mm), ``points_moving_mm``
    the same material points in PET LPS mm; ``fov_offset_mm`` the bed offset a job is given;
    ``drawn`` the per-case parameters (:func:`draw_parameters`, with any overrides).
    """

    drawn: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_truth(
        cls,
        *,
        ct: sitk.Image,
        pet: sitk.Image,
        matrix_true: np.ndarray,
        points_fixed_mm: np.ndarray,
        centre_mm: np.ndarray,
        drawn: dict[str, Any],
    ) -> RealisticCase:
        """The case of these images and truth: the PET points by ``matrix_true``, the offset ``drawn["bed_offset_mm"]``."""
        return cls(
            ct=ct,
            pet=pet,
            matrix_true=matrix_true,
            points_fixed_mm=points_fixed_mm,
            points_moving_mm=points_fixed_mm @ matrix_true[:3, :3].T + matrix_true[:3, 3],
            fov_offset_mm=(0.0, 0.0, float(drawn["bed_offset_mm"])),
            scale=None,
            centre_mm=centre_mm,
            drawn=drawn,
        )


def poisson_counts(expected: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Poisson-distributed counts (float32) with per-voxel means ``expected`` (≥ 0)."""
    lam = np.asarray(expected, dtype=np.float64)
    if np.any(lam < 0) or not np.all(np.isfinite(lam)):
        msg = "expected counts must be finite and non-negative"
        raise ValueError(msg)
    return rng.poisson(lam).astype(np.float32)


def expected_counts(activity: np.ndarray, *, background_counts: float, randoms_fraction: float) -> np.ndarray:
    """Expected counts per voxel: ``b · activity + f · b`` (activity relative to C2 = 1, f the floor fraction)."""
    return (background_counts * (np.asarray(activity, dtype=np.float64) + randoms_fraction)).astype(np.float32)


def store(array_zyx: np.ndarray, *, spacing: np.ndarray, origin: np.ndarray, flipped: bool) -> sitk.Image:
    """An image of an array rendered LPS-identity (index (0,0,0) at ``origin``, LPS mm), stored as asked.

    ``flipped`` reverses the column and row order and sets the RAS-flipped direction, so every voxel keeps
    its physical position.
    """
    arr = array_zyx
    origin = np.asarray(origin, dtype=float).copy()
    if flipped:
        arr = np.ascontiguousarray(arr[:, ::-1, ::-1])
        size_xy = np.asarray(array_zyx.shape[::-1][:2], dtype=float)
        origin[:2] += (size_xy - 1) * np.asarray(spacing[:2], dtype=float)
    image = sitk.GetImageFromArray(arr)
    image.SetSpacing(tuple(float(v) for v in spacing))
    image.SetOrigin(tuple(float(v) for v in origin))
    if flipped:
        image.SetDirection(FLIPPED_DIRECTION)
    return image


def _axes(origin: np.ndarray, spacing: np.ndarray, size: tuple[int, int, int]) -> list[np.ndarray]:
    return [origin[i] + spacing[i] * np.arange(size[i]) for i in range(3)]


def render_ct(
    *,
    size: tuple[int, int, int],
    spacing: np.ndarray,
    origin: np.ndarray,
    centre: np.ndarray,
    supersample: int,
    table: dict[str, float],
    noise_hu: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """CT in HU as a (z, y, x) int16 array on the LPS-identity grid (``origin`` LPS mm of voxel (0,0,0)).

    The phantom (centred at ``centre``) is evaluated at ``supersample``³ sub-voxel points per voxel
    within its bounding box; the table (``table``: ``hu``, ``top_mm`` its upper face y in LPS mm,
    ``thickness_mm``) by its exact row coverage. Then noise, and the storage clip.
    """
    ax = _axes(origin, spacing, size)
    vol = np.full(size[::-1], HU_AIR, dtype=np.float32)
    reach = BODY_RADIUS_MM + 1.0
    zlo, zhi = -BODY_HALF_HEIGHT_MM - 1.0, BODY_HALF_HEIGHT_MM + PORT_HEIGHT_MM + 1.0
    ix = np.flatnonzero(np.abs(ax[0] - centre[0]) <= reach)
    iy = np.flatnonzero(np.abs(ax[1] - centre[1]) <= reach)
    iz = np.flatnonzero((ax[2] - centre[2] >= zlo) & (ax[2] - centre[2] <= zhi))
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    fx = (ax[0][ix][:, None] + sub[None, :] * spacing[0]).ravel() - centre[0]
    fy = (ax[1][iy][:, None] + sub[None, :] * spacing[1]).ravel() - centre[1]
    box = (slice(iy[0], iy[-1] + 1), slice(ix[0], ix[-1] + 1))
    for k in iz:
        acc = np.zeros((fy.size, fx.size), dtype=np.float32)
        for oz in sub:
            z = np.float64(ax[2][k] + oz * spacing[2] - centre[2])
            acc += hu_values(labels(fx[None, :], fy[:, None], z))
        acc /= supersample
        vol[k][box] = acc.reshape(iy.size, supersample, ix.size, supersample).mean(axis=(1, 3))
    lo = ax[1] - spacing[1] / 2  # table: exact fraction of each row (y) inside [top, top + thickness]
    hi = ax[1] + spacing[1] / 2
    top, bottom = table["top_mm"], table["top_mm"] + table["thickness_mm"]
    cover = np.clip(np.minimum(hi, bottom) - np.maximum(lo, top), 0.0, None) / spacing[1]
    vol += (cover * (table["hu"] - HU_AIR)).astype(np.float32)[None, :, None]
    vol += rng.standard_normal(vol.shape, dtype=np.float32) * np.float32(noise_hu)
    np.maximum(vol, np.float32(CT_STORAGE_MIN_HU), out=vol)
    return np.round(vol).astype(np.int16)


def render_activity(
    *,
    size: tuple[int, int, int],
    spacing: np.ndarray,
    origin: np.ndarray,
    to_ct: np.ndarray,
    centre: np.ndarray,
    activity: dict[str, float],
    psf_fwhm_mm: float,
    fine_mm: float,
) -> np.ndarray:
    """Mean activity per PET voxel (z, y, x float32, relative to C2 = 1) on the LPS-identity PET grid.

    Activity is evaluated on a grid of sub-voxels of at most ``fine_mm`` per axis (``to_ct``: the
    inverse of the true matrix, PET LPS → CT LPS mm), blurred by the isotropic Gaussian PSF and
    averaged over each PET voxel.
    """
    sub = sub_voxels(spacing, fine_mm)
    fx, fy, fz = fine_axes(size=size, spacing=spacing, origin=origin, sub=sub)
    a, b = to_ct[:3, :3], to_ct[:3, 3] - centre
    act = np.zeros((fz.size, fy.size, fx.size), dtype=np.float32)
    for k, z in enumerate(fz):
        p = [a[i, 0] * fx[None, :] + a[i, 1] * fy[:, None] + (a[i, 2] * z + b[i]) for i in range(3)]
        act[k] = activity_values(labels(*p), activity)
    return psf_and_voxel_box(act, spacing=spacing, sub=sub, psf_fwhm_mm=psf_fwhm_mm)


def sub_voxels(spacing: np.ndarray, fine_mm: float) -> list[int]:
    """Sub-voxels per PET voxel along x, y, z so that each is at most ``fine_mm`` wide."""
    return [max(1, int(np.ceil(spacing[i] / fine_mm - 1e-9))) for i in range(3)]


def fine_axes(
    *, size: tuple[int, int, int], spacing: np.ndarray, origin: np.ndarray, sub: list[int]
) -> list[np.ndarray]:
    """LPS mm coordinates (x, y, z) of the sub-voxel centres of an LPS-identity grid, ``sub`` per voxel and axis."""
    return [
        (
            (origin[i] + spacing[i] * np.arange(size[i]))[:, None]
            + (((np.arange(sub[i]) + 0.5) / sub[i] - 0.5) * spacing[i])[None, :]
        ).ravel()
        for i in range(3)
    ]


def psf_and_voxel_box(fine: np.ndarray, *, spacing: np.ndarray, sub: list[int], psf_fwhm_mm: float) -> np.ndarray:
    """A (z, y, x) sub-voxel activity array blurred by the isotropic Gaussian PSF, then averaged per PET voxel."""
    sigma = psf_fwhm_mm / FWHM_PER_SIGMA / (np.asarray(spacing) / np.asarray(sub))
    blurred = gaussian_filter(fine, sigma=tuple(sigma[::-1]), mode="constant")
    nz, ny, nx = (n // k for n, k in zip(fine.shape, sub[::-1], strict=True))
    return blurred.reshape(nz, sub[2], ny, sub[1], nx, sub[0]).mean(axis=(1, 3, 5))


def reconstruct(counts: np.ndarray, *, spacing: np.ndarray, recon_fwhm_mm: float) -> np.ndarray:
    """The reconstruction-like in-plane Gaussian (FWHM ``recon_fwhm_mm``) over a (z, y, x) count array."""
    sigma = recon_fwhm_mm / FWHM_PER_SIGMA / np.asarray(spacing, dtype=float)
    return gaussian_filter(counts, sigma=(0.0, sigma[1], sigma[0]), mode="nearest")


def scanner_pet(
    activity: np.ndarray, *, drawn: dict[str, Any], spacing: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """PET in kBq/ml (z, y, x float32) from the mean activity per voxel (background compartment = 1).

    Expected counts with the randoms floor, Poisson counts, the in-plane reconstruction filter, and the
    calibration; ``drawn`` gives ``background_counts``, ``randoms_fraction``, ``recon_fwhm_mm`` and
    ``background_kbq_ml``.
    """
    d = drawn
    lam = expected_counts(activity, background_counts=d["background_counts"], randoms_fraction=d["randoms_fraction"])
    counts = reconstruct(poisson_counts(lam, rng), spacing=spacing, recon_fwhm_mm=d["recon_fwhm_mm"])
    return (counts * np.float32(d["background_kbq_ml"] / d["background_counts"])).astype(np.float32)


def draw_parameters(rng: np.random.Generator) -> dict[str, Any]:
    """One case's parameters drawn uniformly from :data:`RANGES` (and the two orientations)."""
    d: dict[str, Any] = {}
    for name in ("rotation_deg", "translation_mm"):
        d[name] = [float(v) for v in rng.uniform(*RANGES[name], 3)]
    for name in (
        "bed_offset_mm",
        "psf_fwhm_mm",
        "background_counts",
        "randoms_fraction",
        "recon_fwhm_mm",
        "background_kbq_ml",
        "ct_noise_hu",
        "table_hu",
        "table_thickness_mm",
        "table_gap_mm",
    ):
        d[name] = float(rng.uniform(*RANGES[name]))
    d["activity"] = {
        "C2": 1.0,
        "A2": float(rng.uniform(*RANGES["hot_ratio"])),
        "B2": float(rng.uniform(*RANGES["hot_ratio"])),
    }
    d["ct_flipped"], d["pet_flipped"] = (bool(v) for v in rng.integers(0, 2, 2))
    d["centre_jitter_mm"] = [float(v) for v in rng.uniform(-1.0, 1.0, 3)]
    return d


def realistic_phantom(
    *,
    ct_size: tuple[int, int, int],
    ct_spacing: tuple[float, float, float],
    pet_size: tuple[int, int, int],
    pet_spacing: tuple[float, float, float],
    fine_mm: float = 0.2,
    ct_supersample: int = 2,
    n_points: int = 8,
    rng: np.random.Generator | None = None,
    **overrides: Any,
) -> RealisticCase:
    """Build one realistic case; sizes (x, y, z) voxels, spacings mm (see :data:`REALISTIC_SIZES`).

    Parameters are drawn from ``rng`` (:func:`draw_parameters`); ``overrides`` replace drawn ones by
    name (e.g. ``background_counts=30.0``, ``pet_flipped=True``, ``activity={...}``) after the draw,
    so the rest of the case stays the same.
    """
    rng = rng or np.random.default_rng(0)
    d = draw_parameters(rng)
    unknown = set(overrides) - set(d)
    if unknown:
        msg = f"unknown phantom parameters {sorted(unknown)}"
        raise TypeError(msg)
    d.update(overrides)
    ct_spacing_a, pet_spacing_a = np.asarray(ct_spacing, dtype=float), np.asarray(pet_spacing, dtype=float)
    ct_centre = np.array([10.0, -20.0, 30.0])
    ct_origin = ct_centre - ct_spacing_a * (np.asarray(ct_size) - 1) / 2.0
    centre = ct_centre + np.asarray(d["centre_jitter_mm"])
    offset = np.array([0.0, 0.0, d["bed_offset_mm"]])
    m_true = misalignment_matrix(centre, np.asarray(d["rotation_deg"]), np.asarray(d["translation_mm"]), offset)
    pet_origin = centre + offset - pet_spacing_a * (np.asarray(pet_size) - 1) / 2.0

    table = {
        "hu": d["table_hu"],
        "thickness_mm": d["table_thickness_mm"],
        "top_mm": centre[1] + BODY_RADIUS_MM + d["table_gap_mm"],
    }
    ct_arr = render_ct(
        size=ct_size,
        spacing=ct_spacing_a,
        origin=ct_origin,
        centre=centre,
        supersample=ct_supersample,
        table=table,
        noise_hu=d["ct_noise_hu"],
        rng=rng,
    )
    act = render_activity(
        size=pet_size,
        spacing=pet_spacing_a,
        origin=pet_origin,
        to_ct=np.linalg.inv(m_true),
        centre=centre,
        activity=d["activity"],
        psf_fwhm_mm=d["psf_fwhm_mm"],
        fine_mm=fine_mm,
    )
    pet_arr = scanner_pet(act, drawn=d, spacing=pet_spacing_a, rng=rng)

    ct = store(ct_arr, spacing=ct_spacing_a, origin=ct_origin, flipped=d["ct_flipped"])
    pet = store(pet_arr, spacing=pet_spacing_a, origin=pet_origin, flipped=d["pet_flipped"])
    return RealisticCase.from_truth(
        ct=ct,
        pet=pet,
        matrix_true=m_true,
        points_fixed_mm=chamber_points(centre, n_points, rng),
        centre_mm=centre,
        drawn=d,
    )
