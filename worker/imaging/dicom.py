"""The DICOM files of one series to an ITK/LPS image: a tomographic volume or one projection.

DICOM geometry is LPS already (ImagePositionPatient, ImageOrientationPatient in mm): nothing is
converted. A volume gets the geometry ITK's ImageSeriesReader gives; a projection keeps detector
pixel geometry and its C-arm tags.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk
from pydicom.dataset import Dataset

from worker.imaging.canonical import Ingested, image_meta
from worker.imaging.dicom_file import (
    MEDIA_DIRECTORY,
    PIXEL_KEYWORDS,
    check_pixel_module,
    code_of,
    count_of,
    decode_frames,
    finite,
    numbers_of,
    read_dataset,
    rescale_of,
    rescaled,
    sop_class_of,
    uid_of,
)
from worker.imaging.errors import ImageValidationError, UploadLimits
from worker.imaging.meta import CArmTags

_PROJECTION_MODALITIES = frozenset({"XA", "RF"})
_ORIENTATION_TOLERANCE = 1e-4  # direction cosines
_SPACING_TOLERANCE = 1e-4  # relative, between the PixelSpacing of two slices
_DUPLICATE_TOLERANCE_MM = 1e-3  # two slice positions closer than this along the normal are one position
_GAP_TOLERANCE = 0.10  # a step deviating more than 10 % from the median step is a gap


@dataclass(frozen=True)
class _Plane:
    """One 2D plane of a tomographic series: a single-frame file or one frame of a multi-frame file.

    ``position`` is ImagePositionPatient (LPS mm, centre of the first transmitted pixel);
    ``orientation`` is ImageOrientationPatient (row cosines, then column cosines);
    ``pixel_spacing`` is PixelSpacing (row spacing, column spacing) in mm.
    """

    file: int
    frame: int
    label: str
    position: np.ndarray
    orientation: tuple[float, ...]
    pixel_spacing: tuple[float, ...] | None
    slice_step: float | None  # SpacingBetweenSlices or SliceThickness (mm), used for a lone plane
    slope: float
    intercept: float



def _frame_item(ds: Dataset, frame: int, sequence: str) -> Dataset | None:
    """First item of functional group ``sequence`` for ``frame``: per-frame first, then shared.

    The caller has checked that there is one per-frame group per frame.
    """
    groups = [ds.PerFrameFunctionalGroupsSequence[frame]]
    shared = ds.get("SharedFunctionalGroupsSequence")
    if shared:
        groups.append(shared[0])
    for group in groups:
        items = group.get(sequence)
        if items:
            return items[0]
    return None


def _slice_step(ds: Dataset | None, *, label: str) -> float | None:
    if ds is None:
        return None
    for keyword in ("SpacingBetweenSlices", "SliceThickness"):
        value = numbers_of(ds, keyword, label=label, count=1)
        if value is not None and value[0] > 0:
            return value[0]
    return None



def _planes_of(ds: Dataset, *, file: int, label: str, frames: int) -> list[_Plane] | None:
    """The tomographic planes of one file, or None when it has no plane geometry (a projection).

    Enhanced multi-frame files give one plane per frame from the per-frame (or shared)
    functional groups; a classic multi-frame file with GridFrameOffsetVector (RT Dose) one
    plane per offset.
    A multi-frame file without either (cine) and a file without ImagePositionPatient and
    ImageOrientationPatient give None.
    """
    if "PerFrameFunctionalGroupsSequence" in ds:
        if len(ds.PerFrameFunctionalGroupsSequence) != frames:
            raise ImageValidationError(
                "bad-geometry",
                f"{label} has {len(ds.PerFrameFunctionalGroupsSequence)} per-frame functional groups "
                f"for {frames} frames",
            )
        planes = []
        for k in range(frames):
            where = f"{label} frame {k + 1}" if frames > 1 else label
            position = _frame_item(ds, k, "PlanePositionSequence")
            orientation = _frame_item(ds, k, "PlaneOrientationSequence")
            if position is None or orientation is None:
                return None
            measures = _frame_item(ds, k, "PixelMeasuresSequence")
            transform = _frame_item(ds, k, "PixelValueTransformationSequence")
            plane = _plane(file, k, where, position, orientation, measures, transform if transform is not None else ds)
            if plane is None:
                return None
            planes.append(plane)
        return planes
    plane = _plane(file, 0, label, ds, ds, ds, ds)
    if frames == 1 or plane is None:
        return None if plane is None else [plane]
    # A classic multi-frame volume (RT Dose) places frame k at GridFrameOffsetVector[k] along the
    # normal. Measuring from the first offset covers both the relative form (first offset 0) and
    # the older absolute form (offsets are z, and ImagePositionPatient sits at the first one).
    offsets = numbers_of(ds, "GridFrameOffsetVector", label=label, count=frames)
    if offsets is None:
        return None
    normal = np.cross(plane.orientation[:3], plane.orientation[3:])
    return [
        replace(plane, frame=k, label=f"{label} frame {k + 1}", position=plane.position + (o - offsets[0]) * normal)
        for k, o in enumerate(offsets)
    ]


def _plane(
    file: int,
    frame: int,
    label: str,
    position: Dataset,
    orientation: Dataset,
    measures: Dataset | None,
    rescale: Dataset,
) -> _Plane | None:
    ipp = numbers_of(position, "ImagePositionPatient", label=label, count=3)
    iop = numbers_of(orientation, "ImageOrientationPatient", label=label, count=6)
    if ipp is None or iop is None:
        return None
    slope, intercept = rescale_of(rescale, label=label)
    return _Plane(
        file=file,
        frame=frame,
        label=label,
        position=np.asarray(ipp),
        orientation=iop,
        pixel_spacing=numbers_of(measures, "PixelSpacing", label=label, count=2) if measures is not None else None,
        slice_step=_slice_step(measures, label=label),
        slope=slope,
        intercept=intercept,
    )



def read_dicom_series(files: list[tuple[Path, str]], *, limits: UploadLimits) -> Ingested:
    """Read the DICOM files of one series: a tomographic volume or one projection file.

    A DICOMDIR among them (the index a CD or a PACS export carries) is skipped.
    """
    read = [(read_dataset(path, label=label), (path, label)) for path, label in files]
    kept = [(ds, file) for ds, file in read if sop_class_of(ds) != MEDIA_DIRECTORY]
    if not kept:
        raise ImageValidationError("empty-upload", "the upload holds only a DICOMDIR index, no images")
    datasets = [ds for ds, _ in kept]
    files = [file for _, file in kept]
    labels = [label for _, label in files]
    series: dict[str, int] = {}
    for ds in datasets:
        uid = uid_of(ds, "SeriesInstanceUID") or ""  # missing and malformed UIDs count as one series
        series[uid] = series.get(uid, 0) + 1
    if len(series) > 1:
        raise ImageValidationError(
            "mixed-series",
            f"the files belong to {len(series)} series; upload one series per image",
            errors=[{"series_instance_uid": uid or None, "files": n} for uid, n in sorted(series.items())],
        )
    shapes = []
    for ds, label in zip(datasets, labels, strict=True):
        check_pixel_module(ds, label=label)
        shapes.append(
            (
                count_of(ds, "NumberOfFrames", label=label, default=1),
                count_of(ds, "Rows", label=label),
                count_of(ds, "Columns", label=label),
            )
        )
    voxels = sum(math.prod(shape) for shape in shapes)
    if voxels > limits.max_voxels:
        raise ImageValidationError(
            "too-large", f"the series holds {voxels} voxels, more than {limits.max_voxels}"
        )
    planes = [
        _planes_of(ds, file=i, label=label, frames=shape[0])
        for i, (ds, label, shape) in enumerate(zip(datasets, labels, shapes, strict=True))
    ]
    modality = code_of(datasets[0], "Modality") or "OT"
    if modality in _PROJECTION_MODALITIES or any(p is None for p in planes):
        if len(datasets) > 1:
            raise ImageValidationError(
                "multiple-projections",
                f"got {len(datasets)} projection files ({modality}); upload one projection file per image",
            )
        return _projection(
            datasets[0], path=files[0][0], label=labels[0], shape=shapes[0], modality=modality, limits=limits
        )
    flat = [plane for group in planes for plane in group]
    return _volume(datasets, files=files, planes=flat, shapes=shapes, modality=modality, limits=limits)


def _projection(
    ds: Dataset, *, path: Path, label: str, shape: tuple[int, int, int], modality: str, limits: UploadLimits
) -> Ingested:
    """A 2D X-ray image (or a multi-frame stack of them) in detector pixel geometry.

    Spacing is (du, dv) from ImagerPixelSpacing (the detector plane, which the C-arm model
    needs), else PixelSpacing, else 1 mm (recorded as ``extra["pixel_spacing_source"] = "none"``);
    origin (0, 0) and identity direction: a projection has no patient frame of its own.
    A MONOCHROME1 image (brighter pixels displayed darker) is mirrored within its value range,
    so every projection reads the MONOCHROME2 way — as it is displayed, vessels dark in a DSA —
    and ``extra["inverted_monochrome1"]`` records it.
    """
    frames, rows, columns = shape
    slope, intercept = rescale_of(ds, label=label)
    raw = decode_frames(ds, label=label, frames=frames, rows=rows, columns=columns, limits=limits)
    pixels = finite(rescaled(raw, np.full(frames, slope), np.full(frames, intercept)), label=label)
    inverted = code_of(ds, "PhotometricInterpretation") == "MONOCHROME1"
    if inverted:
        _invert_in_place(pixels)
    imager = numbers_of(ds, "ImagerPixelSpacing", label=label, count=2)
    calibrated = numbers_of(ds, "PixelSpacing", label=label, count=2)
    spacing_source = "ImagerPixelSpacing" if imager else "PixelSpacing" if calibrated else "none"
    dv, du = imager or calibrated or (1.0, 1.0)
    if not (dv > 0 and du > 0):
        raise ImageValidationError("bad-spacing", f"{label} has pixel spacing {(dv, du)}; it must be positive")
    tags = {
        keyword: numbers_of(ds, keyword, label=label, count=1)
        for keyword in (
            "DistanceSourceToDetector",
            "DistanceSourceToPatient",
            "PositionerPrimaryAngle",
            "PositionerSecondaryAngle",
        )
    }
    carm = None
    if modality in _PROJECTION_MODALITIES or imager or any(tags.values()):
        carm = CArmTags(
            source_detector_mm=(tags["DistanceSourceToDetector"] or (None,))[0],
            source_patient_mm=(tags["DistanceSourceToPatient"] or (None,))[0],
            imager_pixel_spacing=imager,
            primary_angle_deg=(tags["PositionerPrimaryAngle"] or (None,))[0],
            secondary_angle_deg=(tags["PositionerSecondaryAngle"] or (None,))[0],
        )
    frame_image = sitk.GetImageFromArray(pixels[0])
    frame_image.SetSpacing((du, dv))
    if frames == 1:
        image = frame_image
    else:
        image = sitk.GetImageFromArray(pixels)
        image.SetSpacing((du, dv, 1.0))
    extra = _dicom_extra(ds) | {"pixel_spacing_source": spacing_source, "inverted_monochrome1": inverted}
    meta = image_meta(
        frame_image,
        kind="projection",
        modality=modality,
        series=uid_of(ds, "SeriesInstanceUID"),
        study=uid_of(ds, "StudyInstanceUID"),
        frame_of_reference=uid_of(ds, "FrameOfReferenceUID"),
        carm=carm,
        number_of_frames=frames,
        extra=extra,
    )
    return Ingested(image=image, meta=meta, dicom_files=(path,))


def _invert_in_place(pixels: np.ndarray) -> None:
    """Mirror ``pixels`` within their value range, v -> low + high - v, without a copy.

    The result stays inside [low, high], so the pixel type holds it; integer steps may wrap in
    between (numpy array arithmetic is modular), which leaves the final values exact.
    """
    low, high = pixels.min(), pixels.max()
    np.subtract(pixels, low, out=pixels)
    np.subtract(high, pixels, out=pixels)


def _dicom_extra(ds: Dataset) -> dict[str, Any]:
    """Non-identifying facts about the encoding, kept in ``ImageMeta.extra``."""
    return {
        "source": "dicom",
        "sop_class_uid": uid_of(ds, "SOPClassUID"),
        "transfer_syntax_uid": uid_of(ds.file_meta, "TransferSyntaxUID"),
        "photometric_interpretation": code_of(ds, "PhotometricInterpretation") or "MONOCHROME2",
    }


def _check_planes(planes: list[_Plane]) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    """Check that all planes share orientation and pixel spacing; return row and column cosines and (dx, dy) mm."""
    first = planes[0]
    reference = np.asarray(first.orientation)
    for plane in planes:
        if np.max(np.abs(np.asarray(plane.orientation) - reference)) > _ORIENTATION_TOLERANCE:
            raise ImageValidationError(
                "inconsistent-orientation",
                f"{plane.label} has ImageOrientationPatient {list(plane.orientation)}, "
                f"{first.label} has {list(first.orientation)}",
                errors=[{"file": p.label, "image_orientation_patient": list(p.orientation)} for p in (first, plane)],
            )
    row, column = reference[:3], reference[3:]
    if (
        abs(np.linalg.norm(row) - 1) > 1e-3
        or abs(np.linalg.norm(column) - 1) > 1e-3
        or abs(float(row @ column)) > 1e-3
    ):
        raise ImageValidationError(
            "inconsistent-orientation",
            f"{first.label}: ImageOrientationPatient {list(first.orientation)} is not two orthogonal unit vectors",
        )
    for plane in planes:
        if plane.pixel_spacing is None or not all(s > 0 for s in plane.pixel_spacing):
            raise ImageValidationError(
                "bad-spacing", f"{plane.label} has PixelSpacing {plane.pixel_spacing}; it must be two positive numbers"
            )
        if not np.allclose(plane.pixel_spacing, first.pixel_spacing, rtol=_SPACING_TOLERANCE, atol=0):
            raise ImageValidationError(
                "inconsistent-spacing",
                f"{plane.label} has PixelSpacing {list(plane.pixel_spacing)}, "
                f"{first.label} has {list(first.pixel_spacing)}",
                errors=[{"file": p.label, "pixel_spacing": list(p.pixel_spacing)} for p in (first, plane)],
            )
    row_spacing, column_spacing = first.pixel_spacing
    return row, column, (column_spacing, row_spacing)


def _slice_order(planes: list[_Plane], normal: np.ndarray) -> tuple[list[_Plane], float]:
    """Sort planes along ``normal`` and return them with the slice step (mm).

    Refuses stacks whose positions leave the normal line (gantry tilt, more than 0.05 mm plus
    0.5 % of the distance), duplicate positions, and steps more than 10 % off the median step.
    A lone plane's step is SpacingBetweenSlices, else SliceThickness, else 1 mm.
    """
    distance = np.array([plane.position @ normal for plane in planes])
    order = np.argsort(distance, kind="stable")
    ordered = [planes[i] for i in order]
    distance = distance[order]
    offsets = np.array([plane.position for plane in ordered]) - ordered[0].position
    along = offsets @ normal
    lateral = np.linalg.norm(offsets - along[:, None] * normal, axis=1)
    off_line = np.flatnonzero(lateral > 0.05 + 0.005 * np.abs(along))
    if off_line.size:
        where = ordered[off_line[0]]
        raise ImageValidationError(
            "inconsistent-orientation",
            f"{where.label} lies {lateral[off_line[0]]:.3f} mm off the slice normal through {ordered[0].label} "
            "(tilted or sheared stack)",
        )
    if len(ordered) == 1:
        return ordered, ordered[0].slice_step or 1.0
    steps = np.diff(distance)
    duplicates = np.flatnonzero(steps <= _DUPLICATE_TOLERANCE_MM)
    if duplicates.size:
        raise ImageValidationError(
            "duplicate-slice",
            f"{ordered[duplicates[0]].label} and {ordered[duplicates[0] + 1].label} are at the same position "
            f"({distance[duplicates[0]]:.3f} mm along the slice normal)",
            errors=[
                {"files": [ordered[i].label, ordered[i + 1].label], "position_mm": float(distance[i])}
                for i in duplicates
            ],
        )
    step = float(np.median(steps))
    gaps = np.flatnonzero(np.abs(steps - step) > _GAP_TOLERANCE * step)
    if gaps.size:
        first = gaps[0]
        raise ImageValidationError(
            "slice-gap",
            f"slice step is {steps[first]:.3f} mm between {ordered[first].label} and {ordered[first + 1].label}, "
            f"the median step is {step:.3f} mm",
            errors=[
                {"files": [ordered[i].label, ordered[i + 1].label], "step_mm": float(steps[i]), "median_step_mm": step}
                for i in gaps
            ],
        )
    return ordered, step


def _volume(
    datasets: list[Dataset],
    *,
    files: list[tuple[Path, str]],
    planes: list[_Plane],
    shapes: list[tuple[int, int, int]],
    modality: str,
    limits: UploadLimits,
) -> Ingested:
    """Stack tomographic planes into a 3D image with the geometry ITK's ImageSeriesReader gives.

    spacing = (column spacing, row spacing, slice step), origin = position of the first plane
    along the normal, direction columns = (row cosines, column cosines, row x column).
    """
    _, rows, columns = shapes[0]
    for (_, r, c), (_, label) in zip(shapes, files, strict=True):
        if (r, c) != (rows, columns):
            raise ImageValidationError(
                "inconsistent-size",
                f"{label} is {c}x{r} pixels, {files[0][1]} is {columns}x{rows}",
            )
    row, column, (dx, dy) = _check_planes(planes)
    normal = np.cross(row, column)
    ordered, step = _slice_order(planes, normal)
    slot = {(plane.file, plane.frame): k for k, plane in enumerate(ordered)}
    raw = None
    for i, (ds, (_, label), shape) in enumerate(zip(datasets, files, shapes, strict=True)):
        frames = decode_frames(ds, label=label, frames=shape[0], rows=rows, columns=columns, limits=limits)
        for keyword in PIXEL_KEYWORDS:  # hold one encoded and one decoded copy of the series, not two
            if keyword in ds:
                delattr(ds, keyword)
        if raw is None:
            raw = np.empty((len(ordered), rows, columns), frames.dtype)
        elif not np.can_cast(frames.dtype, raw.dtype, casting="safe"):  # e.g. int16 and uint16 files
            raw = raw.astype(np.result_type(raw.dtype, frames.dtype))
        for k in range(shape[0]):
            raw[slot[(i, k)]] = frames[k]
    slopes = np.array([plane.slope for plane in ordered])
    intercepts = np.array([plane.intercept for plane in ordered])
    volume = finite(rescaled(raw, slopes, intercepts), label=files[0][1])
    image = sitk.GetImageFromArray(volume)
    image.SetSpacing((dx, dy, step))
    image.SetOrigin(tuple(float(v) for v in ordered[0].position))
    image.SetDirection(tuple(float(v) for v in np.column_stack([row, column, normal]).ravel()))
    first = datasets[0]
    meta = image_meta(
        image,
        kind="volume",
        modality=modality,
        series=uid_of(first, "SeriesInstanceUID"),
        study=uid_of(first, "StudyInstanceUID"),
        frame_of_reference=uid_of(first, "FrameOfReferenceUID"),
        extra=_dicom_extra(first),
    )
    sorted_files = tuple(dict.fromkeys(files[plane.file][0] for plane in ordered))
    return Ingested(image=image, meta=meta, dicom_files=sorted_files)

