"""Small CT/PET phantoms with a known fixed→moving matrix, written as NIfTI or DICOM for upload."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk


def rigid_matrix(rng: np.random.Generator, *, max_deg: float = 5.0, max_mm: float = 4.0) -> np.ndarray:
    angles = np.deg2rad(rng.uniform(-max_deg, max_deg, 3))
    cx, cy, cz = np.cos(angles)
    sx, sy, sz = np.sin(angles)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = rz @ ry @ rx
    m[:3, 3] = rng.uniform(-max_mm, max_mm, 3)
    return m


def _cylinder_with_spheres(shape_zyx: tuple[int, int, int], spacing: float, *, pet: bool) -> np.ndarray:
    z, y, x = np.indices(shape_zyx, dtype=np.float32)
    c = (np.array(shape_zyx, dtype=np.float32) - 1) / 2
    zz, yy, xx = (z - c[0]) * spacing, (y - c[1]) * spacing, (x - c[2]) * spacing
    r = np.hypot(xx, yy)
    half = shape_zyx[0] * spacing * 0.35
    radius = shape_zyx[2] * spacing * 0.3
    inside = (r < radius) & (np.abs(zz) < half)
    wall = inside & (r > radius - 2 * spacing)
    sphere_a = np.sqrt((xx - radius * 0.4) ** 2 + yy**2 + zz**2) < radius * 0.25
    sphere_b = np.sqrt((xx + radius * 0.4) ** 2 + (yy - radius * 0.2) ** 2 + (zz - half * 0.3) ** 2) < radius * 0.18
    if pet:
        return (inside * 40.0 + sphere_a * 120.0 + sphere_b * 200.0).astype(np.float32)
    return (inside * 100.0 + wall * 900.0 + sphere_a * 300.0 + sphere_b * 500.0 - 1000.0 * ~inside).astype(np.float32)


@dataclass(frozen=True)
class PetCtPair:
    ct: sitk.Image
    pet: sitk.Image
    matrix: np.ndarray  # fixed (CT) LPS mm -> moving (PET) LPS mm
    landmarks_fixed: np.ndarray
    landmarks_moving: np.ndarray


def pet_ct_pair(rng: np.random.Generator, *, ct_shape=(32, 48, 48), ct_spacing=1.0, pet_spacing=2.0) -> PetCtPair:
    """CT and PET of one cylinder phantom; the PET is the CT object moved by the inverse of ``matrix``."""
    matrix = rigid_matrix(rng)
    ct = sitk.GetImageFromArray(_cylinder_with_spheres(ct_shape, ct_spacing, pet=False))
    ct.SetSpacing([ct_spacing] * 3)
    ct.SetOrigin([-(n - 1) * ct_spacing / 2 for n in ct_shape[::-1]])
    pet_shape = tuple(max(8, int(round(n * ct_spacing / pet_spacing))) for n in ct_shape)
    pet_ref = sitk.Image(pet_shape[::-1], sitk.sitkFloat32)
    pet_ref.SetSpacing([pet_spacing] * 3)
    pet_ref.SetOrigin([-(n - 1) * pet_spacing / 2 for n in pet_shape[::-1]])
    pet_src = sitk.GetImageFromArray(_cylinder_with_spheres(ct_shape, ct_spacing, pet=True))
    pet_src.CopyInformation(ct)
    # PET voxel at position q shows the object at CT position matrix^-1 q.
    inverse = np.linalg.inv(matrix)
    transform = sitk.AffineTransform(3)
    transform.SetMatrix(inverse[:3, :3].ravel().tolist())
    transform.SetTranslation(inverse[:3, 3].tolist())
    pet = sitk.Resample(pet_src, pet_ref, transform, sitk.sitkLinear, 0.0, sitk.sitkFloat32)
    fixed = rng.uniform(-10, 10, size=(6, 3))
    moving = fixed @ matrix[:3, :3].T + matrix[:3, 3]
    return PetCtPair(ct=ct, pet=pet, matrix=matrix, landmarks_fixed=fixed, landmarks_moving=moving)


def write_nifti(image: sitk.Image, path: Path) -> Path:
    sitk.WriteImage(image, str(path))
    return path
