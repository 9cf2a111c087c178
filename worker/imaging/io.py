"""Image input/output: DICOM and NIfTI to ``SimpleITK.Image`` in ITK/LPS, geometry kept together.

INTERFACE (fixed; the implementation below is filled in by the io work):

- ``ImageMeta``: what an upload records besides pixels.
- ``ingest(paths, *, limits) -> Ingested``: validate uploaded files (NIfTI, DICOM files of one
  series, or one zip of those), raise ``ImageValidationError`` on anything hostile or malformed.
- ``save_canonical(image, path)`` / ``load_canonical(path)``: the store's lossless copy (.mha).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class CArmTags:
    """Geometry of one X-ray view from DICOM XA/XRF tags (units: mm and degrees).

    ``imager_pixel_spacing`` is ``(dv, du)``: row spacing first, as DICOM (0018,1164) stores it.
    """

    source_detector_mm: float | None = None  # DistanceSourceToDetector (0018,1110)
    source_patient_mm: float | None = None  # DistanceSourceToPatient (0018,1111)
    imager_pixel_spacing: tuple[float, float] | None = None  # (0018,1164) [dv, du]
    primary_angle_deg: float | None = None  # PositionerPrimaryAngle (0018,1510)
    secondary_angle_deg: float | None = None  # PositionerSecondaryAngle (0018,1511)


@dataclass(frozen=True)
class ImageMeta:
    """Upload metadata. ``kind`` is ``"volume"`` (3D) or ``"projection"`` (2D).

    ``size``/``spacing``/``origin`` are in (x, y[, z]) order, mm, LPS as ITK reads them;
    ``direction`` is the row-major direction cosine matrix flattened.
    """

    kind: str
    modality: str
    size: tuple[int, ...]
    spacing: tuple[float, ...]
    origin: tuple[float, ...]
    direction: tuple[float, ...]
    series_instance_uid: str | None = None
    study_instance_uid: str | None = None
    frame_of_reference_uid: str | None = None
    carm: CArmTags | None = None
    number_of_frames: int = 1
    extra: dict[str, Any] = field(default_factory=dict)
