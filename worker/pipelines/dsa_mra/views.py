"""DSA views ready for segmentation (stage ``geometry``): the frame, the C-arm intrinsics, the initial pose.

- *Frame of a multi-frame DSA*: ``params.frame`` or the frame of maximum opacification — the frame
  whose vessel-positive image (negated for dark vessels) has the largest 99.5th percentile above
  its median, i.e. the most contrast-filled vessel pixels above the background.
- *Intrinsics*: ``params.geometry[k]`` or the DICOM tags DistanceSourceToDetector (0018,1110) and
  ImagerPixelSpacing (0018,1164) (``worker.imaging.carm.make_geometry``: pixels, mm).
- *Initial pose* (MRA LPS mm → the view's C-arm frame, mm): ``params.initial_transform[k]`` or
  :func:`carm.pose_from_positioner` from the DICOM positioner angles and DistanceSourceToPatient,
  the isocentre at the MRA volume centre. With several views, view k's pose relative to view 0 is
  ``initial_k · initial_0⁻¹``: the registration's joint stage keeps it, the per-view refinement
  corrects it (``view_refinement``).

Missing geometry is a ``PipelineError`` naming the DICOM tags and the parameter to give instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from worker.imaging.carm import CArmGeometry, make_geometry, pose_from_positioner
from worker.pipelines.base import PipelineInput
from worker.pipelines.dsa_mra.mip import VoxelGrid
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.region_growing import vessel_positive
from worker.pipelines.errors import PipelineError

OPACIFICATION_PERCENTILE = 99.5


@dataclass(frozen=True)
class DsaView:
    """One DSA view ready for segmentation: the chosen frame (H, W) float, its geometry, initial pose."""

    image: np.ndarray
    frame: int
    geometry: CArmGeometry
    initial_transform: np.ndarray


def _check_count(name: str, value: list | None, n_views: int) -> None:
    if value is not None and len(value) != n_views:
        detail = f"{name} needs one entry per DSA view ({n_views}), got {len(value)}"
        raise PipelineError("invalid-parameter", detail, field=name)


def opacified_frame(*, frames: np.ndarray, polarity: str) -> int:
    """Index of the frame (``frames``: (n, H, W)) with the most vessel contrast: the largest
    99.5th percentile of the vessel-positive frame above its median."""
    scores = []
    for frame in frames:
        positive = vessel_positive(image=frame, polarity=polarity)
        scores.append(float(np.percentile(positive, OPACIFICATION_PERCENTILE) - np.median(positive)))
    return int(np.argmax(scores))


def _dsa_frame(dsa: PipelineInput, index: int, params: DsaMraParams) -> tuple[np.ndarray, int]:
    array = sitk.GetArrayFromImage(dsa.image).astype(np.float64)
    if array.ndim == 2:
        return array, 0
    if array.ndim != 3 or (dsa.meta.number_of_frames <= 1 and array.shape[0] != 1):
        detail = f"DSA view {index} must be a 2D image or a multi-frame stack, got an image of shape {array.shape}"
        raise PipelineError("invalid-input", detail, field=f"inputs.dsa[{index}]")
    requested = params.frame[index] if isinstance(params.frame, list) else params.frame
    if requested is None:
        chosen = opacified_frame(frames=array, polarity=params.dsa_polarity)
        return array[chosen], chosen
    if requested >= array.shape[0]:
        detail = f"frame {requested} does not exist: DSA view {index} has {array.shape[0]} frames"
        raise PipelineError("invalid-parameter", detail, field="params.frame")
    return array[requested], int(requested)


def _geometry(dsa: PipelineInput, index: int, shape: tuple[int, int], params: DsaMraParams) -> CArmGeometry:
    if params.geometry is not None:
        given = params.geometry[index]
        return make_geometry(
            source_detector_mm=given.source_detector_mm,
            pixel_spacing_mm=given.pixel_spacing_mm,
            shape=shape,
            principal_point_px=given.principal_point_px,
        )
    tags = dsa.meta.carm
    missing = []
    if tags is None or tags.source_detector_mm is None:
        missing.append("DistanceSourceToDetector (0018,1110)")
    if tags is None or tags.imager_pixel_spacing is None:
        missing.append("ImagerPixelSpacing (0018,1164)")
    if missing:
        detail = f"DSA view {index} lacks {' and '.join(missing)}: give params.geometry[{index}]"
        raise PipelineError("missing-geometry", detail, field="params.geometry")
    dv, du = tags.imager_pixel_spacing
    try:
        return make_geometry(source_detector_mm=tags.source_detector_mm, pixel_spacing_mm=(du, dv), shape=shape)
    except ValueError as error:
        detail = f"DSA view {index} has unusable geometry tags ({error}): give params.geometry[{index}]"
        raise PipelineError("missing-geometry", detail, field="params.geometry") from error


def _initial_pose(dsa: PipelineInput, index: int, grid: VoxelGrid, params: DsaMraParams) -> np.ndarray:
    if params.initial_transform is not None:
        return np.asarray(params.initial_transform[index], dtype=np.float64)
    tags = dsa.meta.carm
    needed = {
        "PositionerPrimaryAngle (0018,1510)": None if tags is None else tags.primary_angle_deg,
        "PositionerSecondaryAngle (0018,1511)": None if tags is None else tags.secondary_angle_deg,
        "DistanceSourceToPatient (0018,1111)": None if tags is None else tags.source_patient_mm,
    }
    missing = [name for name, value in needed.items() if value is None]
    if missing:
        detail = f"DSA view {index} lacks {', '.join(missing)} for the initial pose: give params.initial_transform"
        raise PipelineError("missing-geometry", detail, field="params.initial_transform")
    try:
        return pose_from_positioner(
            primary_deg=tags.primary_angle_deg,
            secondary_deg=tags.secondary_angle_deg,
            source_patient_mm=tags.source_patient_mm,
            isocenter_lps=grid.center_lps(),
        )
    except ValueError as error:
        detail = f"DSA view {index} has unusable positioner tags ({error}): give params.initial_transform"
        raise PipelineError("missing-geometry", detail, field="params.initial_transform") from error


def prepare_views(*, dsa: list[PipelineInput], grid: VoxelGrid, params: DsaMraParams) -> list[DsaView]:
    """Frames, geometries and initial poses of every DSA view (``PipelineError`` on missing geometry)."""
    n_views = len(dsa)
    for name in ("geometry", "initial_transform", "dsa_seed"):
        _check_count(f"params.{name}", getattr(params, name), n_views)
    if isinstance(params.frame, list):
        _check_count("params.frame", params.frame, n_views)
    if params.markers is not None:
        _check_count("params.markers.dsa_px", params.markers.dsa_px, n_views)
    if params.evaluation is not None and params.markers is None:
        detail = "evaluation measures marker re-projection distances: give params.markers"
        raise PipelineError("invalid-parameter", detail, field="params.evaluation")
    if params.navigation is not None and params.navigation.match_px is not None and n_views < 2:
        detail = f"navigation.match_px pairs view 0 with view 1, but there is {n_views} DSA view"
        raise PipelineError("invalid-parameter", detail, field="params.navigation.match_px")
    views = []
    for index, item in enumerate(dsa):
        image, frame = _dsa_frame(item, index, params)
        geometry = _geometry(item, index, image.shape, params)
        views.append(
            DsaView(
                image=image, frame=frame, geometry=geometry, initial_transform=_initial_pose(item, index, grid, params)
            )
        )
    return views


def object_pixel_mm(view: DsaView, grid: VoxelGrid) -> float:
    """Detector pixel size at the MRA volume centre's depth (mm): du · z / SID."""
    depth = float(view.initial_transform[2, :3] @ grid.center_lps() + view.initial_transform[2, 3])
    if depth <= 0:
        detail = f"the MRA volume centre is behind the X-ray source (depth {depth:.1f} mm) in the initial pose"
        raise PipelineError("invalid-parameter", detail, field="params.initial_transform")
    return view.geometry.pixel_spacing_mm[0] * depth / view.geometry.source_detector_mm
