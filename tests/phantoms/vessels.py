"""Vessel-tree phantom with known truth: a TOF-like MRA, simulated DSA views, markers and seeds.

Everything is drawn from the ``rng`` handed in, so a case is reproducible from its seed.

- Tree: tapering tubes (radius 3 → 0.7 mm), bifurcations (Murray-like radii), tortuous
  centrelines (a persistent random walk), all inside the MRA field of view (LPS mm).
- MRA (TOF-like): air outside an ellipsoidal head, brain tissue with a smooth multiplicative
  inhomogeneity, a bright skin/fat shell and bright fat-like blobs that are not vessels, vessels
  brighter than everything (larger vessels brighter), Rician-like noise; partial volume at edges.
- DSA views: perspective line integrals (contract geometry) through a finer voxelisation of the
  tube model, I = B·exp(−μ·L) with a smooth background B and Gaussian noise: vessels are DARK, as
  in a subtracted angiogram.
- Markers: points spread through the volume with their exact projections in every view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk
from scipy import ndimage
from scipy.spatial import cKDTree

from worker.imaging.carm import CArmGeometry, make_geometry, pose_from_positioner, project_points, rigid_matrix
from worker.pipelines.dsa_mra.projection import ray_cast
from worker.pipelines.dsa_mra.vessel_model import VesselModel

MAX_RADIUS_MM = 3.0
MIN_RADIUS_MM = 0.7
DSA_ATTENUATION_PER_MM = 0.15  # contrast-filled blood: a 6 mm chord darkens the background to 41 %


@dataclass(frozen=True)
class Branch:
    """One tube of the tree: centreline samples (m, 3) LPS mm, radii (m,) mm, parent branch index (−1 for the root)."""

    points_mm: np.ndarray
    radii_mm: np.ndarray
    parent: int


@dataclass(frozen=True)
class PhantomView:
    """One simulated DSA view: ``dsa`` (H, W) float (vessels dark), its geometry, the true MRA→C-arm
    transform, the true vessel shadow (pixels whose ray crosses the tree) and the markers' exact pixels."""

    dsa: np.ndarray
    geometry: CArmGeometry
    transform_true: np.ndarray
    vessel_mask_true: np.ndarray
    markers_px: np.ndarray


@dataclass(frozen=True)
class VesselCase:
    """A full phantom case. ``vessel_mask_true`` is a uint8 image on the MRA grid (1 inside a tube);
    ``polarity`` says how vessels look in the DSA ("dark": darker than the background)."""

    mra: sitk.Image
    tree: list[Branch]
    vessel_mask_true: sitk.Image
    views: list[PhantomView]
    markers_mm: np.ndarray
    mra_seed_mm: np.ndarray
    dsa_seed_px: list[np.ndarray]
    polarity: str = "dark"

    @property
    def volume_centre_mm(self) -> np.ndarray:
        """(3,) LPS mm centre of the MRA grid."""
        size = np.array(self.mra.GetSize())
        return np.array(self.mra.TransformContinuousIndexToPhysicalPoint(((size - 1) / 2.0).tolist()))


