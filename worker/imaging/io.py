"""Image input/output: DICOM and NIfTI to ``SimpleITK.Image`` in ITK/LPS, geometry kept together.

- ``ImageMeta``/``CArmTags``: what an upload records besides pixels.
- ``ingest(paths, *, workdir, limits) -> Ingested``: validate uploaded files (one NIfTI, the DICOM
  files of one series, or one zip of those) and raise ``ImageValidationError`` on anything hostile
  or malformed. The HTTP side stages the multipart parts on disk and calls it.
- ``save_canonical(image, path)`` / ``load_canonical(path)``: the store's lossless copy (.mha).
- ``meta_to_json`` / ``meta_from_json``: the database row form of ``ImageMeta``.
- ``select_frame(image, *, frame)``: one 2D frame of a multi-frame projection.

Frames: every image leaves this module in ITK/LPS patient coordinates (mm). NIfTI files are
stored in RAS; ITK's NIfTI reader converts them to LPS, and that is the only place a coordinate
convention is converted. DICOM is LPS already. Nothing patient-identifying (names, IDs, dates of
birth) is read into ``ImageMeta`` or written into an error message.
"""

from __future__ import annotations

import gzip
import math
import re
import shutil
import struct
import tempfile
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import pydicom
import SimpleITK as sitk
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError
from pydicom.multival import MultiValue
from pydicom.pixels import get_decoder
from pydicom.uid import UID, ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian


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


@dataclass(frozen=True)
class UploadLimits:
    """Resource limits for one upload.

    ``max_total_bytes`` bounds the uncompressed total (after zip extraction or gzip
    decompression); ``max_zip_ratio`` bounds each zip member's uncompressed/compressed size;
    ``max_voxels`` bounds the number of voxels (all frames, all components) of the image.
    """

    max_files: int = 4096
    max_total_bytes: int = 2 * 1024**3
    max_zip_ratio: float = 200.0
    max_voxels: int = 1024**3


