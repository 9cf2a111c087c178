"""DICOM outputs of a registration: Spatial Registration, the resampled PET series, a fusion Secondary Capture.

- :func:`write_spatial_registration` — a Spatial Registration object (SOP Class
  1.2.840.10008.5.1.4.1.1.66.1) built with pydicom (neither pydicom nor highdicom builds REG). Its Frame of Reference is the CT's. The RegistrationSequence holds one item per
  frame of reference: the CT's with the identity, the PET's with the PET → CT matrix. DICOM's
  FrameOfReferenceTransformationMatrix maps coordinates of the item's (registered, PET) frame into
  the REG object's frame (the CT's), so it is the INVERSE of the contract matrix (which maps CT
  LPS mm → PET LPS mm). DICOM patient coordinates are LPS mm, as ITK's, so no axis flip is needed.
  The Common Instance Reference module lists every SOP instance of both series.
- :func:`write_pet_series_zip` — the PET resampled on the CT grid as a PT series in the CT's
  frame of reference (new series UID, CT study and patient), one file per CT slice, zipped.
- :func:`write_secondary_capture` — an RGB Secondary Capture (highdicom ``sc.SCImage``) of a
  fusion image, in the CT's study.

What a PACS accepts: every object carries the 128-byte preamble and file meta (pydicom 3 writes
neither unless asked), joins the study of its source (same StudyInstanceUID, Patient and General
Study modules copied — Type 2 attributes written empty when the source lacks them) with a new
series, and formats Decimal Strings to at most 16 characters. Checked with ``dciodvfy``
(dicom3tools): an output reports no Error its source objects do not already carry (a derived PET
cannot invent the source's ``CountsSource``; it copies what the source has).
"""

from __future__ import annotations

import datetime as dt
import io
import zipfile
from collections.abc import Sequence
from pathlib import Path

import highdicom as hd
import numpy as np
import pydicom
import SimpleITK as sitk
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, ExplicitVRLittleEndian, generate_uid
from pydicom.valuerep import format_number_as_ds

SPATIAL_REGISTRATION_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.66.1"
PET_IMAGE_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.128"
MANUFACTURER = "Registrar"
#: Patient and General Study attributes every output copies from its source; Type 2 ones are written empty when the
#: source lacks them (an empty Type 2 value is conformant, a missing one is not), Type 3 ones only when present.
_PATIENT_STUDY_TYPE2 = (
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "StudyDate",
    "StudyTime",
    "ReferringPhysicianName",
    "StudyID",
    "AccessionNumber",
)
_PATIENT_STUDY_TYPE3 = (
    "StudyInstanceUID",
    "IssuerOfPatientID",
    "OtherPatientIDsSequence",
    "PatientAge",
    "PatientSize",
    "PatientWeight",
    "EthnicGroup",
    "PatientComments",
    "StudyDescription",
    "PatientIdentityRemoved",
    "DeidentificationMethod",
)
#: PET Series / PET Isotope / NM-PET Patient Orientation / PET Image attributes carried over from the source PET. The
#: Type 2 ones are written empty when the source lacks them; Type 1 ones (Units, CountsSource, SeriesType,
#: DecayCorrection, SeriesDate/Time — the decay-correction origin —, FrameReferenceTime) cannot be invented and are
#: copied only when the source has them. PatientPosition is left out: it may not accompany the (Type 2, always
#: written) PatientOrientationCodeSequence of a PET.
_PET_TYPE2 = (
    "CorrectedImage",
    "CollimatorType",
    "RadiopharmaceuticalInformationSequence",
    "PatientOrientationCodeSequence",
    "PatientGantryRelationshipCodeSequence",
    "AcquisitionDate",
    "AcquisitionTime",
    "ActualFrameDuration",
)
_PET_TYPE1 = (
    "Units",
    "CountsSource",
    "SeriesType",
    "DecayCorrection",
    "SeriesDate",
    "SeriesTime",
    "FrameReferenceTime",
    "ReconstructionMethod",
    "AttenuationCorrectionMethod",
    "DecayFactor",
    "DoseCalibrationFactor",
    "ScatterFractionFactor",
    "DeadTimeFactor",
    "PatientWeight",
    "PatientSize",
)
#: Registration Type codes (DICOM CID 7100), per item of the RegistrationSequence.
REGISTRATION_TYPES = {
    "identity": ("125021", "Frame of Reference Identity"),
    "image": ("125024", "Image Content-based Alignment"),
    "fiducials": ("125022", "Fiducial Alignment"),
}
_MATRIX_TYPES = {"rigid": "RIGID", "similarity": "RIGID_SCALE", "affine": "AFFINE"}


