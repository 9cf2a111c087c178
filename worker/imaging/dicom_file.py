"""One DICOM file: parse it, read its attributes safely, decode its pixel data.

Attribute values reach metadata or messages only when well formed (a damaged length can make one
value swallow the next elements, a patient's name among them). Pixel arrays come out as
(frames, rows, columns) in native byte order.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pydicom
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError
from pydicom.multival import MultiValue
from pydicom.pixels import get_decoder
from pydicom.uid import UID, ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian

from worker.imaging.canonical import all_finite
from worker.imaging.errors import ImageValidationError, UploadLimits

_RAW_DATASET_STARTS = (b"\x02\x00", b"\x08\x00", b"\x00\x02", b"\x00\x08")  # group 0002/0008, no preamble
MEDIA_DIRECTORY = UID("1.2.840.10008.1.3.10")  # DICOMDIR: an index of a CD's files, no image
_UID_TEXT = re.compile(r"[0-9]+(\.[0-9]+)*")  # at most 64 characters
_CODE_TEXT = re.compile(r"[A-Z0-9_ ]{1,16}")  # a DICOM code string (CS)
PIXEL_KEYWORDS = ("PixelData", "FloatPixelData", "DoubleFloatPixelData")

def read_dataset(path: Path, *, label: str) -> Dataset:
    """Parse one file with pydicom (``force=False``); refuse non-DICOM and cut-short files.

    A file without the preamble and ``DICM`` prefix is read only when it starts like a raw
    data set (group 0002 or 0008, either byte order) and then holds a SOP Class UID; without
    file meta its transfer syntax is the encoding pydicom detected.
    """
    not_dicom = ImageValidationError("not-dicom", f"{label} is not a DICOM file")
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
            "truncated-dicom", f"{label} is cut short or damaged: {type(error).__name__}"
        ) from error
    # Where a file ends inside an element of undefined length (encapsulated pixel data), pydicom
    # warns and returns an empty data set; a file cut elsewhere loses its last elements, which
    # the pixel-data check below catches.
    if len(ds) == 0:
        raise ImageValidationError("truncated-dicom", f"{label} is cut short")
    if raw and "SOPClassUID" not in ds:
        raise not_dicom
    if raw and "TransferSyntaxUID" not in ds.file_meta:
        implicit, little = ds.original_encoding
        ds.file_meta.TransferSyntaxUID = (
            ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian if little else ExplicitVRBigEndian
        )
    return ds


def sop_class_of(ds: Dataset) -> UID:
    """The SOP Class UID from the data set, else from the file meta ('' when neither has one)."""
    return UID(uid_of(ds, "SOPClassUID") or uid_of(ds.file_meta, "MediaStorageSOPClassUID") or "")


def numbers_of(ds: Dataset, keyword: str, *, label: str, count: int) -> tuple[float, ...] | None:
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


def count_of(ds: Dataset, keyword: str, *, label: str, default: int | None = None) -> int:
    """A positive integer attribute (Rows, Columns, NumberOfFrames)."""
    value = numbers_of(ds, keyword, label=label, count=1)
    if value is None and default is not None:
        return default
    if value is None or value[0] < 1 or value[0] != int(value[0]):
        shown = "none" if value is None else f"{value[0]:g}"
        raise ImageValidationError("bad-geometry", f"{label} has {keyword} {shown}; it must be a positive integer")
    return int(value[0])


def check_pixel_module(ds: Dataset, *, label: str) -> None:
    """Refuse files without pixel data, and colour images.

    pydicom stops silently where a file is cut, so an *image* object (its SOP class, from the
    data set or the file meta, is an image storage class, or it has Rows) without pixel data is
    ``truncated-dicom``; a non-image object (a report, a structure set…) is
    ``missing-pixel-data``.
    """
    if not any(keyword in ds for keyword in PIXEL_KEYWORDS):
        sop_class = sop_class_of(ds)
        if "Rows" in ds or not sop_class or "Image" in sop_class.name:
            raise ImageValidationError(
                "truncated-dicom", f"{label} is an image without pixel data (cut short or stripped)"
            )
        raise ImageValidationError("missing-pixel-data", f"{label} ({sop_class.name}) holds no pixel data")
    samples = numbers_of(ds, "SamplesPerPixel", label=label, count=1) or (1.0,)
    photometric = code_of(ds, "PhotometricInterpretation") or "MONOCHROME2"
    if samples[0] != 1 or photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise ImageValidationError(
            "unsupported-dimension",
            f"{label} is a colour image ({photometric}, {samples[0]:g} samples per pixel); "
            "only greyscale images are supported",
        )



def rescale_of(ds: Dataset | None, *, label: str) -> tuple[float, float]:
    """(slope, intercept) of the modality rescale; RT Dose keeps its slope in DoseGridScaling (Gy)."""
    if ds is None:
        return 1.0, 0.0
    slope = numbers_of(ds, "RescaleSlope", label=label, count=1) or numbers_of(ds, "DoseGridScaling", label=label, count=1)
    intercept = numbers_of(ds, "RescaleIntercept", label=label, count=1)
    return (slope[0] if slope else 1.0), (intercept[0] if intercept else 0.0)


def _check_encoded_size(ds: Dataset, *, syntax: UID, label: str, pixels: int, limits: UploadLimits) -> None:
    """Refuse pixel data that cannot hold ``pixels`` values, before any decoder allocates for them.

    Native data must be at least ``pixels`` × BitsAllocated / 8 bytes (``truncated-dicom``);
    encapsulated data may expand at most ``max_zip_ratio`` times beyond ``ratio_exempt_bytes``
    (``decompression-bomb``): a few KB of JPEG-LS, JPEG 2000 or RLE would otherwise decode to
    whatever Rows × Columns × frames says.
    """
    bits = count_of(ds, "BitsAllocated", label=label, default=0)
    if bits not in (1, 8, 16, 32, 64):
        raise ImageValidationError("bad-geometry", f"{label} has BitsAllocated {bits}; it must be 1, 8, 16, 32 or 64")
    decoded = -(-pixels * bits // 8)
    keyword = next(k for k in PIXEL_KEYWORDS if k in ds)
    encoded = len(ds[keyword].value or b"")
    if not syntax.is_encapsulated:
        if encoded < decoded:
            raise ImageValidationError(
                "truncated-dicom", f"{label}: its pixel data holds {encoded} bytes, the header needs {decoded}"
            )
    elif decoded > max(limits.max_zip_ratio * encoded, limits.ratio_exempt_bytes):
        raise ImageValidationError(
            "decompression-bomb",
            f"{label}: {encoded} bytes of {syntax.name} pixel data would decode to {decoded} bytes, "
            f"more than {limits.max_zip_ratio:g} times as many",
        )


def decode_frames(
    ds: Dataset, *, label: str, frames: int, rows: int, columns: int, limits: UploadLimits
) -> np.ndarray:
    """Decode the pixel data to a (frames, rows, columns) array, detecting cut-short data.

    Encapsulated (compressed) syntaxes are decoded by the installed pydicom plugins (pylibjpeg,
    GDCM, Pillow); one that none of them handles is ``unsupported-transfer-syntax``. Native
    pixel data shorter than Rows x Columns x frames is ``truncated-dicom``; encapsulated data is
    bounded by ``limits.max_zip_ratio`` (see :func:`_check_encoded_size`). A decoder may still
    crash the process on hostile data (GDCM aborts on some junk JPEG 2000): callers run this in a
    disposable process.
    """
    text = uid_of(ds.file_meta, "TransferSyntaxUID")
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
    _check_encoded_size(ds, syntax=syntax, label=label, pixels=frames * rows * columns, limits=limits)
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
            "truncated-dicom", f"{label}: its pixel data is shorter than the header says"
        ) from error
    if array.size != frames * rows * columns:
        raise ImageValidationError(
            "truncated-dicom", f"{label}: decoded {array.size} pixels, the header says {frames * rows * columns}",
        )
    # native byte order (SimpleITK refuses big-endian arrays), and writable for in-place rescaling
    array = array.reshape(frames, rows, columns).astype(array.dtype.newbyteorder("="), copy=False)
    return array if array.flags.writeable else array.copy()


def rescaled(raw: np.ndarray, slopes: np.ndarray, intercepts: np.ndarray) -> np.ndarray:
    """Apply per-plane RescaleSlope/Intercept to ``raw`` (planes, rows, columns).

    The result keeps an integer type (the stored one, else int16, else int32) when slopes and
    intercepts are integers and the rescaled range fits; otherwise it is float32. ``raw`` is
    rescaled in place when the type stays (the caller owns it), else into one new array.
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
    """``raw * slope + intercept`` per plane, computed in ``dtype``: in place when ``raw`` is ``dtype`` already."""
    shape = (-1, 1, 1)
    out = raw.astype(dtype, copy=False)
    out *= slopes.astype(dtype).reshape(shape)
    out += intercepts.astype(dtype).reshape(shape)
    return out


def finite(array: np.ndarray, *, label: str) -> np.ndarray:
    if not all_finite(array):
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


def uid_of(ds: Dataset, keyword: str) -> str | None:
    return _text(ds, keyword, _UID_TEXT, 64)


def code_of(ds: Dataset, keyword: str) -> str | None:
    return _text(ds, keyword, _CODE_TEXT, 16)

