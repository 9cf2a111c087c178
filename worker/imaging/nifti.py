"""NIfTI-1 (``.nii``, ``.nii.gz``) to an ITK/LPS image, refusing what ITK would read wrong.

NIfTI stores geometry in RAS; ITK's NIfTI reader converts it to LPS. That reader, in
:func:`read_nifti`, is the one place in Registrar where a coordinate convention is converted.
"""

from __future__ import annotations

import gzip
import math
import struct
import sys
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import SimpleITK as sitk

from worker.imaging.canonical import (
    Geometry,
    Ingested,
    all_finite,
    image_meta,
    save_canonical,
    save_canonical_voxels,
)
from worker.imaging.errors import ImageValidationError, UploadLimits
from worker.imaging.meta import ImageMeta

_NIFTI2_MAGIC = b"n+2\0\r\n\x1a\n"
_NIFTI_VECTOR_TYPES = frozenset({32, 128, 1792, 2048, 2304})  # complex64, RGB24, complex128, complex256, RGBA32
_CHUNK = 1 << 20


def is_nifti_name(path: Path) -> bool:
    """``.nii`` or ``.nii.gz``, any case."""
    return path.name.lower().endswith((".nii", ".nii.gz"))


# bits per voxel of each NIfTI datatype code (nifti1.h); 1 (binary) and 0 (unknown) are refused
_DATATYPE_BITS = {
    2: 8,  # uint8
    4: 16,  # int16
    8: 32,  # int32
    16: 32,  # float32
    32: 64,  # complex64
    64: 64,  # float64
    128: 24,  # RGB24
    256: 8,  # int8
    512: 16,  # uint16
    768: 32,  # uint32
    1024: 64,  # int64
    1280: 64,  # uint64
    1536: 128,  # float128
    1792: 128,  # complex128
    2048: 256,  # complex256
    2304: 32,  # RGBA32
}
_FLOAT_TYPES = {16: "f4", 64: "f8"}
_QUATERNION_TOLERANCE = 1e-2  # b² + c² + d² may exceed 1 by this much (rounding in writers)


@dataclass(frozen=True)
class _NiftiHeader:
    """The fields of a NIfTI-1 header that decide how many bytes follow and where they lie.

    ``quatern``/``qoffset`` are the qform's (b, c, d) and offset (RAS mm), ``srow`` the sform's
    three rows (RAS mm); each form is used by a reader only when its code is positive.
    """

    dims: tuple[int, ...]  # dim[1..dim[0]]
    datatype: int
    pixdim: tuple[float, ...]  # pixdim[1..dim[0]]
    vox_offset: int
    endian: str  # "<" or ">", as struct and numpy spell it
    qform_code: int
    sform_code: int
    quatern: tuple[float, float, float]
    qoffset: tuple[float, float, float]
    srow: tuple[float, ...]  # 12 values, row-major

    @property
    def voxels(self) -> int:
        return math.prod(self.dims)

    @property
    def voxel_bytes(self) -> int:
        """Bytes per voxel, from the datatype (the header's bitpix has been checked against it)."""
        return _DATATYPE_BITS[self.datatype] // 8

    @property
    def expected_bytes(self) -> int:
        return self.vox_offset + self.voxels * self.voxel_bytes


