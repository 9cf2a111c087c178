"""NIfTI-1/NIfTI-2 (``.nii``, ``.nii.gz``) to an ITK/LPS image, refusing what ITK would read wrong.

NIfTI stores geometry in RAS; ITK's NIfTI reader converts it to LPS. That reader, in
:func:`read_nifti`, is the one place in Registrar where a coordinate convention is converted.
"""

from __future__ import annotations

import gzip
import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
import SimpleITK as sitk

from worker.imaging.canonical import Ingested, image_meta
from worker.imaging.errors import ImageValidationError, UploadLimits

_NIFTI2_MAGIC = b"n+2\0\r\n\x1a\n"
_NIFTI_VECTOR_TYPES = frozenset({32, 128, 1792, 2048, 2304})  # complex64, RGB24, complex128, complex256, RGBA32
_CHUNK = 1 << 20


def is_nifti_name(path: Path) -> bool:
    """``.nii`` or ``.nii.gz``, any case."""
    return path.name.lower().endswith((".nii", ".nii.gz"))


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
            "not-an-image", f"{label} has an invalid NIfTI header (dim {ndim}, bitpix {bitpix})"
        )
    if not math.isfinite(vox_offset) or vox_offset < 0:
        raise ImageValidationError("not-an-image", f"{label} has an invalid vox_offset, got {vox_offset}")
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
                    )
    except (EOFError, OSError, zlib.error) as error:  # gzip.BadGzipFile is an OSError
        raise ImageValidationError(
            "not-an-image", f"{label} is not a complete gzip stream ({error})"
        ) from error
    return head, size


def read_nifti(path: Path, *, label: str, limits: UploadLimits) -> Ingested:
    """Read one NIfTI file, refusing what ITK would read silently wrong.

    ITK zero-fills truncated voxel data, replaces zero/negative/NaN pixdim and turns NaN voxels
    into 0, so the header, the byte count and float voxels are checked here before ITK reads.
    """
    head, size = _nifti_header_and_size(path, label=label, limits=limits)
    header = _parse_nifti_header(head, label=label)
    if header.voxels > limits.max_voxels:
        raise ImageValidationError(
            "too-large", f"{label} holds {header.voxels} voxels, more than {limits.max_voxels}"
        )
    if size < header.expected_bytes:
        raise ImageValidationError(
            "not-an-image",
            f"{label} is truncated: {size} bytes, the header needs {header.expected_bytes}",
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
            "not-an-image", f"{label} could not be read as NIfTI: {reason}"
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
    if not np.isfinite(sitk.GetArrayViewFromImage(image)).all():
        raise ImageValidationError("non-finite-voxels", f"{label} holds NaN or infinite voxel values")
    return image


def _check_geometry(image: sitk.Image, *, label: str) -> None:
    spacing, origin, direction = image.GetSpacing(), image.GetOrigin(), image.GetDirection()
    if not all(math.isfinite(s) and s > 0 for s in spacing):
        raise ImageValidationError("bad-spacing", f"{label} has voxel spacing {spacing}; it must be positive")
    if not all(math.isfinite(v) for v in (*origin, *direction)):
        raise ImageValidationError("bad-spacing", f"{label} has a non-finite origin or direction")

