"""Realistic DSA/MRA phantom: an oblique, anisotropic TOF-like MRA and log-subtracted 12-bit DSA views.

The tree is grown by :func:`tests.phantoms.vessels._grow_tree` in the MRA's *grid frame* (mm
along the stored index axes, origin at voxel 0) and mapped to LPS by the stored direction, so
every voxel-wise step is axis-aligned. Everything is drawn from the ``rng`` handed in.

- MRA (TOF-like): tissue ≈ 120 inside an ellipsoidal head, a brighter skin/fat shell, vessels
  3.5–5 × tissue (larger vessels brighter) with partial volume, one or two bright non-vessel
  blobs (2.5–3.3 × tissue) a few mm from the tree, a multiplicative bias field of ±12 %, Rician
  noise of σ 12–20; anisotropic voxels; stored LPS or RAS with an oblique tilt of up to 8°.
- Patient and C-arm: the MRA is rotated by up to ±6° per axis about the tree centre (the patient
  on the table); each view is ``pose_from_positioner`` (view 0 AP-like: primary ±25°, secondary
  ±20°; view 1 lateral-like: primary 75–105°, secondary ±10°) around an isocentre near the tree;
  SID 950–1100 mm, pixel 0.30–0.40 mm, source–patient 700–800 mm, principal point up to 6 px off
  the image centre. The true transform of view k is ``C_k · P`` (MRA LPS → C-arm, contract frame).
- DSA: the perspective line integral L (mm) of the tree's occupancy, cast through a fine
  voxelisation; expected quanta of a mask and a live exposure, N0·exp(−A) with A the smooth head
  attenuation plus a skull shell (shifted by under a pixel in the live exposure: a faint edge
  residual), and μ·L plus a smooth low-frequency term in the live one; Poisson noise on both
  (signal dependent), detector blur σ ≈ 0.6 px, log subtraction D = ln(mask) − ln(live), and
  pixel = offset ∓ gain·D rounded into 0–4095 (``polarity`` "dark": vessels darker).
- Markers: centreline points (radius ≥ 1 mm) spread over the tree, their exact pixels and the
  pixels a user would give (Gaussian localisation error σ = 0.3 px per coordinate).
- Start: the pose a job computes from the positioner readouts alone (isocentre at the MRA
  volume centre, no patient rotation), per view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
from scipy import ndimage

from tests.phantoms.vessels import (
    MAX_RADIUS_MM,
    MIN_RADIUS_MM,
    Branch,
    PhantomView,
    VesselCase,
    _grow_tree,
    _nearest_radius,
    _smooth_field,
    _tube_field,
)
from worker.imaging.carm import make_geometry, pose_from_positioner, project_points, rotation_xyz
from worker.pipelines.dsa_mra.projection import ray_cast

TISSUE_LEVEL = 120.0
MARKER_ERROR_PX = 0.3
MAX_TILT_DEG = 8.0
MAX_PATIENT_ROTATION_DEG = 6.0
DSA_MAX_VALUE = 4095


@dataclass(frozen=True, kw_only=True)
class RealisticView(PhantomView):
    """A :class:`PhantomView` (``dsa`` (H, W) uint16 in 0–4095, ``markers_px`` the noisy marker
    pixels) plus the noise-free vessel path length ``path_mm`` (H, W) mm along every pixel's ray,
    the exact marker pixels, the positioner readouts (degrees, mm) and the start pose computed
    from them."""

    path_mm: np.ndarray
    markers_px_true: np.ndarray
    positioner: dict
    start_transform: np.ndarray


@dataclass(frozen=True, kw_only=True)
class RealisticCase(VesselCase):
    """A :class:`VesselCase` with the drawn acquisition parameters: Rician ``noise_sigma``,
    ``storage`` ("LPS" or "RAS") and ``tilt_deg`` of the stored direction, the blob centres (LPS
    mm) and the patient rotation on the table (θ, φ, ψ deg about LPS x, y, z)."""

    noise_sigma: float
    storage: str
    tilt_deg: float
    blobs_mm: np.ndarray
    patient_rotation_deg: np.ndarray


def _rotation_about(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    """3×3 rotation by ``angle_deg`` about unit ``axis`` (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    angle = np.deg2rad(angle_deg)
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def _storage_direction(rng: np.random.Generator) -> tuple[np.ndarray, str, float]:
    """Direction matrix (columns: LPS directions of the index axes), its storage name and tilt (deg)."""
    storage = str(rng.choice(["LPS", "RAS"]))
    flips = np.diag([1.0, 1.0, 1.0] if storage == "LPS" else [-1.0, -1.0, 1.0])
    axis = rng.normal(size=3)
    tilt = float(rng.uniform(2.0, MAX_TILT_DEG))
    return _rotation_about(axis / np.linalg.norm(axis), tilt) @ flips, storage, tilt


def _blobs(
    rng: np.random.Generator, tree_q: list[Branch], lo: np.ndarray, hi: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One or two (centre, semi-axes) ellipsoids (grid-frame mm) 2–6 mm from the tree's surface."""
    points = np.concatenate([b.points_mm for b in tree_q])
    radii = np.concatenate([b.radii_mm for b in tree_q])
    blobs = []
    for _ in range(int(rng.integers(1, 3))):
        for _ in range(100):
            axes = rng.uniform(2.0, 4.5, 3)
            anchor = int(rng.integers(len(points)))
            offset = rng.normal(size=3)
            offset *= (radii[anchor] + axes.max() + rng.uniform(2.0, 6.0)) / np.linalg.norm(offset)
            centre = points[anchor] + offset
            gap = np.min(np.linalg.norm(points - centre, axis=1) - radii)
            if gap > axes.max() + 1.5 and np.all(centre > lo + 6.0) and np.all(centre < hi - 6.0):
                blobs.append((centre, axes))
                break
    return blobs


def _mra_array(
    rng: np.random.Generator, tree_q: list[Branch], local: sitk.Image, blobs: list, sigma: float, noise: bool
) -> tuple[np.ndarray, np.ndarray]:
    """(z, y, x) TOF-like intensities on the grid-frame image ``local`` and the tree mask (uint8)."""
    spacing = np.array(local.GetSpacing())
    field = _tube_field(tree_q, local)
    occupancy = np.clip(0.5 - field / float(np.cbrt(np.prod(spacing))), 0.0, 1.0)
    shape = field.shape
    axes_mm = [np.arange(n) * s for n, s in zip(local.GetSize(), spacing, strict=True)]
    zz, yy, xx = np.meshgrid(axes_mm[2], axes_mm[1], axes_mm[0], indexing="ij")
    half = (np.array(local.GetSize()) - 1) * spacing / 2.0
    head = (
        ((xx - half[0]) / (0.97 * half[0])) ** 2
        + ((yy - half[1]) / (0.97 * half[1])) ** 2
        + ((zz - half[2]) / (1.15 * half[2])) ** 2
    )
    tissue = TISSUE_LEVEL * (1.0 + 0.04 * _smooth_field(rng, shape, 6.0))
    image = np.where(head < 1.0, tissue, 3.0)
    image = np.where((head >= 0.88) & (head < 1.0), 1.6 * TISSUE_LEVEL, image)  # skin and subcutaneous fat
    for centre, semi in blobs:
        inside = (
            ((xx - centre[0]) / semi[0]) ** 2 + ((yy - centre[1]) / semi[1]) ** 2 + ((zz - centre[2]) / semi[2]) ** 2
        )
        image = np.where(inside < 1.0, rng.uniform(2.5, 3.3) * TISSUE_LEVEL, image)
    low, high = rng.uniform(3.5, 4.0), rng.uniform(4.5, 5.0)
    radius = _nearest_radius(tree_q, local, occupancy > 0)
    level = TISSUE_LEVEL * (
        low + (high - low) * np.clip((radius - MIN_RADIUS_MM) / (MAX_RADIUS_MM - MIN_RADIUS_MM), 0, 1)
    )
    image = image * (1.0 - occupancy) + level * occupancy
    image = image * (1.0 + 0.12 * _smooth_field(rng, shape, 30.0))  # receive-coil bias field
    if noise:
        image = np.hypot(image + rng.normal(0.0, sigma, shape), rng.normal(0.0, sigma, shape))  # Rician magnitude
    return image.astype(np.float32), (field <= 0.0).astype(np.uint8)


def _skull_chord(shape: tuple[int, int], centre: np.ndarray, semi: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """(H, W) normalised chord (0–1) through an ellipsoidal skull shell of inner radius 0.9, seen in
    the detector with its outline ellipse at ``centre`` (u, v px), semi-axes ``semi`` px, moved by ``shift`` px."""
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    rho2 = ((cols - centre[0] - shift[0]) / semi[0]) ** 2 + ((rows - centre[1] - shift[1]) / semi[1]) ** 2
    inner = 0.9**2
    chord = np.sqrt(np.clip(1.0 - rho2, 0.0, None)) - np.sqrt(np.clip(inner - rho2, 0.0, None))
    return chord / np.sqrt(1.0 - inner)


def _dsa_image(rng: np.random.Generator, path_mm: np.ndarray, polarity: str, noise: bool) -> np.ndarray:
    """(H, W) uint16 12-bit log-subtracted DSA of the vessel path lengths ``path_mm`` (see module docstring)."""
    shape = path_mm.shape
    n0 = rng.uniform(5000.0, 10000.0)  # quanta per pixel without patient
    head = rng.uniform(1.8, 2.2) * (1.0 + 0.15 * _smooth_field(rng, shape, 60.0))
    semi = rng.uniform(0.55, 0.75, 2) * np.array(shape[::-1])
    centre = np.array(shape[::-1]) / 2.0 + rng.uniform(-0.35, 0.35, 2) * np.array(shape[::-1])
    bone = rng.uniform(0.8, 1.2)
    shift = rng.normal(0.0, 0.4, 2)
    mask_skull = bone * _skull_chord(shape, centre, semi, np.zeros(2))
    live_skull = bone * _skull_chord(shape, centre, semi, shift)
    iodine = rng.uniform(0.10, 0.15) * path_mm
    drift = 0.04 * _smooth_field(rng, shape, 80.0)
    mask_counts = n0 * np.exp(-(head + mask_skull))
    live_counts = n0 * np.exp(-(head + live_skull + iodine + drift))
    if noise:
        mask_counts = rng.poisson(mask_counts).astype(np.float64)
        live_counts = rng.poisson(live_counts).astype(np.float64)
    blur = rng.uniform(0.5, 0.7)
    mask_counts = ndimage.gaussian_filter(mask_counts, blur)
    live_counts = ndimage.gaussian_filter(live_counts, blur)
    subtracted = np.log(np.maximum(mask_counts, 0.5)) - np.log(np.maximum(live_counts, 0.5))
    offset, gain = rng.uniform(2800.0, 3200.0), rng.uniform(1000.0, 1300.0)
    sign = -1.0 if polarity == "dark" else 1.0
    values = np.rint(offset + sign * gain * subtracted)
    return np.clip(values, 0, DSA_MAX_VALUE).astype(np.uint16)


def _markers(rng: np.random.Generator, tree: list[Branch], count: int, inside) -> np.ndarray:
    """(count, 3) LPS centreline points of radius ≥ 1 mm accepted by ``inside``, spread by farthest-point sampling."""
    points = np.concatenate([b.points_mm for b in tree])
    radii = np.concatenate([b.radii_mm for b in tree])
    candidates = points[(radii >= 1.0) & inside(points)]
    if len(candidates) < count:
        candidates = points[inside(points)]
    chosen = [int(rng.integers(len(candidates)))]
    distance = np.linalg.norm(candidates - candidates[chosen[0]], axis=1)
    while len(chosen) < min(count, len(candidates)):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(candidates - candidates[chosen[-1]], axis=1))
    return candidates[chosen]


def _positioner(rng: np.random.Generator, index: int) -> dict:
    """Positioner readouts of view ``index``: angles (deg) and source–patient distance (mm)."""
    if index % 2 == 0:
        primary, secondary = rng.uniform(-25.0, 25.0), rng.uniform(-20.0, 20.0)
    else:
        primary, secondary = rng.uniform(75.0, 105.0), rng.uniform(-10.0, 10.0)
    return {
        "primary_deg": float(primary),
        "secondary_deg": float(secondary),
        "source_patient_mm": float(rng.uniform(700.0, 800.0)),
    }


def realistic_case(
    *,
    rng: np.random.Generator,
    shape: tuple[int, int, int] = (160, 160, 96),
    spacing_mm: tuple[float, float, float] = (0.6, 0.6, 0.8),
    n_views: int = 2,
    dsa_shape: tuple[int, int] = (512, 512),
    n_markers: int = 10,
    noise: bool = True,
    dsa_grid_mm: float = 0.4,
    polarity: str = "dark",
    pixel_scale: float = 1.0,
) -> RealisticCase:
    """Build a random realistic case.

    ``shape`` is the MRA size in ITK order (x, y, z voxels) and ``spacing_mm`` its anisotropic
    spacing; the stored grid's centre is near LPS (5, −10, 20) mm. ``dsa_shape`` is (H, W) pixels;
    the detector pixel size is drawn in 0.30–0.40 mm times ``pixel_scale`` (> 1 for small test
    images that keep the field of view).
    ``noise=False`` gives noise-free MRA and DSA (the bias field, skull residual and blur stay).
    ``dsa_grid_mm`` is the voxel size of the fine tube voxelisation the DSA line integrals are cast
    through. ``polarity`` "dark" (vessels darker, the contract's default) or "bright".
    """
    if n_views < 1:
        msg = f"n_views must be >= 1, got {n_views}"
        raise ValueError(msg)
    if polarity not in ("dark", "bright"):
        msg = f"polarity must be 'dark' or 'bright', got {polarity!r}"
        raise ValueError(msg)
    size = np.array(shape, dtype=int)
    spacing = np.array(spacing_mm, dtype=np.float64)
    direction, storage, tilt = _storage_direction(rng)
    extent = (size - 1) * spacing
    origin = np.array([5.0, -10.0, 20.0]) - direction @ (extent / 2.0)

    def to_lps(q: np.ndarray) -> np.ndarray:
        return origin + q @ direction.T

    for _ in range(20):  # a tree of at least four branches: a single tube leaves a pose undetermined
        tree_q = _grow_tree(rng, np.zeros(3), extent)
        if len(tree_q) >= 4:
            break
    tree = [Branch(to_lps(b.points_mm), b.radii_mm, b.parent) for b in tree_q]
    sigma = float(rng.uniform(12.0, 20.0))
    blobs = _blobs(rng, tree_q, np.zeros(3), extent)
    local = sitk.Image([int(n) for n in size], sitk.sitkFloat32)
    local.SetSpacing(spacing.tolist())
    array, mask_array = _mra_array(rng, tree_q, local, blobs, sigma, noise)
    mra = sitk.GetImageFromArray(array)
    mra.SetSpacing(spacing.tolist())
    mra.SetOrigin(origin.tolist())
    mra.SetDirection(direction.ravel().tolist())
    mask = sitk.GetImageFromArray(mask_array)
    mask.CopyInformation(mra)

    fine_size = np.ceil(extent / dsa_grid_mm).astype(int) + 1
    fine_local = sitk.Image([int(n) for n in fine_size], sitk.sitkFloat32)
    fine_local.SetSpacing([dsa_grid_mm] * 3)
    occupancy = np.clip(0.5 - _tube_field(tree_q, fine_local) / dsa_grid_mm, 0.0, 1.0).astype(np.float32)
    tube = sitk.GetImageFromArray(occupancy)
    tube.SetSpacing([dsa_grid_mm] * 3)
    tube.SetOrigin(origin.tolist())
    tube.SetDirection(direction.ravel().tolist())

    all_points = np.concatenate([b.points_mm for b in tree])
    tree_centre = 0.5 * (all_points.min(axis=0) + all_points.max(axis=0))
    rotation_deg = rng.uniform(-MAX_PATIENT_ROTATION_DEG, MAX_PATIENT_ROTATION_DEG, 3)
    patient = np.eye(4)  # MRA LPS → the patient's LPS on the table: a rotation about the tree centre
    patient[:3, :3] = rotation_xyz(angles_deg=rotation_deg)
    patient[:3, 3] = tree_centre - patient[:3, :3] @ tree_centre
    isocentre = tree_centre + rng.normal(0.0, 3.0, 3)
    volume_centre = origin + direction @ (extent / 2.0)
    shapes = (np.array(dsa_shape[::-1]) - 1).astype(float)

    views: list[RealisticView] = []
    seeds_px: list[np.ndarray] = []
    readouts = [_positioner(rng, index) for index in range(n_views)]
    geometries, transforms = [], []
    for readout in readouts:
        centre_px = (np.array(dsa_shape[::-1]) - 1) / 2.0 + rng.uniform(-6.0, 6.0, 2)
        pixel = float(rng.uniform(0.30, 0.40)) * pixel_scale
        geometries.append(
            make_geometry(
                source_detector_mm=float(rng.uniform(950.0, 1100.0)),
                pixel_spacing_mm=(pixel, pixel),
                shape=dsa_shape,
                principal_point_px=tuple(centre_px),
            )
        )
        carm = pose_from_positioner(
            primary_deg=readout["primary_deg"],
            secondary_deg=readout["secondary_deg"],
            source_patient_mm=readout["source_patient_mm"],
            isocenter_lps=isocentre,
        )
        transforms.append(carm @ patient)

    def inside(points: np.ndarray) -> np.ndarray:
        ok = np.ones(len(points), dtype=bool)
        for geometry, transform in zip(geometries, transforms, strict=True):
            pixels = project_points(points_mm=points, geometry=geometry, transform=transform)
            ok &= np.all((pixels >= 20.0) & (pixels <= shapes - 20.0), axis=1)
        return ok

    markers = _markers(rng, tree, n_markers, inside)
    root = tree[0].points_mm  # the seed: 10 mm into the root (as the clean set), or the first root point all views see
    seen = np.flatnonzero(inside(root[20:]))
    seed_mm = root[20 + seen[0]] if len(seen) else root[min(len(root) - 1, 20)]
    for readout, geometry, transform in zip(readouts, geometries, transforms, strict=True):
        path_mm, _ = ray_cast(volume=tube, geometry=geometry, transform=transform, step_mm=dsa_grid_mm / 2.0)
        exact = project_points(points_mm=markers, geometry=geometry, transform=transform)
        start = pose_from_positioner(
            primary_deg=readout["primary_deg"],
            secondary_deg=readout["secondary_deg"],
            source_patient_mm=readout["source_patient_mm"],
            isocenter_lps=volume_centre,
        )
        views.append(
            RealisticView(
                dsa=_dsa_image(rng, path_mm, polarity, noise),
                geometry=geometry,
                transform_true=transform,
                vessel_mask_true=path_mm > 0.25 * dsa_grid_mm,
                markers_px=exact + (rng.normal(0.0, MARKER_ERROR_PX, exact.shape) if noise else 0.0),
                path_mm=path_mm,
                markers_px_true=exact,
                positioner=readout,
                start_transform=start,
            )
        )
        seeds_px.append(project_points(points_mm=seed_mm[None], geometry=geometry, transform=transform)[0])
    truth = {"mra": mra, "tree": tree, "vessel_mask_true": mask, "views": views, "markers_mm": markers}
    drawn = {
        "noise_sigma": sigma,
        "storage": storage,
        "tilt_deg": tilt,
        "patient_rotation_deg": rotation_deg,
        "polarity": polarity,
    }
    blobs_mm = np.array([to_lps(c[None])[0] for c, _ in blobs]).reshape(-1, 3)
    return RealisticCase(**truth, mra_seed_mm=seed_mm, dsa_seed_px=seeds_px, blobs_mm=blobs_mm, **drawn)


def small_realistic_case(
    *, rng: np.random.Generator, n_views: int = 2, noise: bool = True, polarity: str = "dark"
) -> RealisticCase:
    """A fast case for unit tests: 80×80×48 MRA at 1.2×1.2×1.6 mm and 256×256 DSA at twice the pixel
    size (the default's fields of view)."""
    return realistic_case(
        rng=rng,
        shape=(80, 80, 48),
        spacing_mm=(1.2, 1.2, 1.6),
        n_views=n_views,
        dsa_shape=(256, 256),
        dsa_grid_mm=0.6,
        noise=noise,
        polarity=polarity,
        pixel_scale=2.0,
    )