def _parse_nifti_header(raw: bytes, *, label: str) -> _NiftiHeader:
    """Decode the NIfTI-1 header at the start of ``raw`` (either byte order); refuse NIfTI-2."""
    not_nifti = ImageValidationError("not-an-image", f"{label} is not a NIfTI file")
    if len(raw) < 348:
        raise not_nifti
    for endian in "<>":
        sizeof_hdr = struct.unpack_from(endian + "i", raw, 0)[0]
        if sizeof_hdr == 348:
            if raw[344:348] == b"ni1\0":
                raise ImageValidationError(
                    "not-an-image", f"{label} is a two-file NIfTI (.hdr/.img); upload a single .nii"
                )
            if raw[344:348] != b"n+1\0":
                raise not_nifti
            ndim = struct.unpack_from(endian + "8h", raw, 40)
            datatype, bitpix = struct.unpack_from(endian + "2h", raw, 70)
            pixdim = struct.unpack_from(endian + "8f", raw, 76)
            vox_offset = struct.unpack_from(endian + "f", raw, 108)[0]
            qform_code, sform_code = struct.unpack_from(endian + "2h", raw, 252)
            quatern_offset = struct.unpack_from(endian + "6f", raw, 256)
            srow = struct.unpack_from(endian + "12f", raw, 280)
            break
        if sizeof_hdr == 540 and raw[4:12] == _NIFTI2_MAGIC:
            # ITK's reader here is NIfTI-1 only: it would read a NIfTI-2 file's fields at NIfTI-1
            # offsets, past every check made on the NIfTI-2 header.
            raise ImageValidationError("not-an-image", f"{label} is a NIfTI-2 file; save it as NIfTI-1")
    else:
        raise not_nifti
    rank = ndim[0]
    if not 1 <= rank <= 7 or any(d < 1 for d in ndim[1 : rank + 1]):
        raise ImageValidationError("not-an-image", f"{label} has an invalid NIfTI header (dim {list(ndim)})")
    if datatype not in _DATATYPE_BITS:
        raise ImageValidationError("not-an-image", f"{label} has an unsupported NIfTI datatype {datatype}")
    if bitpix != _DATATYPE_BITS[datatype]:
        raise ImageValidationError(
            "not-an-image",
            f"{label} has bitpix {bitpix}, but its NIfTI datatype {datatype} has {_DATATYPE_BITS[datatype]} bits",
        )
    if not math.isfinite(vox_offset) or vox_offset < 0:
        raise ImageValidationError("not-an-image", f"{label} has an invalid vox_offset, got {vox_offset}")
    return _NiftiHeader(
        dims=tuple(int(d) for d in ndim[1 : rank + 1]),
        datatype=int(datatype),
        pixdim=tuple(float(p) for p in pixdim[1 : rank + 1]),
        vox_offset=int(vox_offset),
        endian=endian,
        qform_code=int(qform_code),
        sform_code=int(sform_code),
        quatern=tuple(float(v) for v in quatern_offset[:3]),
        qoffset=tuple(float(v) for v in quatern_offset[3:]),
        srow=tuple(float(v) for v in srow),
    )


def _check_orientation(header: _NiftiHeader, *, label: str) -> None:
    """Refuse a qform or sform (whichever the header declares) that is non-finite or degenerate.

    ITK silently substitutes a default orientation for such a form, so the image would land in
    the wrong place: the qform needs finite values and b² + c² + d² ≤ 1 (a unit quaternion), the
    sform a finite, non-singular 3x3 matrix.
    """
    if header.qform_code > 0:
        if not all(math.isfinite(v) for v in (*header.quatern, *header.qoffset)):
            raise ImageValidationError("bad-geometry", f"{label} has a non-finite qform (quaternion or offset)")
        if sum(v * v for v in header.quatern) > 1 + _QUATERNION_TOLERANCE:
            raise ImageValidationError("bad-geometry", f"{label} has a degenerate qform: b² + c² + d² exceeds 1")
    if header.sform_code > 0:
        if not all(math.isfinite(v) for v in header.srow):
            raise ImageValidationError("bad-geometry", f"{label} has a non-finite sform")
        matrix = np.reshape(header.srow, (3, 4))[:, :3]
        norms = np.linalg.norm(matrix, axis=0)
        if not norms.all() or abs(np.linalg.det(matrix)) <= 1e-6 * float(np.prod(norms)):
            raise ImageValidationError("bad-geometry", f"{label} has a degenerate (singular) sform")


def _check_finite_voxels(path: Path, header: _NiftiHeader, *, label: str) -> None:
    """Refuse NaN/Inf float voxels by scanning the file: ITK's reader silently turns NaN into 0.

    Read 1 MiB at a time (a memory map would add the whole file to the process's resident set).
    """
    code = _FLOAT_TYPES.get(header.datatype)
    if code is None:
        return
    dtype = np.dtype(header.endian + code)
    remaining = header.voxels * dtype.itemsize
    with path.open("rb") as handle:
        handle.seek(header.vox_offset)
        while remaining > 0:
            chunk = handle.read(min(remaining, _CHUNK))
            if len(chunk) % dtype.itemsize or not chunk:  # the size was checked: only a file changed meanwhile
                raise ImageValidationError("not-an-image", f"{label} is truncated")
            if not np.isfinite(np.frombuffer(chunk, dtype=dtype)).all():
                raise ImageValidationError("non-finite-voxels", f"{label} holds NaN or infinite voxel values")
            remaining -= len(chunk)


def _gzip_error(label: str, error: BaseException) -> ImageValidationError:
    return ImageValidationError("not-an-image", f"{label} is not a complete gzip stream ({type(error).__name__})")


def _head(path: Path, *, label: str) -> bytes:
    """The first 540 bytes of the (decompressed) file: room for a NIfTI-1 header, or a NIfTI-2 one to refuse."""
    try:
        with gzip.open(path, "rb") if _is_gzip(path) else path.open("rb") as stream:
            return stream.read(540)
    except (EOFError, OSError, zlib.error) as error:  # gzip.BadGzipFile is an OSError
        raise _gzip_error(label, error) from error


