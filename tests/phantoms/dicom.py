"""DICOM and NIfTI phantom writers with known geometry, for tests (no real patient data).

``write_dicom_series`` (one file per slice, any transfer syntax pydicom can encode),
``write_enhanced_volume`` (one enhanced multi-frame file), ``write_xa`` (XA/XRF, single frame
or cine), ``write_encapsulated`` (one slice with the compressed fragments given, valid or not)
and ``write_nifti``. Every writer takes pixel values as the *stored* values (integer
arrays for DICOM) and geometry in LPS mm, the frame ITK and DICOM use. Patient attributes are
the fixed placeholders ``PHANTOM^TEST`` / ``PHANTOM``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.uid import (
    PYDICOM_IMPLEMENTATION_UID,
    UID,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    generate_uid,
)

_SOP_CLASS = {
    "CT": UID("1.2.840.10008.5.1.4.1.1.2"),
    "MR": UID("1.2.840.10008.5.1.4.1.1.4"),
    "PT": UID("1.2.840.10008.5.1.4.1.1.128"),
    "XA": UID("1.2.840.10008.5.1.4.1.1.12.1"),
    "RF": UID("1.2.840.10008.5.1.4.1.1.12.2"),
}
_ENHANCED_SOP_CLASS = {
    "CT": UID("1.2.840.10008.5.1.4.1.1.2.1"),
    "MR": UID("1.2.840.10008.5.1.4.1.1.4.1"),
    "PT": UID("1.2.840.10008.5.1.4.1.1.130"),
}
_UNCOMPRESSED = (ExplicitVRLittleEndian, ImplicitVRLittleEndian)
#: The patient every phantom series belongs to (no service log may ever name it: tests/privacy.py).
PATIENT_NAME = "PHANTOM^TEST"
PATIENT_ID = "PHANTOM"


def _base_dataset(*, sop_class: UID, modality: str, study_uid: str, series_uid: str) -> Dataset:
    """A dataset with file meta, placeholder patient, study and series attributes."""
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID = sop_class
    ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.file_meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
    ds.PatientName = PATIENT_NAME
    ds.PatientID = PATIENT_ID
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.Modality = modality
    ds.StudyDate = "20260101"
    ds.SeriesNumber = 1
    return ds


def _set_pixels(ds: Dataset, array: np.ndarray) -> None:
    """Store an integer (rows, cols) or (frames, rows, cols) array as monochrome native pixel data."""
    if array.dtype not in (np.uint8, np.uint16, np.int16):
        msg = f"stored pixel values must be uint8, uint16 or int16, got {array.dtype}"
        raise ValueError(msg)
    bits = array.dtype.itemsize * 8
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = int(array.shape[-2]), int(array.shape[-1])
    ds.BitsAllocated = bits
    ds.BitsStored = bits
    ds.HighBit = bits - 1
    ds.PixelRepresentation = 1 if array.dtype == np.int16 else 0
    ds.PixelData = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<")).tobytes()


def _save(ds: Dataset, path: Path, transfer_syntax: UID) -> Path:
    """Write ``ds`` with ``transfer_syntax``, compressing the pixel data when it is an encapsulated one."""
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    if transfer_syntax not in _UNCOMPRESSED:
        ds.compress(transfer_syntax)
    else:
        ds.file_meta.TransferSyntaxUID = transfer_syntax
    ds.save_as(path, enforce_file_format=True)
    return path


def _check_geometry(spacing: Sequence[float], origin: Sequence[float], direction: np.ndarray | None) -> np.ndarray:
    """Return the 3x3 direction (columns = x, y, z axis directions in LPS) after checking shapes."""
    if len(spacing) != 3 or len(origin) != 3:
        msg = f"spacing and origin need 3 entries, got {tuple(spacing)} and {tuple(origin)}"
        raise ValueError(msg)
    matrix = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    if matrix.shape != (3, 3):
        msg = f"direction must be 3x3, got shape {matrix.shape}"
        raise ValueError(msg)
    return matrix


def write_dicom_series(
    volume: np.ndarray,
    *,
    directory: Path,
    modality: str = "CT",
    spacing: Sequence[float] = (1.0, 1.0, 1.0),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    direction: np.ndarray | None = None,
    series_uid: str | None = None,
    study_uid: str | None = None,
    frame_uid: str | None = None,
    transfer_syntax: UID = ExplicitVRLittleEndian,
    rescale_slope: float = 1.0,
    rescale_intercept: float = 0.0,
) -> list[Path]:
    """Write ``volume`` (z, y, x) of stored integer values as one single-frame file per slice.

    ``spacing`` is (sx, sy, sz) mm, ``origin`` the LPS position (mm) of voxel (0, 0, 0) and
    ``direction`` a 3x3 matrix whose columns are the x, y, z axis directions in LPS (identity by
    default). Slice k sits at ``origin + k * sz * direction[:, 2]``. A compressed
    ``transfer_syntax`` is encoded by pydicom: RLE Lossless natively, JPEG 2000 Lossless and
    JPEG-LS Lossless through pylibjpeg-openjpeg / pyjpegls (the JPEG 2000 encoder fails on
    images smaller than 32 x 32 pixels).
    A reader should see ``volume * rescale_slope + rescale_intercept``. Files are named
    ``slice_000.dcm``… in slice order.
    """
    if volume.ndim != 3:
        msg = f"volume must be (z, y, x), got shape {volume.shape}"
        raise ValueError(msg)
    if modality not in ("CT", "MR", "PT"):
        msg = f"modality must be CT, MR or PT, got {modality!r}"
        raise ValueError(msg)
    axes = _check_geometry(spacing, origin, direction)
    directory.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    study_uid = study_uid or generate_uid()
    frame_of_reference = frame_uid or generate_uid()
    paths = []
    for k in range(volume.shape[0]):
        ds = _base_dataset(
            sop_class=_SOP_CLASS[modality], modality=modality, study_uid=study_uid, series_uid=series_uid
        )
        ds.FrameOfReferenceUID = frame_of_reference
        ds.InstanceNumber = k + 1
        position = np.asarray(origin, dtype=float) + k * float(spacing[2]) * axes[:, 2]
        ds.ImagePositionPatient = [f"{v:.6f}" for v in position]
        ds.ImageOrientationPatient = [f"{v:.8f}" for v in (*axes[:, 0], *axes[:, 1])]
        ds.PixelSpacing = [f"{spacing[1]:.6f}", f"{spacing[0]:.6f}"]  # [row spacing, column spacing]
        ds.SliceThickness = f"{spacing[2]:.6f}"
        ds.RescaleSlope = f"{rescale_slope:g}"
        ds.RescaleIntercept = f"{rescale_intercept:g}"
        if modality == "PT":
            ds.Units = "BQML"
        _set_pixels(ds, volume[k])
        paths.append(_save(ds, directory / f"slice_{k:03d}.dcm", transfer_syntax))
    return paths


def write_enhanced_volume(
    volume: np.ndarray,
    *,
    path: Path,
    modality: str = "CT",
    spacing: Sequence[float] = (1.0, 1.0, 1.0),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    direction: np.ndarray | None = None,
    frame_order: Sequence[int] | None = None,
) -> Path:
    """Write ``volume`` (z, y, x) of stored integers as one enhanced multi-frame file.

    Geometry as in :func:`write_dicom_series`; orientation and pixel spacing go in the shared
    functional groups, one ImagePositionPatient per frame in the per-frame groups.
    ``frame_order`` stores slice ``frame_order[i]`` as frame i (default: slice order), so a test
    can check that a reader sorts frames by position.
    """
    if volume.ndim != 3:
        msg = f"volume must be (z, y, x), got shape {volume.shape}"
        raise ValueError(msg)
    axes = _check_geometry(spacing, origin, direction)
    order = list(range(volume.shape[0])) if frame_order is None else list(frame_order)
    if sorted(order) != list(range(volume.shape[0])):
        msg = f"frame_order must be a permutation of the slice indices, got {order}"
        raise ValueError(msg)
    ds = _base_dataset(
        sop_class=_ENHANCED_SOP_CLASS[modality],
        modality=modality,
        study_uid=generate_uid(),
        series_uid=generate_uid(),
    )
    ds.FrameOfReferenceUID = generate_uid()
    ds.InstanceNumber = 1
    ds.NumberOfFrames = len(order)
    pixel_measures = Dataset()
    pixel_measures.PixelSpacing = [f"{spacing[1]:.6f}", f"{spacing[0]:.6f}"]
    pixel_measures.SliceThickness = f"{spacing[2]:.6f}"
    orientation = Dataset()
    orientation.ImageOrientationPatient = [f"{v:.8f}" for v in (*axes[:, 0], *axes[:, 1])]
    rescale = Dataset()
    rescale.RescaleSlope = "1"
    rescale.RescaleIntercept = "0"
    rescale.RescaleType = "US"
    shared = Dataset()
    shared.PixelMeasuresSequence = [pixel_measures]
    shared.PlaneOrientationSequence = [orientation]
    shared.PixelValueTransformationSequence = [rescale]
    ds.SharedFunctionalGroupsSequence = [shared]
    per_frame = []
    for k in order:
        plane = Dataset()
        position = np.asarray(origin, dtype=float) + k * float(spacing[2]) * axes[:, 2]
        plane.ImagePositionPatient = [f"{v:.6f}" for v in position]
        item = Dataset()
        item.PlanePositionSequence = [plane]
        per_frame.append(item)
    ds.PerFrameFunctionalGroupsSequence = per_frame
    _set_pixels(ds, volume[order])
    return _save(ds, path, ExplicitVRLittleEndian)


def write_xa(
    image: np.ndarray,
    *,
    path: Path,
    source_detector_mm: float = 1000.0,
    source_patient_mm: float = 750.0,
    imager_pixel_spacing: tuple[float, float] = (0.3, 0.3),
    primary_angle_deg: float = 0.0,
    secondary_angle_deg: float = 0.0,
    modality: str = "XA",
    study_uid: str | None = None,
    series_uid: str | None = None,
    series_number: int = 1,
    series_date: str | None = None,
    series_time: str | None = None,
) -> Path:
    """Write an X-ray angiogram: ``image`` (rows, cols) single frame or (frames, rows, cols) cine.

    ``imager_pixel_spacing`` is (dv, du) mm, row spacing first as DICOM (0018,1164) stores it;
    distances in mm, positioner angles in degrees. ``modality`` is ``"XA"`` or ``"RF"`` (XRF).
    The file is a series of its own in a study of its own unless ``study_uid``/``series_uid`` are
    given; ``series_date`` (YYYYMMDD) and ``series_time`` (HHMMSS) are written only when given, so a
    study of several views can say their acquisition order.
    """
    if image.ndim not in (2, 3):
        msg = f"image must be (rows, cols) or (frames, rows, cols), got shape {image.shape}"
        raise ValueError(msg)
    if modality not in ("XA", "RF"):
        msg = f"modality must be XA or RF, got {modality!r}"
        raise ValueError(msg)
    ds = _base_dataset(
        sop_class=_SOP_CLASS[modality],
        modality=modality,
        study_uid=study_uid or generate_uid(),
        series_uid=series_uid or generate_uid(),
    )
    ds.SeriesNumber = series_number
    if series_date is not None:
        ds.SeriesDate = series_date
    if series_time is not None:
        ds.SeriesTime = series_time
    ds.InstanceNumber = 1
    ds.DistanceSourceToDetector = f"{source_detector_mm:g}"
    ds.DistanceSourceToPatient = f"{source_patient_mm:g}"
    ds.ImagerPixelSpacing = [f"{imager_pixel_spacing[0]:g}", f"{imager_pixel_spacing[1]:g}"]
    ds.PositionerPrimaryAngle = f"{primary_angle_deg:g}"
    ds.PositionerSecondaryAngle = f"{secondary_angle_deg:g}"
    if image.ndim == 3:
        ds.NumberOfFrames = image.shape[0]
        ds.FrameTime = "66.7"
        ds.FrameIncrementPointer = 0x00181063  # FrameTime
    _set_pixels(ds, image)
    return _save(ds, path, ExplicitVRLittleEndian)


def write_nifti(
    array: np.ndarray,
    *,
    path: Path,
    spacing: Sequence[float],
    origin: Sequence[float],
    direction: np.ndarray | None = None,
) -> Path:
    """Write ``array`` ((z, y, x) or (y, x), numpy order) as NIfTI (``.nii`` or ``.nii.gz``) via SimpleITK.

    ``spacing``/``origin`` are (x, y[, z]) in mm and LPS; ``direction`` is the square matrix whose
    columns are the axis directions in LPS (identity by default). ITK converts LPS to the file's
    RAS on writing, so reading back with ITK gives the same LPS geometry.
    """
    image = sitk.GetImageFromArray(array)
    dim = image.GetDimension()
    matrix = np.eye(dim) if direction is None else np.asarray(direction, dtype=float)
    image.SetSpacing([float(s) for s in spacing])
    image.SetOrigin([float(o) for o in origin])
    image.SetDirection(matrix.ravel().tolist())
    sitk.WriteImage(image, str(path))
    return path


def write_encapsulated(
    path: Path,
    *,
    fragments: Sequence[bytes],
    transfer_syntax: UID,
    rows: int = 64,
    columns: int = 64,
    bits_allocated: int = 16,
) -> Path:
    """Write one CT slice whose encapsulated pixel data is ``fragments`` as given, one frame.

    Nothing checks that the fragments are a valid ``transfer_syntax`` codestream: this is how a
    test builds hostile compressed pixel data (junk JPEG 2000, lying Rows/Columns…). Geometry:
    1 mm pixels at the LPS origin, identity orientation.
    """
    ds = _base_dataset(sop_class=_SOP_CLASS["CT"], modality="CT", study_uid=generate_uid(), series_uid=generate_uid())
    ds.FrameOfReferenceUID = generate_uid()
    ds.InstanceNumber = 1
    ds.ImagePositionPatient = ["0", "0", "0"]
    ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
    ds.PixelSpacing = ["1", "1"]
    ds.SliceThickness = "1"
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = rows, columns
    ds.BitsAllocated = bits_allocated
    ds.BitsStored = bits_allocated
    ds.HighBit = bits_allocated - 1
    ds.PixelRepresentation = 0
    ds.PixelData = encapsulate(list(fragments))
    ds["PixelData"].VR = "OB"
    ds.file_meta.TransferSyntaxUID = transfer_syntax
    ds.save_as(path, enforce_file_format=True)
    return path