def _header(path: Path) -> Dataset:
    return pydicom.dcmread(path, stop_before_pixels=True)


def _new_dataset(sop_class: str, sop_instance: str) -> Dataset:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_instance
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = sop_instance
    now = dt.datetime.now(dt.UTC)
    ds.InstanceCreationDate = ds.ContentDate = now.strftime("%Y%m%d")
    ds.InstanceCreationTime = ds.ContentTime = now.strftime("%H%M%S")
    ds.Manufacturer = MANUFACTURER
    return ds


def _copy(src: Dataset, dst: Dataset, keywords: Sequence[str], *, empty_if_absent: bool = False) -> None:
    """Copy ``keywords`` from ``src``; with ``empty_if_absent`` write the absent ones empty (for Type 2)."""
    for kw in keywords:
        if kw in src:
            setattr(dst, kw, src.data_element(kw).value)
        elif empty_if_absent:
            setattr(dst, kw, DicomSequence() if kw.endswith("Sequence") else None)


def _copy_patient_study(src: Dataset, dst: Dataset) -> None:
    """Patient and General Study modules of ``src`` (the output joins its study)."""
    _copy(src, dst, _PATIENT_STUDY_TYPE2, empty_if_absent=True)
    _copy(src, dst, _PATIENT_STUDY_TYPE3)


def ds_values(values: Sequence[float]) -> list[str]:
    """Decimal String values of at most 16 characters (``repr`` of a float64 can take 24)."""
    return [format_number_as_ds(float(v)) for v in values]


def _code(value: str, meaning: str, scheme: str = "DCM") -> Dataset:
    item = Dataset()
    item.CodeValue = value
    item.CodingSchemeDesignator = scheme
    item.CodeMeaning = meaning
    return item


def _series_reference(headers: Sequence[Dataset]) -> Dataset:
    item = Dataset()
    item.SeriesInstanceUID = headers[0].SeriesInstanceUID
    refs = []
    for h in headers:
        ref = Dataset()
        ref.ReferencedSOPClassUID = h.SOPClassUID
        ref.ReferencedSOPInstanceUID = h.SOPInstanceUID
        refs.append(ref)
    item.ReferencedInstanceSequence = DicomSequence(refs)
    return item


def _registration_item(
    frame_uid: str, matrix: np.ndarray, matrix_type: str, headers: Sequence[Dataset], registration_type: str
) -> Dataset:
    m = Dataset()
    m.FrameOfReferenceTransformationMatrixType = matrix_type
    m.FrameOfReferenceTransformationMatrix = ds_values(np.asarray(matrix, dtype=float).reshape(16))
    reg = Dataset()
    reg.RegistrationTypeCodeSequence = DicomSequence([_code(*REGISTRATION_TYPES[registration_type])])
    reg.MatrixSequence = DicomSequence([m])
    item = Dataset()
    item.FrameOfReferenceUID = frame_uid
    images = []
    for h in headers:
        ref = Dataset()
        ref.ReferencedSOPClassUID = h.SOPClassUID
        ref.ReferencedSOPInstanceUID = h.SOPInstanceUID
        images.append(ref)
    item.ReferencedImageSequence = DicomSequence(images)
    item.MatrixRegistrationSequence = DicomSequence([reg])
    return item