def _is_gzip(path: Path) -> bool:
    return path.name.lower().endswith(".gz")


def _decompress(path: Path, *, needed: int, workdir: Path, label: str, limits: UploadLimits) -> Path:
    """Decompress a ``.nii.gz`` once, in one pass, keeping its first ``needed`` bytes in ``workdir``.

    The header has already bounded ``needed`` (``max_voxels``, ``max_total_bytes``). The rest of
    the stream is read and dropped, so a truncated or corrupt stream (bad CRC) is still refused
    (``not-an-image``). Expanding more than ``max_zip_ratio`` times the compressed size beyond
    ``ratio_exempt_bytes`` is ``decompression-bomb``, more than ``max_total_bytes`` ``too-large``:
    both stop the stream the moment it crosses them.
    """
    ratio_limit = max(limits.max_zip_ratio * path.stat().st_size, limits.ratio_exempt_bytes)
    workdir.mkdir(parents=True, exist_ok=True)
    target = workdir / "decompressed.nii"
    size = 0
    try:
        with gzip.open(path, "rb") as stream, target.open("xb") as sink:
            while chunk := stream.read(_CHUNK):
                if size < needed:
                    sink.write(chunk[: needed - size])
                size += len(chunk)
                if size > limits.max_total_bytes:
                    raise ImageValidationError(
                        "too-large", f"{label} decompresses to more than {limits.max_total_bytes} bytes"
                    )
                if size > ratio_limit:
                    raise ImageValidationError(
                        "decompression-bomb",
                        f"{label} expands more than {limits.max_zip_ratio:g} times its compressed size",
                    )
    except (EOFError, OSError, zlib.error) as error:
        target.unlink(missing_ok=True)
        raise _gzip_error(label, error) from error
    except BaseException:
        target.unlink(missing_ok=True)
        raise
    return target


def read_nifti(path: Path, *, label: str, workdir: Path, limits: UploadLimits) -> Ingested:
    """Read one NIfTI file, refusing what ITK would read silently wrong (see :func:`_checked`)."""
    with _checked(path, label=label, workdir=workdir, limits=limits) as (plain, _):
        return _read_with_itk(plain, label=label)


def nifti_to_canonical(path: Path, *, dest: Path, label: str, workdir: Path, limits: UploadLimits) -> ImageMeta:
    """Validate one NIfTI file as :func:`read_nifti` does, then create folder ``dest`` holding its canonical copy
    ``image.mha`` (on a refusal ``dest`` is not created).

    A 3D little-endian NIfTI of a datatype ITK reads unchanged (no scaling; see :data:`_COPIED_AS`) keeps
    its voxel bytes: ITK reads only the header's geometry (the one RAS→LPS conversion) and the file itself
    (or a ``.nii.gz``'s decompressed copy) is moved into ``dest`` as the copy's voxel data
    (:func:`save_canonical_voxels`): neither decoded nor held in memory, like DICOM originals it is
    consumed. Anything else is read by ITK and saved. The same image comes out either way
    (``tests/imaging/test_nifti_canonical.py``).
    """
    with _checked(path, label=label, workdir=workdir, limits=limits) as (plain, header):
        information = _copyable_information(plain, header)
        if information is not None:
            _check_geometry(information, label=label)
            dest.mkdir(parents=True)
            save_canonical_voxels(
                information,
                pixel_id=information.GetPixelID(),
                source=plain,
                offset=header.vox_offset,
                path=dest / "image.mha",
            )
            return image_meta(information, kind="volume", modality="OT", extra={"source": "nifti"})
        ingested = _read_with_itk(plain, label=label)
        dest.mkdir(parents=True)
        save_canonical(ingested.image, dest / "image.mha")
        return ingested.meta


#: NIfTI datatypes whose voxels ITK reads as they are stored, and the pixel type it reads them as.
_COPIED_AS = {
    2: sitk.sitkUInt8,
    4: sitk.sitkInt16,
    8: sitk.sitkInt32,
    16: sitk.sitkFloat32,
    256: sitk.sitkInt8,
    512: sitk.sitkUInt16,
    768: sitk.sitkUInt32,
}