def _room(position: np.ndarray, direction: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance (mm) from ``position`` along unit ``direction`` to the faces of the box [lo, hi]."""
    with np.errstate(divide="ignore"):
        exits = np.where(direction > 0, (hi - position) / direction, (lo - position) / direction)
    return float(np.min(np.where(np.abs(direction) > 1e-9, exits, np.inf)))


def _grow_tree(rng: np.random.Generator, lower: np.ndarray, upper: np.ndarray) -> list[Branch]:
    """Random tree inside the LPS box [lower, upper] (mm), a margin of 6 mm kept from its faces."""
    margin = 6.0
    lo, hi = lower + margin, upper - margin
    centre = 0.5 * (lower + upper)
    axis = int(rng.integers(0, 3))
    start = centre + rng.uniform(-0.25, 0.25, 3) * (hi - lo)
    start[axis] = lo[axis] + 2.0
    heading = centre - start + rng.normal(0, 0.15, 3) * (hi - lo)
    branches: list[Branch] = []
    pending = [(start, heading / np.linalg.norm(heading), MAX_RADIUS_MM, -1, 0)]
    step = 0.5  # mm between centreline samples (≪ the smallest radius, so spheres make smooth tubes)
    while pending and len(branches) < 15:
        origin, direction, radius, parent, depth = pending.pop(0)
        length = rng.uniform(45.0, 70.0) if depth == 0 else rng.uniform(25.0, 50.0)
        end_radius = max(MIN_RADIUS_MM, radius * rng.uniform(0.8, 0.92))
        points, radii = [origin.copy()], [radius]
        position, heading, bend = origin.copy(), direction.copy(), np.zeros(3)
        for k in range(1, int(length / step) + 1):
            bend = 0.85 * bend + rng.normal(0, 0.01, 3)  # persistent curvature: tortuosity
            pull = (centre - position) / np.linalg.norm(upper - lower) * 0.05  # stay in the box
            heading = heading + bend + pull
            heading /= np.linalg.norm(heading)
            position = position + step * heading
            if np.any(position < lo) or np.any(position > hi):
                break
            points.append(position.copy())
            radii.append(radius + (end_radius - radius) * k * step / length)
        if len(points) < 8:
            continue
        index = len(branches)
        branches.append(Branch(np.array(points), np.array(radii), parent))
        if radii[-1] > MIN_RADIUS_MM * 1.15 and depth < 4:
            tangent = points[-1] - points[-4]
            tangent /= np.linalg.norm(tangent)
            major = rng.uniform(0.7, 0.9)  # Murray's law r0³ = r1³ + r2³
            angles = np.deg2rad(rng.uniform(20.0, 45.0, 2))
            best_room, children = -1.0, []
            for _ in range(12):  # the bifurcation plane that leaves both children the most room
                normal = np.cross(tangent, rng.normal(size=3))
                normal /= np.linalg.norm(normal)
                trial = [
                    np.cos(a) * tangent + sign * np.sin(a) * normal for a, sign in zip(angles, (1.0, -1.0), strict=True)
                ]
                room = min(_room(points[-1], d, lo, hi) for d in trial)
                if room > best_room:
                    best_room, children = room, trial
            for child, fraction in zip(children, (major, (1.0 - major**3) ** (1.0 / 3.0)), strict=True):
                child_radius = max(MIN_RADIUS_MM, radii[-1] * fraction)
                pending.append((points[-1], child, child_radius, index, depth + 1))
    return branches


def _tube_field(tree: list[Branch], image: sitk.Image) -> np.ndarray:
    """(nz, ny, nx) float32 signed distance (mm) to the union of the tree's spheres (negative inside), capped at +4 mm."""
    size = np.array(image.GetSize())
    spacing = np.array(image.GetSpacing())
    origin = np.array(image.GetOrigin())
    field = np.full(size[::-1], 4.0, dtype=np.float32)
    for branch in tree:
        for centre, radius in zip(branch.points_mm, branch.radii_mm, strict=True):
            reach = radius + 2.0 * spacing.max()
            lo = np.maximum(np.floor((centre - reach - origin) / spacing).astype(int), 0)
            hi = np.minimum(np.ceil((centre + reach - origin) / spacing).astype(int) + 1, size)
            if np.any(hi <= lo):
                continue
            axes = [origin[a] + spacing[a] * np.arange(lo[a], hi[a]) - centre[a] for a in range(3)]
            zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
            distance = np.sqrt(xx**2 + yy**2 + zz**2) - radius
            block = field[lo[2] : hi[2], lo[1] : hi[1], lo[0] : hi[0]]
            np.minimum(block, distance, out=block)
    return field


def _smooth_field(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    """Zero-mean, unit-range low-frequency random field of ``shape``."""
    noise = ndimage.gaussian_filter(rng.normal(size=shape), sigma)
    return noise / (np.abs(noise).max() + 1e-12)


def _mra_image(
    rng: np.random.Generator, tree: list[Branch], grid: sitk.Image, noise: bool
) -> tuple[sitk.Image, sitk.Image]:
    spacing = np.array(grid.GetSpacing())
    field = _tube_field(tree, grid)
    occupancy = np.clip(0.5 - field / spacing.min(), 0.0, 1.0)
    shape = field.shape
    zz, yy, xx = np.meshgrid(*[np.linspace(-1, 1, n) for n in shape], indexing="ij")
    head = (xx / 0.97) ** 2 + (yy / 0.97) ** 2 + (zz / 1.15) ** 2
    tissue = 100.0 * (1.0 + 0.2 * _smooth_field(rng, shape, 12.0))
    image = np.where(head < 1.0, tissue, 8.0)
    image = np.where((head >= 0.88) & (head < 1.0), 200.0, image)  # skin and subcutaneous fat
    for _ in range(int(rng.integers(3, 6))):  # fat-like bright blobs that are not vessels
        centre = rng.uniform(-0.6, 0.6, 3)
        radii = rng.uniform(0.04, 0.09, 3)
        blob = (
            ((zz - centre[0]) / radii[0]) ** 2 + ((yy - centre[1]) / radii[1]) ** 2 + ((xx - centre[2]) / radii[2]) ** 2
        )
        image = np.where(blob < 1.0, rng.uniform(200.0, 250.0), image)
    radius_map = _nearest_radius(tree, grid, occupancy > 0)
    vessel_level = 260.0 + 50.0 * radius_map / MAX_RADIUS_MM  # inflow: larger vessels brighter
    image = image * (1.0 - occupancy) + vessel_level * occupancy
    if noise:
        real = image + rng.normal(0.0, 12.0, shape)
        imag = rng.normal(0.0, 12.0, shape)
        image = np.sqrt(real**2 + imag**2)  # magnitude image: Rician noise
    mra = sitk.GetImageFromArray(image.astype(np.float32))
    mra.CopyInformation(grid)
    mask = sitk.GetImageFromArray((field <= 0.0).astype(np.uint8))
    mask.CopyInformation(grid)
    return mra, mask


def _nearest_radius(tree: list[Branch], grid: sitk.Image, where: np.ndarray) -> np.ndarray:
    """Radius (mm) of the nearest centreline sample at every voxel of ``where`` (0 elsewhere)."""
    centres = np.concatenate([b.points_mm for b in tree])
    radii = np.concatenate([b.radii_mm for b in tree])
    idx = np.argwhere(where)[:, ::-1]  # (x, y, z) indices
    points = np.array(grid.GetOrigin()) + idx * np.array(grid.GetSpacing())
    out = np.zeros(where.shape)
    if len(points):
        _, nearest = cKDTree(centres).query(points)
        out[where] = radii[nearest]
    return out


def _view_pose(rng: np.random.Generator, index: int, centre: np.ndarray, sod_mm: float) -> np.ndarray:
    """View 0 near AP, view 1 near lateral, further views in between; a few degrees of random roll."""
    primary = [rng.uniform(-25, 25), rng.uniform(70, 95), rng.uniform(30, 55)][index % 3]
    secondary = rng.uniform(-20, 20)
    pose = pose_from_positioner(
        primary_deg=primary,
        secondary_deg=secondary,
        source_patient_mm=sod_mm,
        isocenter_lps=centre + rng.normal(0, 4, 3),
    )
    roll = rigid_matrix(
        params=np.r_[rng.normal(0, 3, 2), 0.0, 0.0, 0.0, rng.uniform(-10, 10)], center=[0.0, 0.0, sod_mm]
    )
    return roll @ pose


def vessel_case(
    *,
    rng: np.random.Generator,
    shape: tuple[int, int, int] = (128, 128, 96),
    spacing_mm: tuple[float, float, float] = (0.8, 0.8, 0.8),
    n_views: int = 1,
    dsa_shape: tuple[int, int] = (512, 512),
    sid_mm: float = 1000.0,
    pixel_mm: float = 0.3,
    sod_mm: float = 750.0,
    n_markers: int = 8,
    noise: bool = True,
    dsa_grid_mm: float = 0.4,
) -> VesselCase:
    """Build a random case.

    ``shape`` is the MRA size in ITK order (x, y, z voxels); ``spacing_mm`` likewise. The MRA
    grid is axis-aligned with LPS, centred near LPS (5, −10, 20) mm so that no code can assume
    the origin is the centre. ``dsa_shape`` is (H, W) pixels, ``pixel_mm`` the detector pixel
    spacing (du = dv), ``sod_mm`` the source–isocentre distance (magnification ≈ SID/SOD).
    ``noise=False`` gives noise-free MRA and DSA. ``dsa_grid_mm`` is the voxel size of the fine
    tube voxelisation the DSA line integrals are cast through.
    """
    if n_views < 1:
        msg = f"n_views must be >= 1, got {n_views}"
        raise ValueError(msg)
    size = np.array(shape, dtype=int)
    spacing = np.array(spacing_mm, dtype=np.float64)
    centre = np.array([5.0, -10.0, 20.0])
    origin = centre - (size - 1) / 2.0 * spacing
    grid = sitk.Image([int(n) for n in size], sitk.sitkFloat32)
    grid.SetSpacing(spacing.tolist())
    grid.SetOrigin(origin.tolist())
    upper = origin + (size - 1) * spacing
    tree = _grow_tree(rng, origin, upper)
    mra, mask = _mra_image(rng, tree, grid, noise)

    fine_size = np.ceil((size - 1) * spacing / dsa_grid_mm).astype(int) + 1
    fine = sitk.Image([int(n) for n in fine_size], sitk.sitkFloat32)
    fine.SetSpacing([dsa_grid_mm] * 3)
    fine.SetOrigin(origin.tolist())
    occupancy = np.clip(0.5 - _tube_field(tree, fine) / dsa_grid_mm, 0.0, 1.0).astype(np.float32)
    tube = sitk.GetImageFromArray(occupancy)
    tube.CopyInformation(fine)

    markers = centre + rng.uniform(-0.4, 0.4, (n_markers, 3)) * (size - 1) * spacing
    root = tree[0]
    seed_mm = root.points_mm[min(len(root.points_mm) - 1, 20)]
    views: list[PhantomView] = []
    seeds_px: list[np.ndarray] = []
    for index in range(n_views):
        geometry = make_geometry(source_detector_mm=sid_mm, pixel_spacing_mm=(pixel_mm, pixel_mm), shape=dsa_shape)
        transform = _view_pose(rng, index, centre, sod_mm)
        path_mm, _ = ray_cast(volume=tube, geometry=geometry, transform=transform, step_mm=dsa_grid_mm / 2.0)
        background = 0.8 * (1.0 + 0.06 * _smooth_field(rng, dsa_shape, 40.0))
        dsa = background * np.exp(-DSA_ATTENUATION_PER_MM * path_mm)
        if noise:
            dsa = dsa + rng.normal(0.0, 0.015, dsa_shape)
        views.append(
            PhantomView(
                dsa=dsa,
                geometry=geometry,
                transform_true=transform,
                vessel_mask_true=path_mm > 0.25 * dsa_grid_mm,
                markers_px=project_points(points_mm=markers, geometry=geometry, transform=transform),
            )
        )
        seeds_px.append(project_points(points_mm=seed_mm[None], geometry=geometry, transform=transform)[0])
    return VesselCase(
        mra=mra,
        tree=tree,
        vessel_mask_true=mask,
        views=views,
        markers_mm=markers,
        mra_seed_mm=seed_mm,
        dsa_seed_px=seeds_px,
    )


def true_vessel_model(case: VesselCase) -> VesselModel:
    """The phantom's true vessel voxels as a :class:`VesselModel` (membership 1), for tests and benchmarks."""
    array = sitk.GetArrayViewFromImage(case.vessel_mask_true)
    index = np.argwhere(array > 0)[:, ::-1].astype(np.float64)  # (x, y, z)
    direction = np.array(case.mra.GetDirection()).reshape(3, 3)
    points = np.array(case.mra.GetOrigin()) + (index * np.array(case.mra.GetSpacing())) @ direction.T
    return VesselModel(
        points_mm=points, voxel_size_mm=np.array(case.mra.GetSpacing()), membership=np.ones(len(points), np.float32)
    )


def small_vessel_case(*, rng: np.random.Generator, n_views: int = 1, noise: bool = True) -> VesselCase:
    """A fast case for unit tests: 64×64×48 MRA at 1.2 mm, 256×256 DSA at 0.6 mm (same field of view as the default)."""
    return vessel_case(
        rng=rng,
        shape=(64, 64, 48),
        spacing_mm=(1.2, 1.2, 1.2),
        n_views=n_views,
        dsa_shape=(256, 256),
        pixel_mm=0.6,
        dsa_grid_mm=0.6,
        noise=noise,
    )