def write_spatial_registration(
    *,
    fixed_files: Sequence[Path],
    moving_files: Sequence[Path],
    matrix: np.ndarray,
    transform_type: str,
    path: Path,
    registration_type: str = "image",
) -> Path:
    """Write the REG object for a fixed (CT) → moving (PET) contract ``matrix`` (4×4, LPS mm).

    ``transform_type`` ("rigid" | "similarity" | "affine") sets FrameOfReferenceTransformationMatrixType
    (RIGID, RIGID_SCALE, AFFINE). The PET item carries ``inv(matrix)`` (PET frame → CT frame), its
    RegistrationTypeCodeSequence says how it was found: ``registration_type`` "image" (image
    content-based, e.g. mutual information) or "fiducials" (landmarks); the CT item is the identity.
    Matrix values are Decimal Strings of at most 16 characters (about 1e-15 relative precision).
    """
    if transform_type not in _MATRIX_TYPES:
        msg = f"transform_type must be one of {sorted(_MATRIX_TYPES)}, got {transform_type!r}"
        raise ValueError(msg)
    if registration_type not in ("image", "fiducials"):
        msg = f"registration_type must be 'image' or 'fiducials', got {registration_type!r}"
        raise ValueError(msg)
    m = np.asarray(matrix, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:3, :3])) < 1e-12:
        msg = f"matrix must be a finite invertible 4x4, got shape {m.shape}"
        raise ValueError(msg)
    ct = [_header(p) for p in fixed_files]
    pet = [_header(p) for p in moving_files]
    if not ct or not pet:
        msg = f"both series need at least one DICOM file, got {len(ct)} CT and {len(pet)} PET"
        raise ValueError(msg)
    ds = _new_dataset(SPATIAL_REGISTRATION_SOP_CLASS, generate_uid())
    _copy_patient_study(ct[0], ds)
    ds.Modality = "REG"
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 9001
    ds.InstanceNumber = 1
    ds.FrameOfReferenceUID = ct[0].FrameOfReferenceUID
    ds.PositionReferenceIndicator = ""
    ds.ContentLabel = "PETCT_REG"
    ds.ContentDescription = "PET registered to CT by Registrar (pet-ct)"
    ds.ContentCreatorName = ""
    ds.RegistrationSequence = DicomSequence(
        [
            _registration_item(ct[0].FrameOfReferenceUID, np.eye(4), "RIGID", ct, "identity"),
            _registration_item(
                pet[0].FrameOfReferenceUID, np.linalg.inv(m), _MATRIX_TYPES[transform_type], pet, registration_type
            ),
        ]
    )
    same_study, other_studies = [], {}
    for headers in (ct, pet):
        if headers[0].StudyInstanceUID == ds.StudyInstanceUID:
            same_study.append(_series_reference(headers))
        else:
            other_studies.setdefault(headers[0].StudyInstanceUID, []).append(_series_reference(headers))
    ds.ReferencedSeriesSequence = DicomSequence(same_study)
    if other_studies:
        studies = []
        for uid, series in other_studies.items():
            item = Dataset()
            item.StudyInstanceUID = uid
            item.ReferencedSeriesSequence = DicomSequence(series)
            studies.append(item)
        ds.StudiesContainingOtherReferencedInstancesSequence = DicomSequence(studies)
    ds.save_as(path, enforce_file_format=True)
    return Path(path)


def registration_matrix(ds: Dataset, frame_of_reference_uid: str) -> np.ndarray:
    """The 4×4 FrameOfReferenceTransformationMatrix of a REG dataset's item for ``frame_of_reference_uid``."""
    for item in ds.RegistrationSequence:
        if item.FrameOfReferenceUID == frame_of_reference_uid:
            values = item.MatrixRegistrationSequence[0].MatrixSequence[0].FrameOfReferenceTransformationMatrix
            return np.array([float(v) for v in values]).reshape(4, 4)
    msg = f"no registration item for frame of reference {frame_of_reference_uid}"
    raise KeyError(msg)