def _copyable_information(plain: Path, header: _NiftiHeader) -> sitk.ImageFileReader | None:
    """ITK's reader holding the geometry of ``plain`` when its voxel bytes are the canonical copy's, else ``None``.

    They are for a 3D volume (more than one slice) stored little-endian in a :data:`_COPIED_AS` datatype that
    ITK does not rescale: when the header's ``scl_slope``/``scl_inter`` apply, ITK reads floats instead, and
    the pixel type it reports tells.
    """
    if header.endian != "<" or sys.byteorder != "little" or header.datatype not in _COPIED_AS:
        return None
    if len(header.dims) != 3 or header.dims[2] < 2:
        return None
    reader = sitk.ImageFileReader()
    reader.SetImageIO("NiftiImageIO")
    reader.SetFileName(str(plain))
    try:
        reader.ReadImageInformation()
    except RuntimeError:
        return None  # the full read says why
    if reader.GetDimension() != 3 or reader.GetNumberOfComponents() != 1:
        return None
    if reader.GetPixelID() != _COPIED_AS[header.datatype] or tuple(reader.GetSize()) != header.dims:
        return None
    return reader


@contextmanager
def _checked(path: Path, *, label: str, workdir: Path, limits: UploadLimits) -> Iterator[tuple[Path, _NiftiHeader]]:
    """The NIfTI file's uncompressed bytes (``path``, or a ``.nii.gz``'s decompressed copy) and its header,
    once everything ITK would read silently wrong has been refused.

    ITK zero-fills truncated voxel data, sizes the data from the datatype whatever bitpix says,
    replaces zero/negative/NaN pixdim and non-finite or degenerate qform/sform, and turns NaN
    voxels into 0, so the header, the byte count and float voxels are checked here before ITK
    reads (and allocates). A ``.nii.gz`` is decompressed once — only as many bytes as its checked
    header declares — into ``workdir``, and that copy is removed on leaving.
    """
    header = _parse_nifti_header(_head(path, label=label), label=label)
    _check_header(header, label=label, limits=limits)
    plain = path
    if _is_gzip(path):
        plain = _decompress(path, needed=header.expected_bytes, workdir=workdir, label=label, limits=limits)
    try:
        size = plain.stat().st_size
        if size < header.expected_bytes:
            raise ImageValidationError(
                "not-an-image", f"{label} is truncated: {size} bytes, the header needs {header.expected_bytes}"
            )
        _check_finite_voxels(plain, header, label=label)
        yield plain, header
    finally:
        if plain != path:
            plain.unlink(missing_ok=True)


def _check_header(header: _NiftiHeader, *, label: str, limits: UploadLimits) -> None:
    """Everything the header alone decides: size limits, dimensions, spacing, orientation."""
    if header.voxels > limits.max_voxels:
        raise ImageValidationError("too-large", f"{label} holds {header.voxels} voxels, more than {limits.max_voxels}")
    if header.expected_bytes > limits.max_total_bytes:
        raise ImageValidationError(
            "too-large", f"{label} declares {header.expected_bytes} bytes, more than {limits.max_total_bytes}"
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
    _check_orientation(header, label=label)


def _read_with_itk(path: Path, *, label: str) -> Ingested:
    reader = sitk.ImageFileReader()
    reader.SetImageIO("NiftiImageIO")
    reader.SetFileName(str(path))
    try:
        # ITK reads the NIfTI RAS sform/qform and converts it to LPS: the ONE place geometry is
        # converted between conventions anywhere in Registrar.
        image = reader.Execute()
    except RuntimeError as error:
        reason = str(error).replace(str(path), label).strip().splitlines()[-1][:300]
        raise ImageValidationError("not-an-image", f"{label} could not be read as NIfTI: {reason}") from error
    if image.GetNumberOfComponentsPerPixel() != 1 or image.GetDimension() > 3:
        raise ImageValidationError(
            "unsupported-dimension", f"{label} must be a 2D or 3D scalar image, got {image.GetPixelIDTypeAsString()}"
        )
    if image.GetDimension() == 3 and image.GetSize()[2] == 1:
        image = _collapse_z(image)
    image = _as_float32_if_float(image, label=label)
    _check_geometry(image, label=label)
    kind = "volume" if image.GetDimension() == 3 else "projection"
    meta = image_meta(image, kind=kind, modality="OT", extra={"source": "nifti"})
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
    if not all_finite(sitk.GetArrayViewFromImage(image)):
        raise ImageValidationError("non-finite-voxels", f"{label} holds NaN or infinite voxel values")
    return image


def _check_geometry(image: Geometry, *, label: str) -> None:
    spacing, origin, direction = image.GetSpacing(), image.GetOrigin(), image.GetDirection()
    if not all(math.isfinite(s) and s > 0 for s in spacing):
        raise ImageValidationError("bad-spacing", f"{label} has voxel spacing {spacing}; it must be positive")
    if not all(math.isfinite(v) for v in (*origin, *direction)):
        raise ImageValidationError("bad-spacing", f"{label} has a non-finite origin or direction")
