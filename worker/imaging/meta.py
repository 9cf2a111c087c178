"""What an image record keeps besides pixels: ``ImageMeta``, ``CArmTags`` and their JSON row form.

Dependency-free (no SimpleITK, no numpy), so the service, the store and the pipelines share it.
Geometry is in ITK/LPS patient coordinates (mm). Nothing patient-identifying (names, IDs, dates of
birth) is ever part of it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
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


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    return value


def meta_to_json(meta: ImageMeta) -> dict[str, Any]:
    """``meta`` as a JSON-serialisable dict (tuples become lists); inverse of :func:`meta_from_json`."""
    return _jsonable(asdict(meta))


def meta_from_json(d: dict[str, Any]) -> ImageMeta:
    """Rebuild an :class:`ImageMeta` from :func:`meta_to_json` output."""
    fields = dict(d)
    try:
        carm = fields.get("carm")
        if carm is not None:
            spacing = carm.get("imager_pixel_spacing")
            fields["carm"] = CArmTags(**{**carm, "imager_pixel_spacing": tuple(spacing) if spacing else None})
        for key in ("spacing", "origin", "direction"):
            fields[key] = tuple(float(v) for v in fields[key])
        fields["size"] = tuple(int(v) for v in fields["size"])
        return ImageMeta(**fields)
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        msg = f"not an ImageMeta dict, got keys {sorted(d)}"
        raise ValueError(msg) from error