def write_pet_series_zip(
    *,
    pet_on_ct: sitk.Image,
    fixed_files: Sequence[Path],
    moving_files: Sequence[Path],
    path: Path,
) -> Path:
    """Zip the PET resampled on the CT grid as a PT series (one file per axial slice).

    Geometry (ImagePositionPatient, ImageOrientationPatient, PixelSpacing, SliceThickness) comes
    from ``pet_on_ct`` (which has the CT's grid), FrameOfReferenceUID, study and patient from the
    CT. Values are stored as uint16 with one RescaleSlope for the series (max value → 65535) and
    RescaleIntercept 0 (negative values are clipped to 0); PET attributes such as Units are copied
    from the source PET series when present.

    The header is built once and only the per-slice attributes (SOP instance UID, instance
    number, position, pixels) change; slices are quantised one at a time and stored in the zip
    uncompressed. Measured at the thesis' CT size (300 slices of 600×600, load average ≈ 2): the
    job's ``dicom`` stage took 12–13 s with a whole-volume float64 quantisation and deflate
    (level 1), 1.9–2.5 s so, for a zip of 211 MB instead of 138 MB.
    """
    ct0, pet0 = _header(fixed_files[0]), _header(moving_files[0])
    values = sitk.GetArrayViewFromImage(pet_on_ct)  # (z, y, x)
    peak = float(values.max())
    slope = peak / 65535.0 if peak > 0 else 1.0
    direction = np.asarray(pet_on_ct.GetDirection(), dtype=float).reshape(3, 3)
    spacing = pet_on_ct.GetSpacing()
    slices = values.shape[0]
    ds = _new_dataset(PET_IMAGE_SOP_CLASS, "")  # for every slice: its own attributes are set before each save
    _copy_patient_study(ct0, ds)
    _copy(pet0, ds, _PET_TYPE1)
    _copy(pet0, ds, _PET_TYPE2, empty_if_absent=True)
    ds.Modality = "PT"
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 9002
    ds.SeriesDescription = "PET registered and resampled on CT (Registrar)"
    ds.NumberOfSlices = slices
    ds.FrameOfReferenceUID = ct0.FrameOfReferenceUID
    ds.PositionReferenceIndicator = ""
    ds.ImageType = ["DERIVED", "PRIMARY"]  # the PET Image module allows only PRIMARY as value 2
    ds.ImageOrientationPatient = ds_values(np.concatenate([direction[:, 0], direction[:, 1]]))
    ds.PixelSpacing = ds_values([spacing[1], spacing[0]])  # row spacing (y) first
    ds.SliceThickness = format_number_as_ds(float(spacing[2]))
    ds.Rows, ds.Columns = int(values.shape[1]), int(values.shape[2])
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.RescaleSlope = format_number_as_ds(slope)
    ds.RescaleIntercept = "0"
    if "Units" not in ds:
        ds.Units = pet0.get("Units", "CNTS")
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for k in range(slices):
            ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
            ds.InstanceNumber = ds.ImageIndex = k + 1
            ds.ImagePositionPatient = ds_values(pet_on_ct.TransformIndexToPhysicalPoint((0, 0, k)))
            stored = np.round(np.clip(values[k].astype(np.float64), 0.0, None) / slope).astype(np.uint16)
            ds.PixelData = stored.tobytes()
            buf = io.BytesIO()
            ds.save_as(buf, enforce_file_format=True)
            zf.writestr(f"PT{k + 1:05d}.dcm", buf.getvalue())
    return Path(path)


def write_secondary_capture(
    *,
    rgb: np.ndarray,
    fixed_files: Sequence[Path],
    path: Path,
    description: str,
    series_uid: str | None = None,
    sop_instance_uid: str | None = None,
    instance_number: int = 1,
    comment: str | None = None,
) -> Path:
    """Write an RGB (rows × columns × 3, uint8) Secondary Capture in the study of ``fixed_files`` (highdicom).

    ``description`` is the SeriesDescription; several images of one series share ``series_uid``
    and are told apart by ``instance_number`` and ``comment`` (ImageComments). UIDs not given are new.
    PatientOrientation is ``("L", "P")``: the images are displayed radiologically, columns toward
    patient left and rows toward posterior (the axial montage; the DSA overlays keep the detector's
    own frame, for which no patient direction is more right).
    """
    pixels = np.ascontiguousarray(np.asarray(rgb))
    if pixels.ndim != 3 or pixels.shape[2] != 3 or pixels.dtype != np.uint8:
        msg = f"rgb must be a rows x columns x 3 uint8 array, got shape {pixels.shape} and {pixels.dtype}"
        raise ValueError(msg)
    ref = pydicom.dcmread(fixed_files[0], stop_before_pixels=True)
    sc = hd.sc.SCImage.from_ref_dataset(
        ref_dataset=ref,
        pixel_array=pixels,
        photometric_interpretation="RGB",
        bits_allocated=8,
        coordinate_system="PATIENT",
        series_instance_uid=series_uid or generate_uid(),
        series_number=9003,
        sop_instance_uid=sop_instance_uid or generate_uid(),
        instance_number=instance_number,
        manufacturer=MANUFACTURER,
        patient_orientation=("L", "P"),
        transfer_syntax_uid=ExplicitVRLittleEndian,
    )
    sc.SeriesDescription = description
    if comment:
        sc.ImageComments = comment
    sc.save_as(path, enforce_file_format=True)
    return Path(path)