class ImageValidationError(Exception):
    """An upload that cannot become an image; the service turns it into a problem response.

    ``code`` is a slug used as the problem type; ``status`` is 400 for malformed or unreadable
    files, 413 for uploads over a limit and 422 for readable files that cannot be used;
    ``field`` names the request field; ``errors`` carries structured details (files, UIDs…).

    Codes: 400 ``not-dicom``, ``truncated-dicom`` (cut short or damaged), ``not-an-image``,
    ``corrupt-zip``, ``zip-slip``; 413 ``zip-bomb``, ``too-many-files``, ``too-large``; 422
    ``empty-upload``, ``mixed-upload`` (NIfTI or zip together with other files),
    ``mixed-series``, ``multiple-projections``, ``inconsistent-orientation`` (also a tilted
    stack), ``inconsistent-spacing``, ``inconsistent-size``, ``slice-gap``, ``duplicate-slice``,
    ``unsupported-dimension`` (4D, vector, colour), ``non-finite-voxels``, ``bad-spacing``,
    ``bad-geometry`` (malformed geometry attributes), ``unsupported-transfer-syntax``,
    ``missing-pixel-data``, ``encrypted-zip``, ``nested-zip``.
    """

    def __init__(
        self,
        code: str,
        detail: str,
        *,
        status: int = 422,
        field: str = "files",
        errors: list[dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail
        self.status = status
        self.field = field
        self.errors = errors or []


@dataclass(frozen=True)
class Ingested:
    """A validated upload.

    ``image`` is scalar, float32 or its original integer type, in ITK/LPS geometry: a 3D volume,
    a 2D projection, or — for a multi-frame projection (XA/XRF cine) — a 3D stack of shape
    (columns, rows, frames) whose third axis is the frame index (spacing 1, no physical meaning;
    use :func:`select_frame`). ``meta`` always describes one frame for a projection.
    ``dicom_files`` are the series' DICOM files sorted by slice position (empty for NIfTI).
    """

    image: sitk.Image
    meta: ImageMeta
    dicom_files: tuple[Path, ...] = ()


_PROJECTION_MODALITIES = frozenset({"XA", "RF"})
_ORIENTATION_TOLERANCE = 1e-4  # direction cosines
_SPACING_TOLERANCE = 1e-4  # relative, between the PixelSpacing of two slices
_DUPLICATE_TOLERANCE_MM = 1e-3  # two slice positions closer than this along the normal are one position
_GAP_TOLERANCE = 0.10  # a step deviating more than 10 % from the median step is a gap
_NIFTI2_MAGIC = b"n+2\0\r\n\x1a\n"
_NIFTI_VECTOR_TYPES = frozenset({32, 128, 1792, 2048, 2304})  # complex64, RGB24, complex128, complex256, RGBA32
_CHUNK = 1 << 20


def _is_zip(path: Path) -> bool:
    """A ``.zip`` name, or a zip local-file signature at the start (a DICOM file starts with its preamble)."""
    if path.name.lower().endswith(".zip"):
        return True
    with path.open("rb") as handle:
        return handle.read(4) == b"PK\x03\x04"


def _is_nifti_name(path: Path) -> bool:
    name = path.name.lower()
    return name.endswith((".nii", ".nii.gz"))


def ingest(paths: Sequence[Path], *, workdir: Path, limits: UploadLimits = UploadLimits()) -> Ingested:
    """Validate an upload and read it into an ITK/LPS image plus its metadata.

    ``paths`` are the uploaded files as staged on disk; their names are the client's filenames
    and are what error messages mention. Accepted: exactly one NIfTI (``.nii``/``.nii.gz``, 2D or
    3D scalar; a 3D NIfTI one voxel deep becomes a 2D projection), or the DICOM files of one
    series (any names), or one ``.zip`` of such DICOM files, extracted into a fresh folder inside
    ``workdir`` that is removed again if the upload is refused. Anything else raises
    :class:`ImageValidationError`; so does every limit in ``limits``.
    """
    paths = [Path(p) for p in paths]
    for path in paths:
        if not path.is_file():
            msg = f"every upload path must be a regular file, got {path}"
            raise ValueError(msg)
    if not paths:
        raise ImageValidationError("empty-upload", "the upload holds no files")
    if len(paths) > limits.max_files:
        raise ImageValidationError(
            "too-many-files", f"the upload holds {len(paths)} files, more than {limits.max_files}", status=413
        )
    total = sum(path.stat().st_size for path in paths)
    if total > limits.max_total_bytes:
        raise ImageValidationError(
            "too-large", f"the upload holds {total} bytes, more than {limits.max_total_bytes}", status=413
        )
    zips = [p for p in paths if _is_zip(p)]
    niftis = [p for p in paths if _is_nifti_name(p)]
    if (zips or niftis) and len(paths) > 1:
        raise ImageValidationError(
            "mixed-upload",
            "upload exactly one NIfTI, or one zip, or the DICOM files of one series; "
            f"got {len(niftis)} NIfTI, {len(zips)} zip and {len(paths) - len(niftis) - len(zips)} other files",
        )
    if niftis:
        return _ingest_nifti(niftis[0], label=niftis[0].name, limits=limits)
    if zips:
        return _ingest_zip(zips[0], workdir=workdir, limits=limits)
    return _ingest_dicom([(p, p.name) for p in paths], limits=limits)


def _ingest_zip(zip_path: Path, *, workdir: Path, limits: UploadLimits) -> Ingested:
    """Extract ``zip_path`` into a new folder in ``workdir`` and read the DICOM series inside."""
    # Imported here because archive.py depends on this module's UploadLimits and error type.
    from worker.imaging.archive import extract_zip

    workdir.mkdir(parents=True, exist_ok=True)
    dest = Path(tempfile.mkdtemp(prefix="unzipped-", dir=workdir))
    try:
        members = extract_zip(zip_path, dest=dest, limits=limits)
        if not members:
            raise ImageValidationError("empty-upload", f"{zip_path.name} holds no files")
        return _ingest_dicom([(p, p.relative_to(dest).as_posix()) for p in members], limits=limits)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------------- NIfTI


@dataclass(frozen=True)
class _NiftiHeader:
    dims: tuple[int, ...]  # dim[1..dim[0]]
    datatype: int
    bitpix: int
    pixdim: tuple[float, ...]  # pixdim[1..dim[0]]
    vox_offset: int
    endian: str  # "<" or ">", as struct and numpy spell it

    @property
    def voxels(self) -> int:
        return math.prod(self.dims)

    @property
    def expected_bytes(self) -> int:
        return self.vox_offset + self.voxels * self.bitpix // 8


def _parse_nifti_header(raw: bytes, *, label: str) -> _NiftiHeader:
    """Decode the NIfTI-1 or NIfTI-2 header at the start of ``raw`` (either byte order)."""
    not_nifti = ImageValidationError("not-an-image", f"{label} is not a NIfTI file", status=400)
    if len(raw) < 348:
        raise not_nifti
    for endian in "<>":
        sizeof_hdr = struct.unpack_from(endian + "i", raw, 0)[0]
        if sizeof_hdr == 348:
            if raw[344:348] == b"ni1\0":
                raise ImageValidationError(
                    "not-an-image", f"{label} is a two-file NIfTI (.hdr/.img); upload a single .nii", status=400
                )
            if raw[344:348] != b"n+1\0":
                raise not_nifti
            ndim = struct.unpack_from(endian + "8h", raw, 40)
            datatype, bitpix = struct.unpack_from(endian + "2h", raw, 70)
            pixdim = struct.unpack_from(endian + "8f", raw, 76)
            vox_offset = struct.unpack_from(endian + "f", raw, 108)[0]
            break
        if sizeof_hdr == 540 and len(raw) >= 540 and raw[4:12] == _NIFTI2_MAGIC:
            datatype, bitpix = struct.unpack_from(endian + "2h", raw, 12)
            ndim = struct.unpack_from(endian + "8q", raw, 16)
            pixdim = struct.unpack_from(endian + "8d", raw, 104)
            vox_offset = struct.unpack_from(endian + "q", raw, 168)[0]
            break
    else:
        raise not_nifti
    rank = ndim[0]
    if not 1 <= rank <= 7 or any(d < 1 for d in ndim[1 : rank + 1]) or bitpix <= 0 or bitpix % 8:
        raise ImageValidationError(
            "not-an-image", f"{label} has an invalid NIfTI header (dim {ndim}, bitpix {bitpix})", status=400
        )
    if not math.isfinite(vox_offset) or vox_offset < 0:
        raise ImageValidationError("not-an-image", f"{label} has an invalid vox_offset, got {vox_offset}", status=400)
    return _NiftiHeader(
        dims=tuple(int(d) for d in ndim[1 : rank + 1]),
        datatype=int(datatype),
        bitpix=int(bitpix),
        pixdim=tuple(float(p) for p in pixdim[1 : rank + 1]),
        vox_offset=int(vox_offset),
        endian=endian,
    )


def _open_nifti(path: Path) -> IO[bytes]:
    return gzip.open(path, "rb") if path.name.lower().endswith(".gz") else path.open("rb")


def _check_nifti_finite(path: Path, header: _NiftiHeader, *, label: str) -> None:
    """Refuse NaN/Inf float voxels by scanning the file: ITK's reader silently turns NaN into 0."""
    dtype = {16: "f4", 64: "f8"}.get(header.datatype)
    if dtype is None:
        return
    dtype = np.dtype(header.endian + dtype)
    remaining = header.voxels
    with _open_nifti(path) as stream:
        stream.seek(header.vox_offset)
        while remaining:
            count = min(remaining, _CHUNK // dtype.itemsize)
            if not np.isfinite(np.frombuffer(stream.read(count * dtype.itemsize), dtype=dtype)).all():
                raise ImageValidationError("non-finite-voxels", f"{label} holds NaN or infinite voxel values")
            remaining -= count


def _nifti_header_and_size(path: Path, *, label: str, limits: UploadLimits) -> tuple[bytes, int]:
    """Return the first 540 bytes and the (decompressed) size of ``path``; refuse bad gzip or bombs.

    A ``.nii.gz`` is decompressed in full while counting, so an empty, truncated or corrupt gzip
    stream is refused here (``not-an-image``) and more than ``max_total_bytes`` is ``too-large``.
    """
    if not path.name.lower().endswith(".gz"):
        with path.open("rb") as handle:
            return handle.read(540), path.stat().st_size
    head = b""
    size = 0
    try:
        with _open_nifti(path) as stream:
            while chunk := stream.read(_CHUNK):
                if len(head) < 540:
                    head += chunk[: 540 - len(head)]
                size += len(chunk)
                if size > limits.max_total_bytes:
                    raise ImageValidationError(
                        "too-large",
                        f"{label} decompresses to more than {limits.max_total_bytes} bytes",
                        status=413,
                    )
    except (EOFError, OSError, zlib.error) as error:  # gzip.BadGzipFile is an OSError
        raise ImageValidationError(
            "not-an-image", f"{label} is not a complete gzip stream ({error})", status=400
        ) from error
    return head, size


def _ingest_nifti(path: Path, *, label: str, limits: UploadLimits) -> Ingested:
    """Read one NIfTI file, refusing what ITK would read silently wrong.

    ITK zero-fills truncated voxel data, replaces zero/negative/NaN pixdim and turns NaN voxels
    into 0, so the header, the byte count and float voxels are checked here before ITK reads.
    """
    head, size = _nifti_header_and_size(path, label=label, limits=limits)
    header = _parse_nifti_header(head, label=label)
    if header.voxels > limits.max_voxels:
        raise ImageValidationError(
            "too-large", f"{label} holds {header.voxels} voxels, more than {limits.max_voxels}", status=413
        )
    if size < header.expected_bytes:
        raise ImageValidationError(
            "not-an-image",
            f"{label} is truncated: {size} bytes, the header needs {header.expected_bytes}",
            status=400,
        )
    if len(header.dims) < 2 or header.datatype in _NIFTI_VECTOR_TYPES or any(d > 1 for d in header.dims[3:]):
        raise ImageValidationError(
            "unsupported-dimension",
            f"{label} must be a 2D or 3D scalar image, got dimensions {header.dims} "
            f"and NIfTI datatype {header.datatype}",
        )
    # ITK "repairs" zero, negative and NaN pixdim silently, so check the header itself. The third
    # axis is not checked when it is one voxel deep (a 2D image often stores pixdim[3] = 0).
    spatial = header.pixdim[: 3 if len(header.dims) >= 3 and header.dims[2] > 1 else 2]
    if not all(math.isfinite(p) and p > 0 for p in spatial):
        raise ImageValidationError("bad-spacing", f"{label} has voxel spacing {spatial}; it must be positive")
    _check_nifti_finite(path, header, label=label)
    reader = sitk.ImageFileReader()
    reader.SetImageIO("NiftiImageIO")
    reader.SetFileName(str(path))
    try:
        # ITK reads the NIfTI RAS sform/qform and converts it to LPS: the ONE place geometry is
        # converted between conventions anywhere in Registrar.
        image = reader.Execute()
    except RuntimeError as error:
        reason = str(error).replace(str(path), label).strip().splitlines()[-1][:300]
        raise ImageValidationError(
            "not-an-image", f"{label} could not be read as NIfTI: {reason}", status=400
        ) from error
    if image.GetNumberOfComponentsPerPixel() != 1 or image.GetDimension() > 3:
        raise ImageValidationError(
            "unsupported-dimension", f"{label} must be a 2D or 3D scalar image, got {image.GetPixelIDTypeAsString()}"
        )
    if image.GetDimension() == 3 and image.GetSize()[2] == 1:
        image = _collapse_z(image)
    image = _as_float32_if_float(image, label=label)
    _check_geometry(image, label=label)
    kind = "volume" if image.GetDimension() == 3 else "projection"
    meta = _meta_of(image, kind=kind, modality="OT", extra={"source": "nifti"})
    return Ingested(image=image, meta=meta)


def _collapse_z(image: sitk.Image) -> sitk.Image:
    """Drop the one-voxel z axis of a 3D image.

    The 2D direction is the in-plane 2x2 block of the 3D one when that block is orthonormal
    (the image plane contains the x and y axes), else identity: ITK's own collapse strategies
    either fail or keep a sheared block there, and a 2D projection has no patient frame that
    anything downstream relies on.
    """
    extractor = sitk.ExtractImageFilter()
    extractor.SetSize([image.GetSize()[0], image.GetSize()[1], 0])
    extractor.SetIndex([0, 0, 0])
    extractor.SetDirectionCollapseToStrategy(sitk.ExtractImageFilter.DIRECTIONCOLLAPSETOIDENTITY)
    flat = extractor.Execute(image)
    block = np.reshape(image.GetDirection(), (3, 3))[:2, :2]
    if np.allclose(block.T @ block, np.eye(2), atol=1e-6):
        flat.SetDirection(block.ravel().tolist())
    return flat


def _as_float32_if_float(image: sitk.Image, *, label: str) -> sitk.Image:
    """Cast float64 to float32 and refuse non-finite voxels (from scaling); integer images pass unchanged."""
    if image.GetPixelID() not in (sitk.sitkFloat32, sitk.sitkFloat64):
        return image
    if image.GetPixelID() == sitk.sitkFloat64:
        image = sitk.Cast(image, sitk.sitkFloat32)
    if not np.isfinite(sitk.GetArrayViewFromImage(image)).all():
        raise ImageValidationError("non-finite-voxels", f"{label} holds NaN or infinite voxel values")
    return image


def _check_geometry(image: sitk.Image, *, label: str) -> None:
    spacing, origin, direction = image.GetSpacing(), image.GetOrigin(), image.GetDirection()
    if not all(math.isfinite(s) and s > 0 for s in spacing):
        raise ImageValidationError("bad-spacing", f"{label} has voxel spacing {spacing}; it must be positive")
    if not all(math.isfinite(v) for v in (*origin, *direction)):
        raise ImageValidationError("bad-spacing", f"{label} has a non-finite origin or direction")


def _meta_of(
    image: sitk.Image,
    *,
    kind: str,
    modality: str,
    series: str | None = None,
    study: str | None = None,
    frame_of_reference: str | None = None,
    carm: CArmTags | None = None,
    number_of_frames: int = 1,
    extra: dict[str, Any],
) -> ImageMeta:
    return ImageMeta(
        kind=kind,
        modality=modality,
        size=tuple(int(s) for s in image.GetSize()),
        spacing=tuple(float(s) for s in image.GetSpacing()),
        origin=tuple(float(o) for o in image.GetOrigin()),
        direction=tuple(float(d) for d in image.GetDirection()),
        series_instance_uid=series,
        study_instance_uid=study,
        frame_of_reference_uid=frame_of_reference,
        carm=carm,
        number_of_frames=number_of_frames,
        extra=extra,
    )


# --------------------------------------------------------------------------------------- DICOM

_RAW_DATASET_STARTS = (b"\x02\x00", b"\x08\x00", b"\x00\x02", b"\x00\x08")  # group 0002/0008, no preamble
_MEDIA_DIRECTORY = UID("1.2.840.10008.1.3.10")  # DICOMDIR: an index of a CD's files, no image
_UID_TEXT = re.compile(r"[0-9]+(\.[0-9]+)*")  # at most 64 characters
_CODE_TEXT = re.compile(r"[A-Z0-9_ ]{1,16}")  # a DICOM code string (CS)
_PIXEL_KEYWORDS = ("PixelData", "FloatPixelData", "DoubleFloatPixelData")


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


def _read_dicom(path: Path, *, label: str) -> Dataset:
    """Parse one file with pydicom (``force=False``); refuse non-DICOM and cut-short files (400).

    A file without the preamble and ``DICM`` prefix is read only when it starts like a raw
    data set (group 0002 or 0008, either byte order) and then holds a SOP Class UID; without
    file meta its transfer syntax is the encoding pydicom detected.
    """
    not_dicom = ImageValidationError("not-dicom", f"{label} is not a DICOM file", status=400)
    raw = False
    try:
        try:
            ds = pydicom.dcmread(path, force=False)
        except InvalidDicomError:
            with path.open("rb") as handle:
                if handle.read(2) not in _RAW_DATASET_STARTS:
                    raise
            raw = True
            ds = pydicom.dcmread(path, force=True)
        # pydicom converts elements lazily; converting all now makes a damaged element
        # (unknown VR, bad length) fail here instead of wherever it is first read.
        for _ in (*ds.file_meta.iterall(), *ds.iterall()):
            pass
    except InvalidDicomError as error:
        raise not_dicom from error
    # pydicom raises many types (EOFError, struct.error, ValueError, KeyError…) on damaged input.
    except Exception as error:
        raise ImageValidationError(
            "truncated-dicom", f"{label} is cut short or damaged: {type(error).__name__}", status=400
        ) from error
    # Where a file ends inside an element of undefined length (encapsulated pixel data), pydicom
    # warns and returns an empty data set; a file cut elsewhere loses its last elements, which
    # the pixel-data check below catches.
    if len(ds) == 0:
        raise ImageValidationError("truncated-dicom", f"{label} is cut short", status=400)
    if raw and "SOPClassUID" not in ds:
        raise not_dicom
    if raw and "TransferSyntaxUID" not in ds.file_meta:
        implicit, little = ds.original_encoding
        ds.file_meta.TransferSyntaxUID = (
            ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian if little else ExplicitVRBigEndian
        )
    return ds


def _sop_class(ds: Dataset) -> UID:
    """The SOP Class UID from the data set, else from the file meta ('' when neither has one)."""
    return UID(_uid(ds, "SOPClassUID") or _uid(ds.file_meta, "MediaStorageSOPClassUID") or "")


def _numbers(ds: Dataset, keyword: str, *, label: str, count: int) -> tuple[float, ...] | None:
    """``count`` finite numbers from attribute ``keyword``, or None when it is absent or empty."""
    value = ds.get(keyword)
    if value is None or value == "":
        return None
    items = list(value) if isinstance(value, MultiValue | list | tuple) else [value]
    try:
        numbers = tuple(float(v) for v in items)
    except (TypeError, ValueError, OverflowError) as error:
        raise ImageValidationError("bad-geometry", f"{label} has a malformed {keyword}") from error
    if len(numbers) != count or not all(math.isfinite(n) for n in numbers):
        raise ImageValidationError(
            "bad-geometry", f"{label} has a malformed {keyword}: {count} finite numbers expected"
        )
    return numbers


def _count(ds: Dataset, keyword: str, *, label: str, default: int | None = None) -> int:
    """A positive integer attribute (Rows, Columns, NumberOfFrames)."""
    value = _numbers(ds, keyword, label=label, count=1)
    if value is None and default is not None:
        return default
    if value is None or value[0] < 1 or value[0] != int(value[0]):
        shown = "none" if value is None else f"{value[0]:g}"
        raise ImageValidationError("bad-geometry", f"{label} has {keyword} {shown}; it must be a positive integer")
    return int(value[0])


def _check_pixel_module(ds: Dataset, *, label: str) -> None:
    """Refuse files without pixel data, and colour images.

    pydicom stops silently where a file is cut, so an *image* object (its SOP class, from the
    data set or the file meta, is an image storage class, or it has Rows) without pixel data is
    ``truncated-dicom`` (400); a non-image object (a report, a structure set…) is
    ``missing-pixel-data`` (422).
    """
    if not any(keyword in ds for keyword in _PIXEL_KEYWORDS):
        sop_class = _sop_class(ds)
        if "Rows" in ds or not sop_class or "Image" in sop_class.name:
            raise ImageValidationError(
                "truncated-dicom", f"{label} is an image without pixel data (cut short or stripped)", status=400
            )
        raise ImageValidationError("missing-pixel-data", f"{label} ({sop_class.name}) holds no pixel data")
    samples = _numbers(ds, "SamplesPerPixel", label=label, count=1) or (1.0,)
    photometric = _code(ds, "PhotometricInterpretation") or "MONOCHROME2"
    if samples[0] != 1 or photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise ImageValidationError(
            "unsupported-dimension",
            f"{label} is a colour image ({photometric}, {samples[0]:g} samples per pixel); "
            "only greyscale images are supported",
        )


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
        value = _numbers(ds, keyword, label=label, count=1)
        if value is not None and value[0] > 0:
            return value[0]
    return None


def _rescale_of(ds: Dataset | None, *, label: str) -> tuple[float, float]:
    """(slope, intercept) of the modality rescale; RT Dose keeps its slope in DoseGridScaling (Gy)."""
    if ds is None:
        return 1.0, 0.0
    slope = _numbers(ds, "RescaleSlope", label=label, count=1) or _numbers(ds, "DoseGridScaling", label=label, count=1)
    intercept = _numbers(ds, "RescaleIntercept", label=label, count=1)
    return (slope[0] if slope else 1.0), (intercept[0] if intercept else 0.0)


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
    offsets = _numbers(ds, "GridFrameOffsetVector", label=label, count=frames)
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
    ipp = _numbers(position, "ImagePositionPatient", label=label, count=3)
    iop = _numbers(orientation, "ImageOrientationPatient", label=label, count=6)
    if ipp is None or iop is None:
        return None
    slope, intercept = _rescale_of(rescale, label=label)
    return _Plane(
        file=file,
        frame=frame,
        label=label,
        position=np.asarray(ipp),
        orientation=iop,
        pixel_spacing=_numbers(measures, "PixelSpacing", label=label, count=2) if measures is not None else None,
        slice_step=_slice_step(measures, label=label),
        slope=slope,
        intercept=intercept,
    )


def _decode(ds: Dataset, *, label: str, frames: int, rows: int, columns: int) -> np.ndarray:
    """Decode the pixel data to a (frames, rows, columns) array, detecting cut-short data.

    Encapsulated (compressed) syntaxes are decoded by the installed pydicom plugins (pylibjpeg,
    GDCM, Pillow); one that none of them handles is ``unsupported-transfer-syntax``. Native
    pixel data shorter than Rows x Columns x frames is ``truncated-dicom``.
    """
    text = _uid(ds.file_meta, "TransferSyntaxUID")
    if text is None or not UID(text).is_transfer_syntax:
        raise ImageValidationError(
            "unsupported-transfer-syntax", f"{label} has an unknown or malformed transfer syntax {text or ''}"
        )
    syntax = UID(text)
    try:
        decoder = get_decoder(syntax)
    except NotImplementedError:
        decoder = None
    if decoder is None or not decoder.is_available:
        raise ImageValidationError(
            "unsupported-transfer-syntax", f"{label} uses {syntax.name}, which no installed decoder reads"
        )
    try:
        # the decoder, unlike Dataset.pixel_array, keeps no decoded copy inside the data set
        array, _ = decoder.as_array(ds)
    # pydicom and its plugins raise ValueError, RuntimeError, struct.error… on damaged pixel data.
    except Exception as error:
        if syntax.is_compressed:
            raise ImageValidationError(
                "unsupported-transfer-syntax",
                f"{label}: no installed decoder could decode its {syntax.name} pixel data",
            ) from error
        raise ImageValidationError(
            "truncated-dicom", f"{label}: its pixel data is shorter than the header says", status=400
        ) from error
    if array.size != frames * rows * columns:
        raise ImageValidationError(
            "truncated-dicom", f"{label}: decoded {array.size} pixels, the header says {frames * rows * columns}",
            status=400,
        )
    # native byte order: SimpleITK refuses big-endian arrays
    return array.reshape(frames, rows, columns).astype(array.dtype.newbyteorder("="), copy=False)


def _rescaled(raw: np.ndarray, slopes: np.ndarray, intercepts: np.ndarray) -> np.ndarray:
    """Apply per-plane RescaleSlope/Intercept to ``raw`` (planes, rows, columns).

    The result keeps an integer type (the stored one, else int16, else int32) when slopes and
    intercepts are integers and the rescaled range fits; otherwise it is float32.
    """
    if np.all(slopes == 1) and np.all(intercepts == 0) and raw.dtype != np.float64:
        return raw
    integral = np.all(slopes == np.round(slopes)) and np.all(intercepts == np.round(intercepts))
    if integral and raw.dtype.kind in "iu":
        flat = raw.reshape(raw.shape[0], -1)
        low, high = flat.min(axis=1).astype(np.float64), flat.max(axis=1).astype(np.float64)
        bounds = np.concatenate([low * slopes, high * slopes, low * slopes + intercepts, high * slopes + intercepts])
        for dtype in (raw.dtype, np.dtype(np.int16), np.dtype(np.int32)):
            info = np.iinfo(dtype)
            if info.min <= bounds.min() and bounds.max() <= info.max:
                return _affine(raw, slopes, intercepts, dtype)
    return _affine(raw, slopes, intercepts, np.dtype(np.float32))


def _affine(raw: np.ndarray, slopes: np.ndarray, intercepts: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``raw * slope + intercept`` per plane, computed in ``dtype``."""
    shape = (-1, 1, 1)
    return raw.astype(dtype) * slopes.astype(dtype).reshape(shape) + intercepts.astype(dtype).reshape(shape)


def _finite(array: np.ndarray, *, label: str) -> np.ndarray:
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise ImageValidationError("non-finite-voxels", f"{label} holds NaN or infinite pixel values")
    return array


def _text(ds: Dataset, keyword: str, pattern: re.Pattern[str], longest: int) -> str | None:
    """Attribute ``keyword`` as text when it is well formed, else None.

    A damaged length can make one value swallow the next elements (a patient's name among
    them), so only values matching ``pattern`` ever reach metadata or error messages.
    """
    value = ds.get(keyword)
    text = str(value).strip() if value is not None else ""
    return text if len(text) <= longest and pattern.fullmatch(text) else None


def _uid(ds: Dataset, keyword: str) -> str | None:
    return _text(ds, keyword, _UID_TEXT, 64)


def _code(ds: Dataset, keyword: str) -> str | None:
    return _text(ds, keyword, _CODE_TEXT, 16)


def _ingest_dicom(files: list[tuple[Path, str]], *, limits: UploadLimits) -> Ingested:
    """Read the DICOM files of one series: a tomographic volume or one projection file.

    A DICOMDIR among them (the index a CD or a PACS export carries) is skipped.
    """
    read = [(_read_dicom(path, label=label), (path, label)) for path, label in files]
    kept = [(ds, file) for ds, file in read if _sop_class(ds) != _MEDIA_DIRECTORY]
    if not kept:
        raise ImageValidationError("empty-upload", "the upload holds only a DICOMDIR index, no images")
    datasets = [ds for ds, _ in kept]
    files = [file for _, file in kept]
    labels = [label for _, label in files]
    series: dict[str, int] = {}
    for ds in datasets:
        uid = _uid(ds, "SeriesInstanceUID") or ""  # missing and malformed UIDs count as one series
        series[uid] = series.get(uid, 0) + 1
    if len(series) > 1:
        raise ImageValidationError(
            "mixed-series",
            f"the files belong to {len(series)} series; upload one series per image",
            errors=[{"series_instance_uid": uid or None, "files": n} for uid, n in sorted(series.items())],
        )
    shapes = []
    for ds, label in zip(datasets, labels, strict=True):
        _check_pixel_module(ds, label=label)
        shapes.append(
            (
                _count(ds, "NumberOfFrames", label=label, default=1),
                _count(ds, "Rows", label=label),
                _count(ds, "Columns", label=label),
            )
        )
    voxels = sum(math.prod(shape) for shape in shapes)
    if voxels > limits.max_voxels:
        raise ImageValidationError(
            "too-large", f"the series holds {voxels} voxels, more than {limits.max_voxels}", status=413
        )
    planes = [
        _planes_of(ds, file=i, label=label, frames=shape[0])
        for i, (ds, label, shape) in enumerate(zip(datasets, labels, shapes, strict=True))
    ]
    modality = _code(datasets[0], "Modality") or "OT"
    if modality in _PROJECTION_MODALITIES or any(p is None for p in planes):
        if len(datasets) > 1:
            raise ImageValidationError(
                "multiple-projections",
                f"got {len(datasets)} projection files ({modality}); upload one projection file per image",
            )
        return _projection(datasets[0], path=files[0][0], label=labels[0], shape=shapes[0], modality=modality)
    flat = [plane for group in planes for plane in group]
    return _volume(datasets, files=files, planes=flat, shapes=shapes, modality=modality)


def _projection(ds: Dataset, *, path: Path, label: str, shape: tuple[int, int, int], modality: str) -> Ingested:
    """A 2D X-ray image (or a multi-frame stack of them) in detector pixel geometry.

    Spacing is (du, dv) from ImagerPixelSpacing (the detector plane, which the C-arm model
    needs), else PixelSpacing, else 1 mm (recorded as ``extra["pixel_spacing_source"] = "none"``);
    origin (0, 0) and identity direction: a projection has no patient frame of its own.
    A MONOCHROME1 image (brighter pixels displayed darker) is mirrored within its value range,
    so every projection reads the MONOCHROME2 way — as it is displayed, vessels dark in a DSA —
    and ``extra["inverted_monochrome1"]`` records it.
    """
    frames, rows, columns = shape
    slope, intercept = _rescale_of(ds, label=label)
    raw = _decode(ds, label=label, frames=frames, rows=rows, columns=columns)
    pixels = _finite(_rescaled(raw, np.full(frames, slope), np.full(frames, intercept)), label=label)
    inverted = _code(ds, "PhotometricInterpretation") == "MONOCHROME1"
    if inverted:  # low + high - v stays inside [low, high], so the pixel type holds it
        low, high = pixels.min(), pixels.max()
        pixels = (low.astype(np.float64) + high - pixels).astype(pixels.dtype)
    imager = _numbers(ds, "ImagerPixelSpacing", label=label, count=2)
    calibrated = _numbers(ds, "PixelSpacing", label=label, count=2)
    spacing_source = "ImagerPixelSpacing" if imager else "PixelSpacing" if calibrated else "none"
    dv, du = imager or calibrated or (1.0, 1.0)
    if not (dv > 0 and du > 0):
        raise ImageValidationError("bad-spacing", f"{label} has pixel spacing {(dv, du)}; it must be positive")
    tags = {
        keyword: _numbers(ds, keyword, label=label, count=1)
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
    meta = _meta_of(
        frame_image,
        kind="projection",
        modality=modality,
        series=_uid(ds, "SeriesInstanceUID"),
        study=_uid(ds, "StudyInstanceUID"),
        frame_of_reference=_uid(ds, "FrameOfReferenceUID"),
        carm=carm,
        number_of_frames=frames,
        extra=extra,
    )
    return Ingested(image=image, meta=meta, dicom_files=(path,))


def _dicom_extra(ds: Dataset) -> dict[str, Any]:
    """Non-identifying facts about the encoding, kept in ``ImageMeta.extra``."""
    return {
        "source": "dicom",
        "sop_class_uid": _uid(ds, "SOPClassUID"),
        "transfer_syntax_uid": _uid(ds.file_meta, "TransferSyntaxUID"),
        "photometric_interpretation": _code(ds, "PhotometricInterpretation") or "MONOCHROME2",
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
        frames = _decode(ds, label=label, frames=shape[0], rows=rows, columns=columns)
        for keyword in _PIXEL_KEYWORDS:  # hold one encoded and one decoded copy of the series, not two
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
    volume = _finite(_rescaled(raw, slopes, intercepts), label=files[0][1])
    image = sitk.GetImageFromArray(volume)
    image.SetSpacing((dx, dy, step))
    image.SetOrigin(tuple(float(v) for v in ordered[0].position))
    image.SetDirection(tuple(float(v) for v in np.column_stack([row, column, normal]).ravel()))
    first = datasets[0]
    meta = _meta_of(
        image,
        kind="volume",
        modality=modality,
        series=_uid(first, "SeriesInstanceUID"),
        study=_uid(first, "StudyInstanceUID"),
        frame_of_reference=_uid(first, "FrameOfReferenceUID"),
        extra=_dicom_extra(first),
    )
    sorted_files = tuple(dict.fromkeys(files[plane.file][0] for plane in ordered))
    return Ingested(image=image, meta=meta, dicom_files=sorted_files)


# ------------------------------------------------------------------------------- store and DB


def select_frame(image: sitk.Image, *, frame: int) -> sitk.Image:
    """Frame ``frame`` (0-based) of a projection as a 2D image (pixel spacing (du, dv) mm).

    A 2D image is its own frame 0; a 3D multi-frame stack (columns, rows, frames) gives its
    ``frame``-th plane.
    """
    frames = 1 if image.GetDimension() == 2 else image.GetSize()[2]
    if not 0 <= frame < frames:
        msg = f"frame must be in [0, {frames - 1}], got {frame}"
        raise ValueError(msg)
    return image if image.GetDimension() == 2 else image[:, :, frame]


def save_canonical(image: sitk.Image, path: Path) -> None:
    """Store ``image`` losslessly as MetaImage (``.mha``: full direction, raw pixels).

    Uncompressed on purpose: zlib on the canonical copy took ~60 s and ~1.8× the voxel data in extra
    memory for a 1 GiB noisy upload (benchmarks/uploads.py), and the copy is read back by every job.
    Written to a sibling temporary file and renamed, so a crash never leaves a partial copy.
    """
    if path.suffix.lower() != ".mha":
        msg = f"the canonical copy must be a .mha file, got {path.name}"
        raise ValueError(msg)
    partial = path.with_name(f".{path.stem}.partial.mha")
    sitk.WriteImage(image, str(partial), useCompression=False)
    partial.replace(path)


def load_canonical(path: Path) -> sitk.Image:
    """Read a copy written by :func:`save_canonical`."""
    return sitk.ReadImage(str(path))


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
