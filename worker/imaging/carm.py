"""C-arm geometry: intrinsics K, projection K·[R|t], pixel rays, re-projection distance, rigid poses.

Frames and units (docs/api.md, "C-arm geometry"):

- MRA physical space: LPS patient, mm.
- C-arm frame of one view: origin at the X-ray source, +z from the source through the principal
  point, +x along increasing detector column ``u``, +y along increasing row ``v``; mm. The
  detector plane is z = SID.
- Pixel ``(u, v)``: 0-based, centres at integers, ``u`` the column, ``v`` the row; it sits at the
  detector point ``((u - cu)·du, (v - cv)·dv, SID)``.

A ``transform`` is a 4×4 rigid matrix mapping MRA LPS mm to one view's C-arm frame (mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CArmGeometry:
    """Intrinsics of one DSA view.

    ``source_detector_mm``: SID, source to detector plane (mm). ``pixel_spacing_mm``: ``(du, dv)``,
    column then row spacing on the detector (mm per pixel; note DICOM stores ``[dv, du]``).
    ``principal_point_px``: ``(cu, cv)`` in pixels. ``shape``: ``(H, W)``, rows then columns of the
    DSA image (pixels).
    """

    source_detector_mm: float
    pixel_spacing_mm: tuple[float, float]
    principal_point_px: tuple[float, float]
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        if not np.isfinite(self.source_detector_mm) or self.source_detector_mm <= 0:
            msg = f"source_detector_mm must be a positive finite number, got {self.source_detector_mm}"
            raise ValueError(msg)
        spacing = tuple(float(s) for s in self.pixel_spacing_mm)
        if len(spacing) != 2 or not all(np.isfinite(s) and s > 0 for s in spacing):
            msg = f"pixel_spacing_mm must be two positive numbers (du, dv), got {self.pixel_spacing_mm}"
            raise ValueError(msg)
        centre = tuple(float(c) for c in self.principal_point_px)
        if len(centre) != 2 or not all(np.isfinite(c) for c in centre):
            msg = f"principal_point_px must be two finite numbers (cu, cv), got {self.principal_point_px}"
            raise ValueError(msg)
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 2 or min(shape) < 1:
            msg = f"shape must be two positive integers (rows H, cols W), got {self.shape}"
            raise ValueError(msg)
        object.__setattr__(self, "source_detector_mm", float(self.source_detector_mm))
        object.__setattr__(self, "pixel_spacing_mm", spacing)
        object.__setattr__(self, "principal_point_px", centre)
        object.__setattr__(self, "shape", shape)

    def intrinsics(self) -> np.ndarray:
        """K = [[SID/du, 0, cu], [0, SID/dv, cv], [0, 0, 1]] (pixels per unit of x/z, y/z)."""
        du, dv = self.pixel_spacing_mm
        cu, cv = self.principal_point_px
        sid = self.source_detector_mm
        return np.array([[sid / du, 0.0, cu], [0.0, sid / dv, cv], [0.0, 0.0, 1.0]])


def make_geometry(
    *,
    source_detector_mm: float,
    pixel_spacing_mm: tuple[float, float],
    shape: tuple[int, int],
    principal_point_px: tuple[float, float] | None = None,
) -> CArmGeometry:
    """A :class:`CArmGeometry` whose principal point defaults to the image centre ((W−1)/2, (H−1)/2) px."""
    if principal_point_px is None:
        rows, cols = shape
        principal_point_px = ((cols - 1) / 2.0, (rows - 1) / 2.0)
    return CArmGeometry(
        source_detector_mm=source_detector_mm,
        pixel_spacing_mm=tuple(pixel_spacing_mm),
        principal_point_px=tuple(principal_point_px),
        shape=tuple(shape),
    )


def _as_transform(transform: np.ndarray) -> np.ndarray:
    matrix = np.asarray(transform, dtype=np.float64)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        msg = f"transform must be a finite 4x4 matrix, got shape {matrix.shape}"
        raise ValueError(msg)
    return matrix


def _as_points(points: np.ndarray, columns: int, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != columns:
        msg = f"{name} must have shape (n, {columns}), got {array.shape}"
        raise ValueError(msg)
    return array


def projection_matrix(*, geometry: CArmGeometry, transform: np.ndarray) -> np.ndarray:
    """3×4 P = K·[R | t]: MRA LPS mm (homogeneous) to pixel coordinates (homogeneous)."""
    return geometry.intrinsics() @ _as_transform(transform)[:3, :]


def to_carm(*, points_mm: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Map (n, 3) MRA LPS mm points into the C-arm frame (mm) with ``transform``."""
    matrix = _as_transform(transform)
    points = _as_points(points_mm, 3, "points_mm")
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def project_points(*, points_mm: np.ndarray, geometry: CArmGeometry, transform: np.ndarray) -> np.ndarray:
    """Project (n, 3) MRA LPS mm points to (n, 2) pixels ``[u, v]``.

    Points at or behind the source plane (C-arm z ≤ 0) have no projection and come back as NaN.
    """
    carm = to_carm(points_mm=points_mm, transform=transform)
    du, dv = geometry.pixel_spacing_mm
    cu, cv = geometry.principal_point_px
    sid = geometry.source_detector_mm
    z = carm[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = np.column_stack((cu + sid * carm[:, 0] / (z * du), cv + sid * carm[:, 1] / (z * dv)))
    pixels[z <= 0] = np.nan
    return pixels


def detector_points(*, pixels: np.ndarray, geometry: CArmGeometry) -> np.ndarray:
    """(n, 2) pixels ``[u, v]`` to (n, 3) detector points ``((u−cu)·du, (v−cv)·dv, SID)`` in the C-arm frame (mm)."""
    pix = _as_points(pixels, 2, "pixels")
    du, dv = geometry.pixel_spacing_mm
    cu, cv = geometry.principal_point_px
    return np.column_stack(
        ((pix[:, 0] - cu) * du, (pix[:, 1] - cv) * dv, np.full(len(pix), geometry.source_detector_mm))
    )


def pixel_rays(*, pixels: np.ndarray, geometry: CArmGeometry) -> np.ndarray:
    """(n, 3) unit directions, in the C-arm frame, of the rays from the source through pixels ``[u, v]``."""
    points = detector_points(pixels=pixels, geometry=geometry)
    return points / np.linalg.norm(points, axis=1, keepdims=True)


def reprojection_distances(
    *, points_mm: np.ndarray, pixels: np.ndarray, geometry: CArmGeometry, transform: np.ndarray
) -> np.ndarray:
    """(n,) re-projection distances (mm): marker ``points_mm[i]`` (MRA LPS) mapped by ``transform``
    to the C-arm frame, to the ray from the source through its detector pixel ``pixels[i]``.

    The distance is to the full line through the source (a point behind the source is measured to
    the backward extension), following the seed paper's Fig. 4.
    """
    carm = to_carm(points_mm=points_mm, transform=transform)
    rays = pixel_rays(pixels=pixels, geometry=geometry)
    if len(carm) != len(rays):
        msg = f"points_mm and pixels must have the same length, got {len(carm)} and {len(rays)}"
        raise ValueError(msg)
    along = np.sum(carm * rays, axis=1, keepdims=True)
    return np.linalg.norm(carm - along * rays, axis=1)


def rotation_xyz(*, angles_deg: np.ndarray) -> np.ndarray:
    """3×3 rotation Rz(ψ)·Ry(φ)·Rx(θ) for ``angles_deg = (θ, φ, ψ)`` (degrees, right-handed about
    the C-arm x, y, z axes; x applied first)."""
    theta, phi, psi = np.deg2rad(np.asarray(angles_deg, dtype=np.float64))
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(phi), np.sin(phi)
    cs, ss = np.cos(psi), np.sin(psi)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cs, -ss, 0.0], [ss, cs, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def rigid_matrix(*, params: np.ndarray, center: np.ndarray) -> np.ndarray:
    """4×4 rigid motion of the C-arm frame from ``params = (tx, ty, tz, θ, φ, ψ)`` (mm, degrees).

    The rotation Rz(ψ)·Ry(φ)·Rx(θ) about the C-arm x, y, z axes passes through ``center`` (C-arm
    mm, e.g. the MRA volume centre mapped into the C-arm frame); the translation (tx, ty, tz) is
    applied after it: ``p' = R·(p − c) + c + t``. A pose is ``rigid_matrix(params) @ transform0``;
    this is the optimiser's parametrisation and that of the Table 1 perturbations.
    """
    values = np.asarray(params, dtype=np.float64).reshape(-1)
    centre = np.asarray(center, dtype=np.float64).reshape(-1)
    if values.shape != (6,) or not np.all(np.isfinite(values)):
        msg = f"params must be 6 finite numbers (tx, ty, tz mm, θ, φ, ψ deg), got {params}"
        raise ValueError(msg)
    if centre.shape != (3,):
        msg = f"center must be 3 numbers (C-arm mm), got {center}"
        raise ValueError(msg)
    rotation = rotation_xyz(angles_deg=values[3:])
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = centre - rotation @ centre + values[:3]
    return matrix


def invert_rigid(transform: np.ndarray) -> np.ndarray:
    """Inverse of a 4×4 rigid matrix (Rᵀ, −Rᵀ·t)."""
    matrix = _as_transform(transform)
    inverse = np.eye(4)
    inverse[:3, :3] = matrix[:3, :3].T
    inverse[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return inverse


def view_direction_in_volume(transform: np.ndarray) -> np.ndarray:
    """(3,) the C-arm +z axis (source → detector) expressed in MRA LPS: Rᵀ·e_z."""
    return _as_transform(transform)[2, :3].copy()


def pose_from_positioner(
    *,
    primary_deg: float,
    secondary_deg: float,
    source_patient_mm: float,
    isocenter_lps: np.ndarray,
) -> np.ndarray:
    """4×4 MRA LPS → C-arm transform from the DICOM positioner angles of a supine, head-first patient.

    Convention (DICOM C.8.7.5, angles give the detector position): primary angle (0018,1510) in the
    transverse plane, 0° with the detector anterior (beam posterior → anterior, C-arm +z = LPS
    (0, −1, 0)), +90° LAO (detector at the patient's left), −90° RAO; secondary angle (0018,1511)
    tilts toward the head, +90° cranial, −90° caudal. So +z = (cos β·sin α, −cos β·cos α, sin β).
    At 0°/0° rows (+y) run toward the feet (LPS (0, 0, −1)) and, for a right-handed frame whose +z
    points at the detector, columns (+x) run toward the patient's right (LPS (−1, 0, 0)): the
    image as seen from the source. The DICOM tags do not fix the detector read-out direction, so
    this in-plane choice is ours; registration refines it. The source sits ``source_patient_mm``
    (DistanceSourceToPatient, mm) from ``isocenter_lps`` (LPS mm) along −z.
    """
    if not np.isfinite(source_patient_mm) or source_patient_mm <= 0:
        msg = f"source_patient_mm must be a positive finite number, got {source_patient_mm}"
        raise ValueError(msg)
    iso = np.asarray(isocenter_lps, dtype=np.float64).reshape(-1)
    if iso.shape != (3,):
        msg = f"isocenter_lps must be 3 numbers (LPS mm), got {isocenter_lps}"
        raise ValueError(msg)
    alpha, beta = np.deg2rad(float(primary_deg)), np.deg2rad(float(secondary_deg))
    axes_ap = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]]).T  # columns x, y, z in LPS
    about_s = np.array([[np.cos(alpha), -np.sin(alpha), 0.0], [np.sin(alpha), np.cos(alpha), 0.0], [0.0, 0.0, 1.0]])
    lateral = about_s @ axes_ap[:, 0]
    cross = np.array([[0.0, -lateral[2], lateral[1]], [lateral[2], 0.0, -lateral[0]], [-lateral[1], lateral[0], 0.0]])
    tilt = np.eye(3) + np.sin(beta) * cross + (1.0 - np.cos(beta)) * cross @ cross  # Rodrigues about `lateral`
    axes = tilt @ about_s @ axes_ap  # columns: C-arm x, y, z in LPS
    source = iso - source_patient_mm * axes[:, 2]
    transform = np.eye(4)
    transform[:3, :3] = axes.T
    transform[:3, 3] = -axes.T @ source
    return transform
