"""The thesis' phantom 2 as a synthetic microCT / miniPET pair with a known misalignment.

Geometry (phantom frame, mm, centred on the phantom; the phantom frame is the CT's LPS frame
shifted to the phantom centre ``c0``):

- a polyethylene (PE) body with a D-shaped cross-section (radius 12 mm, flat side at
  x = +9 mm) and half-height 13 mm, walls 0.5 mm thick, plus a filling port (PE tube, outer
  radius 1.5 mm, lumen 1 mm, 3 mm tall) off-axis on the top cap. The flat side and the port
  break the rotational symmetry so that a rotation about the cylinder axis is observable on
  binary masks (the thesis notes phantom 2 "is not cylindrical");
- chamber C2 (the inside of the body, ≈ 8.5 ml once the spheres are removed; see
  :func:`phantom_volumes_ml`);
- two PE-walled spheres inside C2: A2 (0.15 ml, radius 3.30 mm) and B2 (0.65 ml, radius 5.37 mm).

CT: air −1000 HU, PE −90 HU, water 0 HU, Gaussian noise, values clipped below at −1000 HU as a
scanner's unsigned storage does (so a min–max rescale is not set by noise outliers). PET: activity in C2, B2 and A2 at
relative concentrations 1 : 2 : 3 (the thesis' dilutions would give ≈ 1 : 7 : 23, which leaves
C2 below the thesis threshold 20/255 after min–max rescaling; we choose milder ratios so the
whole phantom is "active everywhere at different concentrations" as the thesis describes),
none in the PE walls, evaluated with 2×2×3 supersampling, blurred by a Gaussian point spread
function and given Gaussian noise.

The true transform ``matrix_true`` maps a CT point p (LPS mm) to the PET point
``R (p − c0) + c0 + t + fov_offset`` (ITK's fixed → moving convention), with R a random rotation
about the phantom centre (each Euler angle ≤ ``max_rotation_deg``), t a random translation
(each component ≤ ``max_translation_mm``) and ``fov_offset`` a z offset (≤ ``max_z_offset_mm``)
that a pipeline is told through ``fov_offset_mm`` (the bed/FOV pre-alignment of the thesis).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from worker.imaging.meta import ImageMeta
from worker.pipelines.base import PipelineInput

HU_AIR, HU_PE, HU_WATER = -1000.0, -90.0, 0.0
BODY_RADIUS_MM, BODY_HALF_HEIGHT_MM, BODY_FLAT_X_MM = 12.0, 13.0, 9.0
WALL_MM = 0.5
PORT_XY_MM, PORT_RADIUS_MM, PORT_LUMEN_MM, PORT_HEIGHT_MM = (-5.0, 4.0), 1.5, 1.0, 3.0
SPHERE_A_CENTRE_MM, SPHERE_A_RADIUS_MM = (-4.5, -4.0, -5.0), 3.296  # 0.15 ml
SPHERE_B_CENTRE_MM, SPHERE_B_RADIUS_MM = (1.0, 4.5, 4.0), 5.372  # 0.65 ml
ACTIVITY = {"C2": 1.0, "B2": 2.0, "A2": 3.0}

SIZES = {
    "full": {
        "ct_size": (600, 600, 300),
        "ct_spacing": (0.083, 0.083, 0.167),
        "pet_size": (128, 128, 35),
        "pet_spacing": (0.4, 0.4, 1.5),
    },
    "half": {
        "ct_size": (300, 300, 150),
        "ct_spacing": (0.166, 0.166, 0.334),
        "pet_size": (128, 128, 35),
        "pet_spacing": (0.4, 0.4, 1.5),
    },
    "small": {
        "ct_size": (96, 96, 64),
        "ct_spacing": (0.52, 0.52, 0.78),
        "pet_size": (64, 64, 35),
        "pet_spacing": (0.8, 0.8, 1.5),
    },
}


@dataclass(frozen=True)
class PetCtCase:
    """One synthetic case. Matrices are 4×4, fixed (CT) LPS mm → moving (PET header) LPS mm.

    ``points_fixed_mm`` are N×3 points inside the phantom (CT LPS mm); ``points_moving_mm`` the
    same material points in the PET's header physical space. ``scale`` is the factor that
    multiplies the PET header spacing to give the true one (``None`` when the header is right).
    """

    ct: sitk.Image
    pet: sitk.Image
    matrix_true: np.ndarray
    points_fixed_mm: np.ndarray
    points_moving_mm: np.ndarray
    fov_offset_mm: tuple[float, float, float]
    scale: tuple[float, float, float] | None
    centre_mm: np.ndarray


def euler_zyx(angles_deg: np.ndarray) -> np.ndarray:
    """Rotation R = Rz · Ry · Rx for angles (about x, y, z) in degrees, as ITK's Euler3D does."""
    ax, ay, az = np.deg2rad(angles_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _d_shape(x: np.ndarray, y: np.ndarray, inset: float) -> np.ndarray:
    """Inside the D-shaped cross-section shrunk by ``inset`` mm (phantom frame)."""
    return (x * x + y * y <= (BODY_RADIUS_MM - inset) ** 2) & (x <= BODY_FLAT_X_MM - inset)


def labels(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean material maps at phantom-frame points (broadcastable arrays, mm)."""
    in_body = _d_shape(x, y, 0.0) & (np.abs(z) <= BODY_HALF_HEIGHT_MM)
    in_c2 = _d_shape(x, y, WALL_MM) & (np.abs(z) <= BODY_HALF_HEIGHT_MM - WALL_MM)
    pr2 = (x - PORT_XY_MM[0]) ** 2 + (y - PORT_XY_MM[1]) ** 2
    port_z = (z > BODY_HALF_HEIGHT_MM - WALL_MM) & (z <= BODY_HALF_HEIGHT_MM + PORT_HEIGHT_MM)
    in_body = in_body | (port_z & (pr2 <= PORT_RADIUS_MM**2))
    in_c2 = in_c2 | (port_z & (pr2 <= PORT_LUMEN_MM**2))
    out = {"body": in_body, "C2": in_c2}
    for name, centre, radius in (
        ("A2", SPHERE_A_CENTRE_MM, SPHERE_A_RADIUS_MM),
        ("B2", SPHERE_B_CENTRE_MM, SPHERE_B_RADIUS_MM),
    ):
        r2 = (x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2
        out[name + "_shell"] = r2 <= (radius + WALL_MM) ** 2
        out[name] = r2 <= radius**2
    return out


def hu_values(lab: dict[str, np.ndarray]) -> np.ndarray:
    """CT numbers (HU, float32) of the materials in ``lab`` (:func:`labels`): air, PE walls, water."""
    hu = np.full(np.shape(lab["body"]), HU_AIR, dtype=np.float32)
    hu[lab["body"]] = HU_PE
    hu[lab["C2"]] = HU_WATER
    for name in ("A2", "B2"):
        hu[lab[name + "_shell"]] = HU_PE
        hu[lab[name]] = HU_WATER
    return hu


def activity_values(lab: dict[str, np.ndarray], activity: dict[str, float]) -> np.ndarray:
    """Activity concentration at the points of ``lab``: ``activity`` per chamber (C2, A2, B2), 0 in walls and air."""
    act = np.where(lab["C2"], activity["C2"], 0.0)
    for name in ("A2", "B2"):
        act = np.where(lab[name + "_shell"], 0.0, act)
        act = np.where(lab[name], activity[name], act)
    return act


def misalignment_matrix(
    centre: np.ndarray, rotation_deg: np.ndarray, translation_mm: np.ndarray, offset_mm: np.ndarray
) -> np.ndarray:
    """4×4 fixed (CT LPS mm) → moving (PET LPS mm): p ↦ R (p − centre) + centre + t + offset."""
    r = euler_zyx(np.asarray(rotation_deg, dtype=float))
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = centre + np.asarray(translation_mm) + np.asarray(offset_mm) - r @ centre
    return m


def chamber_points(centre: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` uniform points (n, 3; LPS mm) inside chamber C2 of a phantom centred at ``centre``, away from the walls."""
    pts = []
    while len(pts) < n:
        p = rng.uniform([-10.0, -10.0, -11.0], [8.0, 10.0, 11.0])
        if p[0] ** 2 + p[1] ** 2 <= 10.0**2:
            pts.append(p + centre)
    return np.asarray(pts)


def _ct_array(
    size: tuple[int, int, int],
    spacing: tuple[float, float, float],
    origin: np.ndarray,
    centre: np.ndarray,
    noise_hu: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """CT in HU as a (z, y, x) int16 array; slice-wise assembly keeps the full size fast."""
    axes = [origin[i] + spacing[i] * np.arange(size[i]) - centre[i] for i in range(3)]
    x, y, z = axes[0][None, :], axes[1][:, None], axes[2]
    vol = np.full(size[::-1], HU_AIR, dtype=np.float32)
    top_z = BODY_HALF_HEIGHT_MM + PORT_HEIGHT_MM
    band = np.flatnonzero(np.abs(z) <= top_z)
    for k in band:  # one 2D evaluation per slice: cheap and vectorised in-plane
        vol[k] = hu_values(labels(x, y, np.float64(z[k])))
    vol += rng.standard_normal(vol.shape, dtype=np.float32) * np.float32(noise_hu)
    np.maximum(vol, np.float32(HU_AIR), out=vol)  # scanners store air clipped at their lower limit
    return np.round(vol).astype(np.int16)


def _pet_array(
    size: tuple[int, int, int],
    spacing: tuple[float, float, float],
    origin: np.ndarray,
    to_ct: np.ndarray,
    centre: np.ndarray,
    fwhm_mm: tuple[float, float, float],
    noise: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """PET activity as a (z, y, x) float32 array in the PET's true physical grid."""
    from scipy.ndimage import gaussian_filter

    sub = (2, 2, 3)
    offsets = [((np.arange(s) + 0.5) / s - 0.5) * spacing[i] for i, s in enumerate(sub)]
    acc = np.zeros(size[::-1], dtype=np.float32)
    grids = [origin[i] + spacing[i] * np.arange(size[i]) for i in range(3)]
    qz, qy, qx = np.meshgrid(grids[2], grids[1], grids[0], indexing="ij")
    for ox in offsets[0]:
        for oy in offsets[1]:
            for oz in offsets[2]:
                q = np.stack([qx + ox, qy + oy, qz + oz], axis=-1)
                p = q @ to_ct[:3, :3].T + to_ct[:3, 3] - centre
                acc += activity_values(labels(p[..., 0], p[..., 1], p[..., 2]), ACTIVITY).astype(np.float32)
    acc /= np.prod(sub)
    sigma_vox = [fwhm_mm[i] / 2.3548 / spacing[i] for i in (2, 1, 0)]
    acc = gaussian_filter(acc, sigma=sigma_vox, mode="constant")
    acc += rng.standard_normal(acc.shape, dtype=np.float32) * np.float32(noise)
    return np.clip(acc, 0.0, None).astype(np.float32)


def thesis_phantom(
    *,
    ct_size: tuple[int, int, int] = (600, 600, 300),
    ct_spacing: tuple[float, float, float] = (0.083, 0.083, 0.167),
    pet_size: tuple[int, int, int] = (128, 128, 35),
    pet_spacing: tuple[float, float, float] = (0.4, 0.4, 1.5),
    pet_header_spacing: tuple[float, float, float] | None = None,
    max_rotation_deg: float = 5.0,
    max_translation_mm: float = 4.0,
    max_z_offset_mm: float = 10.0,
    rotation_deg: tuple[float, float, float] | None = None,
    translation_mm: tuple[float, float, float] | None = None,
    z_offset_mm: float | None = None,
    pet_fwhm_mm: tuple[float, float, float] = (1.2, 1.2, 2.0),
    ct_noise_hu: float = 20.0,
    pet_noise: float = 0.03,
    n_points: int = 8,
    rng: np.random.Generator | None = None,
) -> PetCtCase:
    """Build one CT/PET case of phantom 2 with a random (or given) misalignment.

    Sizes are (x, y, z) voxels, spacings mm; ``rotation_deg`` (about x, y, z, through the phantom
    centre), ``translation_mm`` and ``z_offset_mm`` fix the misalignment instead of drawing it.
    ``pet_header_spacing`` writes a wrong spacing into the PET header (the thesis' magnification
    case) while keeping the volume centre; the case's ``scale`` is then true / header spacing.
    """
    rng = rng or np.random.default_rng(0)
    ct_spacing_a = np.asarray(ct_spacing, dtype=float)
    ct_origin = np.array([10.0, -20.0, 30.0]) - ct_spacing_a * (np.asarray(ct_size) - 1) / 2.0
    centre = np.array([10.0, -20.0, 30.0]) + rng.uniform(-1.0, 1.0, 3)
    rot = np.asarray(
        rotation_deg if rotation_deg is not None else rng.uniform(-max_rotation_deg, max_rotation_deg, 3), dtype=float
    )
    trans = np.asarray(
        translation_mm if translation_mm is not None else rng.uniform(-max_translation_mm, max_translation_mm, 3),
        dtype=float,
    )
    dz = float(z_offset_mm if z_offset_mm is not None else rng.uniform(-max_z_offset_mm, max_z_offset_mm))
    offset = np.array([0.0, 0.0, dz])
    m_true = misalignment_matrix(centre, rot, trans, offset)

    pet_spacing_a = np.asarray(pet_spacing, dtype=float)
    pet_centre = centre + offset
    pet_origin = pet_centre - pet_spacing_a * (np.asarray(pet_size) - 1) / 2.0
    ct_arr = _ct_array(ct_size, tuple(ct_spacing_a), ct_origin, centre, ct_noise_hu, rng)
    pet_arr = _pet_array(
        pet_size, tuple(pet_spacing_a), pet_origin, np.linalg.inv(m_true), centre, pet_fwhm_mm, pet_noise, rng
    )

    ct = sitk.GetImageFromArray(ct_arr)
    ct.SetSpacing(tuple(float(v) for v in ct_spacing_a))
    ct.SetOrigin(tuple(float(v) for v in ct_origin))
    pet = sitk.GetImageFromArray(pet_arr)
    scale = None
    matrix = m_true
    if pet_header_spacing is None:
        pet.SetSpacing(tuple(float(v) for v in pet_spacing_a))
        pet.SetOrigin(tuple(float(v) for v in pet_origin))
    else:
        header = np.asarray(pet_header_spacing, dtype=float)
        scale_a = pet_spacing_a / header
        scale = tuple(float(v) for v in scale_a)
        pet.SetSpacing(tuple(float(v) for v in header))
        pet.SetOrigin(tuple(float(v) for v in pet_centre - header * (np.asarray(pet_size) - 1) / 2.0))
        to_header = np.eye(4)  # true PET point q -> header point c + (q - c) / scale
        to_header[:3, :3] = np.diag(1.0 / scale_a)
        to_header[:3, 3] = pet_centre - pet_centre / scale_a
        matrix = to_header @ m_true

    pf = chamber_points(centre, n_points, rng)
    pm = pf @ matrix[:3, :3].T + matrix[:3, 3]
    return PetCtCase(
        ct=ct,
        pet=pet,
        matrix_true=matrix,
        points_fixed_mm=pf,
        points_moving_mm=pm,
        fov_offset_mm=(0.0, 0.0, dz),
        scale=scale,
        centre_mm=centre,
    )


def phantom_volumes_ml() -> dict[str, float]:
    """Chamber volumes (ml) of the analytic phantom, integrated on a 0.05 mm grid."""
    h = 0.05
    ax = np.arange(-13.0, 13.0, h) + h / 2
    vols = {"C2": 0.0, "A2": 0.0, "B2": 0.0}
    for z in np.arange(-13.0, 16.0 + h, h) + h / 2:
        lab = labels(ax[None, :], ax[:, None], np.float64(z))
        c2 = lab["C2"] & ~lab["A2_shell"] & ~lab["B2_shell"]
        vols["C2"] += c2.sum()
        vols["A2"] += lab["A2"].sum()
        vols["B2"] += lab["B2"].sum()
    return {k: float(v) * h**3 / 1000.0 for k, v in vols.items()}


def as_input(image: sitk.Image, *, modality: str, kind: str = "volume") -> PipelineInput:
    """Wrap a phantom image as a pipeline input (no DICOM files), metadata taken from the image;
    ``kind`` "volume" or "projection" (a DSA view)."""
    meta = ImageMeta(
        kind=kind,
        modality=modality,
        size=image.GetSize(),
        spacing=image.GetSpacing(),
        origin=image.GetOrigin(),
        direction=image.GetDirection(),
    )
    return PipelineInput(image=image, meta=meta)


def write_dicom_series(
    image: sitk.Image, directory: Path, *, modality: str, study_uid: str, frame_uid: str
) -> list[Path]:
    """Write a 3D phantom image as a CT or PT DICOM series (one file per axial slice, identity direction).

    CT values are stored as int16 HU; PT values as uint16 with a series RescaleSlope.
    """
    from tests.phantoms import dicom

    arr = sitk.GetArrayFromImage(image).astype(np.float64)
    if modality == "CT":
        stored, slope = np.round(arr).astype(np.int16), 1.0
    else:
        slope = max(float(arr.max()), 1e-12) / 65535.0
        stored = np.round(np.clip(arr, 0, None) / slope).astype(np.uint16)
    return dicom.write_dicom_series(
        stored,
        directory=directory,
        modality=modality,
        spacing=image.GetSpacing(),
        origin=image.GetOrigin(),
        study_uid=study_uid,
        frame_uid=frame_uid,
        rescale_slope=slope,
    )
