"""A hostile upload corpus against the real API: every request a 4xx problem, the API unharmed.

About 700 lines because most of it is the corpus itself: one builder per hostile case, one table.

Categories (issue 12): NIfTI header fuzz (bitpix/datatype mismatch, huge declared dimensions in a
small .nii.gz, NaN or degenerate qform/sform, NIfTI-2 (refused: ITK here reads NIfTI-1 only)), DICOM truncations, absurd Rows/Columns/
frames, bogus JPEG 2000 / JPEG-LS / RLE / JPEG fragments (one junk JPEG 2000 codestream makes
GDCM abort its process, one made pydicom 3.0.2 loop forever), deep sequences,
huge private tags, degenerate orientation, NaN strings; zips with slips, links, 100 000 entries,
nesting, encryption, ratio bombs, long and deep names, duplicates; and multipart misuse.

After each request: a problem+json 4xx, ``/healthz`` answers, the staging folder is empty and no
image row or folder appeared. After the corpus: the API process is the same one, its peak RSS
(VmHWM) stayed under 1.5 GiB, no ingest child is left, and the client's file names (all of them
``DOE^JOHN…``, as a PACS export names files after the patient) never reached a problem or the log.
"""

from __future__ import annotations

import gzip
import io
import math
import stat
import struct
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom import uid

from tests.integration.hostile import PEAK_RSS_LIMIT, assert_refused, peak_rss_bytes, state
from tests.integration.stack import descendants
from tests.phantoms.dicom import write_dicom_series, write_encapsulated
from tests.privacy import CLIENT_FILE_NAME

pytestmark = pytest.mark.integration

NAME = CLIENT_FILE_NAME  # what a client's file names look like: the patient's name and birth date
JUNK_J2K = b"\xff\x4f\xff\x51" + bytes(range(256)) * 4  # SOC + SIZ markers, then garbage: GDCM aborts
JP2_BOX = b"\x00\x00\x00\x0cjP  \r\n\x87\n" + bytes(200)  # a JP2 signature box, then a box of length 0


# ----------------------------------------------------------------------------------- builders


@dataclass(frozen=True)
class Base:
    """Valid inputs the cases damage: a NIfTI-1 volume and a CT series (16 x 16 int16 slices)."""

    nifti: bytes
    ct: list[bytes]
    folder: Path


def _nifti1(base: Base, body: bytes | None = None, **fields) -> bytes:
    """The base NIfTI-1 file with header ``fields`` overwritten (and the voxel data replaced by ``body``)."""
    layout = {
        "sizeof_hdr": ("<i", 0),
        "dim": ("<8h", 40),
        "datatype": ("<h", 70),
        "bitpix": ("<h", 72),
        "pixdim": ("<8f", 76),
        "vox_offset": ("<f", 108),
        "qform_code": ("<h", 252),
        "sform_code": ("<h", 254),
        "quatern": ("<3f", 256),
        "qoffset": ("<3f", 268),
        "srow_x": ("<4f", 280),
        "srow_y": ("<4f", 296),
        "srow_z": ("<4f", 312),
        "magic": ("<4s", 344),
    }
    data = bytearray(base.nifti if body is None else base.nifti[:352] + body)
    for name, value in fields.items():
        fmt, offset = layout[name]
        struct.pack_into(fmt, data, offset, *(value if isinstance(value, tuple) else (value,)))
    return bytes(data)


def _nifti2(*, datatype=16, bitpix=32, dims=(8, 8, 4), qform_code=1, quatern=(0.0, 0.0, 0.0), body=None) -> bytes:
    """A NIfTI-2 file (540-byte header, data at 544) with 1 mm voxels and an identity sform."""
    header = bytearray(544)
    struct.pack_into("<i8s2h", header, 0, 540, b"n+2\0\r\n\x1a\n", datatype, bitpix)
    struct.pack_into("<8q", header, 16, len(dims), *dims, *([1] * (7 - len(dims))))
    struct.pack_into("<8d", header, 104, 1.0, *([1.0] * len(dims)), *([0.0] * (7 - len(dims))))
    struct.pack_into("<q", header, 168, 544)
    struct.pack_into("<2i", header, 344, qform_code, 1)
    struct.pack_into("<6d", header, 352, *quatern, 0.0, 0.0, 0.0)
    struct.pack_into("<12d", header, 400, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0)
    return bytes(header) + (body if body is not None else bytes(math.prod(dims) * bitpix // 8))


def _dicom(base: Base, index: int = 0, **attributes) -> bytes:
    """CT slice ``index`` with DICOM ``attributes`` set (strings written as given, valid or not)."""
    ds = pydicom.dcmread(io.BytesIO(base.ct[index]))
    for keyword, value in attributes.items():
        setattr(ds, keyword, value)
    buffer = io.BytesIO()
    ds.save_as(buffer, enforce_file_format=True)
    return buffer.getvalue()


def _edited(status: int, code: str, **attributes) -> Case:
    """The case of CT slice 0 with DICOM ``attributes`` set."""
    return Case(lambda b: _dicom_parts(_dicom(b, **attributes)), status, code)


def _encapsulated(base: Base, fragments: list[bytes], syntax: uid.UID, **geometry) -> bytes:
    path = write_encapsulated(base.folder / "encapsulated.dcm", fragments=fragments, transfer_syntax=syntax, **geometry)
    return path.read_bytes()


def _element(group: int, element: int, vr: bytes, value: bytes, *, length: int | None = None) -> bytes:
    """One explicit-VR little-endian element (4-byte length form for OB/SQ/UN)."""
    size = len(value) if length is None else length
    return struct.pack("<HH2sHI", group, element, vr, 0, size) + value


def _deep_sequence(base: Base, depth: int) -> bytes:
    """The CT slice with a digital-signatures sequence nested ``depth`` items deep appended."""
    level = _element(0x0009, 0x1010, b"SQ", b"", length=0xFFFFFFFF) + struct.pack("<HHI", 0xFFFE, 0xE000, 0xFFFFFFFF)
    close = struct.pack("<HHI", 0xFFFE, 0xE00D, 0) + struct.pack("<HHI", 0xFFFE, 0xE0DD, 0)
    start = _element(0xFFFA, 0xFFFA, b"SQ", b"", length=0xFFFFFFFF) + struct.pack("<HHI", 0xFFFE, 0xE000, 0xFFFFFFFF)
    return base.ct[0] + start + level * depth + close * (depth + 1)


def _private_tag(base: Base, size: int, *, declared: int | None = None) -> bytes:
    """The CT slice without pixel data and with a private OB element of ``size`` bytes inserted before it."""
    data = base.ct[0]
    pixels = data.rfind(b"\xe0\x7f\x10\x00")
    return (
        data[:pixels]
        + _element(0x7FDF, 0x1010, b"OB", bytes(size), length=declared)
        + (data[pixels:] if declared is None else b"")
    )


def _zip(members: dict[str, bytes], *, compression=zipfile.ZIP_DEFLATED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression) as archive:
        for name, payload in members.items():
            archive.writestr(zipfile.ZipInfo(name), payload, compress_type=compression)
    return buffer.getvalue()


def _zip_patched(members: dict[str, bytes], signature: bytes, offset: int, value: bytes) -> bytes:
    """A zip whose every record starting with ``signature`` has ``value`` written at ``offset``."""
    data = bytearray(_zip(members))
    start = data.find(signature)
    while start >= 0:
        data[start + offset : start + offset + len(value)] = value
        start = data.find(signature, start + 4)
    return bytes(data)


def _symlink_zip() -> bytes:
    link = zipfile.ZipInfo(f"{NAME}/link.dcm")
    link.create_system = 3
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr(link, "/etc/passwd")
    return buffer.getvalue()


def _many_entries(count: int, *, directories: bool = False) -> bytes:
    """A stored zip of ``count`` empty members (or folders), written record by record (fast)."""
    local, central = bytearray(), bytearray()
    for k in range(count):
        name = (f"d{k}/" if directories else f"{k}.dcm").encode()
        offset = len(local)
        local += struct.pack("<4s5H3I2H", b"PK\x03\x04", 20, 0, 0, 0, 0, 0, 0, 0, len(name), 0) + name
        central += (
            struct.pack(
                "<4s6H3I5H2I",
                b"PK\x01\x02",
                20,
                20,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                len(name),
                0,
                0,
                0,
                0,
                0o40755 << 16 if directories else 0,
                offset,
            )
            + name
        )
    end = struct.pack(
        "<4s4H2IH", b"PK\x05\x06", 0, 0, min(count, 0xFFFF), min(count, 0xFFFF), len(central), len(local), 0
    )
    return bytes(local + central + end)


def _gz(data: bytes) -> bytes:
    return gzip.compress(data, compresslevel=6)


def _nifti_part(data: bytes, suffix: str = ".nii") -> list[tuple[str, bytes, str]]:
    return [(f"{NAME}{suffix}", data, "application/octet-stream")]


def _dicom_parts(*files: bytes) -> list[tuple[str, bytes, str]]:
    return [(f"{NAME}_{k}.dcm", data, "application/dicom") for k, data in enumerate(files)]


def _zip_part(data: bytes) -> list[tuple[str, bytes, str]]:
    return [(f"{NAME}.zip", data, "application/zip")]


# -------------------------------------------------------------------------------------- cases

Parts = list[tuple[str, bytes, str]]


@dataclass(frozen=True)
class Case:
    build: Callable[[Base], Parts]
    status: int
    code: str | None = None  # the problem type's slug, when one code is right


def _nifti_cases() -> dict[str, Case]:
    nan, inf = float("nan"), float("inf")
    zeros_mib = bytes(1024 * 1024)
    return {
        # issue 12 item 1: the 357-byte file, and ~1 MB .nii.gz files declaring 1024³ voxels
        "nifti-datatype16-bitpix8-357-bytes": Case(
            lambda b: _nifti_part(_nifti1(b, bytes(5), dim=(3, 5, 1, 1, 1, 1, 1, 1), bitpix=8)), 400, "not-an-image"
        ),
        "nifti-gz-1024cubed-float64-bitpix8": Case(
            lambda b: _nifti_part(
                _gz(_nifti1(b, zeros_mib, dim=(3, 1024, 1024, 1024, 1, 1, 1, 1), datatype=64, bitpix=8)), ".nii.gz"
            ),
            400,
            "not-an-image",
        ),
        "nifti-gz-1024cubed-float64": Case(
            lambda b: _nifti_part(
                _gz(_nifti1(b, zeros_mib, dim=(3, 1024, 1024, 1024, 1, 1, 1, 1), datatype=64, bitpix=64)), ".nii.gz"
            ),
            413,
            "too-large",
        ),
        "nifti-gz-2048cubed-uint8": Case(
            lambda b: _nifti_part(
                _gz(_nifti1(b, zeros_mib, dim=(3, 2048, 2048, 2048, 1, 1, 1, 1), datatype=2, bitpix=8)), ".nii.gz"
            ),
            413,
            "too-large",
        ),
        "nifti-declares-40MB-holds-1MB": Case(
            lambda b: _nifti_part(_nifti1(b, zeros_mib, dim=(3, 1000, 1000, 10, 1, 1, 1, 1))), 400, "not-an-image"
        ),
        "nifti-gz-declares-40MB-holds-1MB": Case(
            lambda b: _nifti_part(_gz(_nifti1(b, zeros_mib, dim=(3, 1000, 1000, 10, 1, 1, 1, 1))), ".nii.gz"),
            400,
            "not-an-image",
        ),
        "nifti-int16-bitpix32": Case(lambda b: _nifti_part(_nifti1(b, datatype=4, bitpix=32)), 400, "not-an-image"),
        "nifti-float64-bitpix32": Case(lambda b: _nifti_part(_nifti1(b, datatype=64, bitpix=32)), 400, "not-an-image"),
        "nifti-bitpix-negative": Case(lambda b: _nifti_part(_nifti1(b, bitpix=-32)), 400, "not-an-image"),
        "nifti-datatype-0": Case(lambda b: _nifti_part(_nifti1(b, datatype=0)), 400, "not-an-image"),
        "nifti-datatype-binary": Case(lambda b: _nifti_part(_nifti1(b, datatype=1, bitpix=1)), 400, "not-an-image"),
        "nifti-datatype-9999": Case(lambda b: _nifti_part(_nifti1(b, datatype=9999)), 400, "not-an-image"),
        "nifti-rgb24": Case(lambda b: _nifti_part(_nifti1(b, datatype=128, bitpix=24)), 422, "unsupported-dimension"),
        "nifti-complex64": Case(
            lambda b: _nifti_part(_nifti1(b, datatype=32, bitpix=64)), 422, "unsupported-dimension"
        ),
        "nifti-dim0-zero": Case(lambda b: _nifti_part(_nifti1(b, dim=(0, 8, 8, 4, 1, 1, 1, 1))), 400, "not-an-image"),
        "nifti-dim0-eight": Case(lambda b: _nifti_part(_nifti1(b, dim=(8, 8, 8, 4, 1, 1, 1, 1))), 400, "not-an-image"),
        "nifti-negative-dim": Case(
            lambda b: _nifti_part(_nifti1(b, dim=(3, 8, -8, 4, 1, 1, 1, 1))), 400, "not-an-image"
        ),
        "nifti-4d": Case(
            lambda b: _nifti_part(_nifti1(b, bytes(8 * 8 * 2 * 2 * 4), dim=(4, 8, 8, 2, 2, 1, 1, 1))),
            422,
            "unsupported-dimension",
        ),
        "nifti-vox-offset-negative": Case(lambda b: _nifti_part(_nifti1(b, vox_offset=-352.0)), 400, "not-an-image"),
        "nifti-vox-offset-nan": Case(lambda b: _nifti_part(_nifti1(b, vox_offset=nan)), 400, "not-an-image"),
        "nifti-vox-offset-1e12": Case(lambda b: _nifti_part(_nifti1(b, vox_offset=1e12)), 413, "too-large"),
        "nifti-sizeof-hdr-349": Case(lambda b: _nifti_part(_nifti1(b, sizeof_hdr=349)), 400, "not-an-image"),
        "nifti-bad-magic": Case(lambda b: _nifti_part(_nifti1(b, magic=b"n+9\0")), 400, "not-an-image"),
        "nifti-two-file-magic": Case(lambda b: _nifti_part(_nifti1(b, magic=b"ni1\0")), 400, "not-an-image"),
        "nifti-pixdim-nan": Case(
            lambda b: _nifti_part(_nifti1(b, pixdim=(1.0, nan, 1, 1, 0, 0, 0, 0))), 422, "bad-spacing"
        ),
        "nifti-pixdim-zero": Case(
            lambda b: _nifti_part(_nifti1(b, pixdim=(1.0, 1, 0, 1, 0, 0, 0, 0))), 422, "bad-spacing"
        ),
        "nifti-pixdim-negative-inf": Case(
            lambda b: _nifti_part(_nifti1(b, pixdim=(1.0, 1, 1, -inf, 0, 0, 0, 0))), 422, "bad-spacing"
        ),
        # issue 12 item 12: qform only with a NaN quaternion; and the sform's failures
        "nifti-qform-only-nan-quaternion": Case(
            lambda b: _nifti_part(_nifti1(b, qform_code=1, sform_code=0, quatern=(nan, 0.0, 0.0))), 422, "bad-geometry"
        ),
        "nifti-qform-infinite-offset": Case(
            lambda b: _nifti_part(_nifti1(b, qform_code=1, sform_code=0, qoffset=(0.0, inf, 0.0))), 422, "bad-geometry"
        ),
        "nifti-qform-not-unit-quaternion": Case(
            lambda b: _nifti_part(_nifti1(b, qform_code=1, sform_code=0, quatern=(0.9, 0.9, 0.9))), 422, "bad-geometry"
        ),
        "nifti-sform-nan": Case(
            lambda b: _nifti_part(_nifti1(b, sform_code=1, srow_x=(nan, 0.0, 0.0, 0.0))), 422, "bad-geometry"
        ),
        "nifti-sform-singular": Case(
            lambda b: _nifti_part(_nifti1(b, sform_code=1, srow_z=(0.0, 0.0, 0.0, 5.0))), 422, "bad-geometry"
        ),
        "nifti-sform-rank-one": Case(
            lambda b: _nifti_part(
                _nifti1(
                    b,
                    sform_code=1,
                    srow_x=(1.0, 1.0, 1.0, 0.0),
                    srow_y=(1.0, 1.0, 1.0, 0.0),
                    srow_z=(1.0, 1.0, 1.0, 0.0),
                )
            ),
            422,
            "bad-geometry",
        ),
        "nifti-nan-voxels": Case(
            lambda b: _nifti_part(_nifti1(b, np.full(256, np.nan, np.float32).tobytes())), 422, "non-finite-voxels"
        ),
        "nifti-gz-inf-voxels": Case(
            lambda b: _nifti_part(_gz(_nifti1(b, np.full(256, np.inf, np.float32).tobytes())), ".nii.gz"),
            422,
            "non-finite-voxels",
        ),
        "nifti-cut-short": Case(lambda b: _nifti_part(b.nifti[:-100]), 400, "not-an-image"),
        "nifti-header-only": Case(lambda b: _nifti_part(b.nifti[:348]), 400, "not-an-image"),
        "nifti-100-bytes": Case(lambda b: _nifti_part(b.nifti[:100]), 400, "not-an-image"),
        "nifti-gz-cut-short": Case(lambda b: _nifti_part(_gz(b.nifti)[:-6], ".nii.gz"), 400, "not-an-image"),
        "nifti-gz-not-gzip": Case(lambda b: _nifti_part(b.nifti, ".nii.gz"), 400, "not-an-image"),
        "nifti2-datatype16-bitpix8": Case(lambda b: _nifti_part(_nifti2(bitpix=8)), 400, "not-an-image"),
        "nifti2-nan-quaternion": Case(
            lambda b: _nifti_part(_nifti2(quatern=(0.0, float("nan"), 0.0))), 400, "not-an-image"
        ),
        "nifti2-huge-dims-small-gz": Case(
            lambda b: _nifti_part(_gz(_nifti2(dims=(4096, 4096, 4096), body=zeros_mib)), ".nii.gz"), 400, "not-an-image"
        ),
    }


def _dicom_cases() -> dict[str, Case]:
    def cut(fraction: float) -> Callable[[Base], Parts]:
        return lambda b: _dicom_parts(b.ct[0][: int(len(b.ct[0]) * fraction)])

    cases = {f"dicom-cut-at-{int(f * 100)}pct": Case(cut(f), 400) for f in (0.05, 0.2, 0.5, 0.8, 0.95)}
    cases.update(
        {
            "dicom-cut-one-byte": Case(lambda b: _dicom_parts(b.ct[0][:-1]), 400, "truncated-dicom"),
            "dicom-rows-columns-65535": _edited(413, "too-large", Rows=65535, Columns=65535),
            "dicom-rows-columns-30000-native": _edited(400, "truncated-dicom", Rows=30000, Columns=30000),
            "dicom-million-frames": _edited(400, "truncated-dicom", NumberOfFrames="1000000"),
            "dicom-billion-frames": _edited(413, "too-large", NumberOfFrames="1000000000"),
            "dicom-zero-frames": _edited(422, "bad-geometry", NumberOfFrames="0"),
            "dicom-negative-frames": _edited(422, "bad-geometry", NumberOfFrames="-4"),
            "dicom-zero-rows": _edited(422, "bad-geometry", Rows=0),
            "dicom-bits-allocated-7": _edited(422, "bad-geometry", BitsAllocated=7),
            "dicom-bits-allocated-64": _edited(400, "truncated-dicom", BitsAllocated=64, BitsStored=64, HighBit=63),
            # issue 12 item 11: GDCM throws an uncaught C++ exception on this codestream (SIGABRT)
            "dicom-j2k-junk-codestream-aborts-gdcm": Case(
                lambda b: _dicom_parts(_encapsulated(b, [JUNK_J2K], uid.JPEG2000Lossless)),
                422,
                "undecodable-pixel-data",
            ),
            "dicom-j2k-lossy-junk-codestream": Case(
                lambda b: _dicom_parts(_encapsulated(b, [JUNK_J2K], uid.JPEG2000)), 422, "undecodable-pixel-data"
            ),
            "dicom-j2k-box-spins-pydicom": Case(  # pydicom 3.0.2 loops forever on it; refused before
                lambda b: _dicom_parts(_encapsulated(b, [JP2_BOX], uid.JPEG2000Lossless)),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-j2k-random-bytes": Case(
                lambda b: _dicom_parts(
                    _encapsulated(
                        b, [bytes(np.random.default_rng(1).integers(0, 256, 600, np.uint8))], uid.JPEG2000Lossless
                    )
                ),
                422,
                "unsupported-transfer-syntax",
            ),
            # issue 12 item 4: a few KB that would decode to 128 MiB
            "dicom-j2k-8192-squared-from-1kb": Case(
                lambda b: _dicom_parts(_encapsulated(b, [JUNK_J2K], uid.JPEG2000Lossless, rows=8192, columns=8192)),
                413,
                "decompression-bomb",
            ),
            "dicom-rle-8192-squared-from-1kb": Case(
                lambda b: _dicom_parts(
                    _encapsulated(
                        b,
                        [struct.pack("<16I", 1, 64, *[0] * 14) + bytes(900)],
                        uid.RLELossless,
                        rows=8192,
                        columns=8192,
                    )
                ),
                413,
                "decompression-bomb",
            ),
            "dicom-jpegls-junk": Case(
                lambda b: _dicom_parts(_encapsulated(b, [b"\xff\xd8\xff\xf7" + bytes(300)], uid.JPEGLSLossless)),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-rle-bogus-segments": Case(
                lambda b: _dicom_parts(
                    _encapsulated(b, [struct.pack("<16I", 15, *[64] * 15) + bytes(100)], uid.RLELossless)
                ),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-rle-offsets-past-end": Case(
                lambda b: _dicom_parts(
                    _encapsulated(b, [struct.pack("<16I", 2, 64, 0xFFFFFF00, *[0] * 13) + bytes(64)], uid.RLELossless)
                ),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-jpeg-baseline-junk": Case(
                lambda b: _dicom_parts(
                    _encapsulated(b, [b"\xff\xd8" + bytes(300)], uid.JPEGBaseline8Bit, bits_allocated=8)
                ),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-empty-fragment": Case(
                lambda b: _dicom_parts(_encapsulated(b, [b"\0\0"], uid.JPEG2000Lossless)),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-unknown-transfer-syntax": Case(  # the JPEG 2000 UID replaced by an unknown one of the same length
                lambda b: _dicom_parts(
                    _encapsulated(b, [JUNK_J2K], uid.JPEG2000Lossless).replace(
                        uid.JPEG2000Lossless.encode(), b"1.2.3.4.5.6.7.8.9.10.1"
                    )
                ),
                422,
                "unsupported-transfer-syntax",
            ),
            "dicom-sequence-5000-deep": Case(lambda b: _dicom_parts(_deep_sequence(b, 5000)), 400, "truncated-dicom"),
            "dicom-private-tag-lying-length": Case(
                lambda b: _dicom_parts(_private_tag(b, 1000, declared=0xFFFFFFF0)), 400, "truncated-dicom"
            ),
            "dicom-private-tag-30MB-no-pixels": Case(
                lambda b: _dicom_parts(_private_tag(b, 30 * 1024 * 1024)[:-600]), 400, "truncated-dicom"
            ),
            "dicom-orientation-zero": _edited(
                422, "inconsistent-orientation", ImageOrientationPatient=[0, 0, 0, 0, 0, 0]
            ),
            "dicom-orientation-parallel": _edited(
                422, "inconsistent-orientation", ImageOrientationPatient=[1, 0, 0, 1, 0, 0]
            ),
            "dicom-orientation-nan": _edited(
                422, "bad-geometry", ImageOrientationPatient=["NaN", "0", "0", "0", "1", "0"]
            ),
            "dicom-orientation-three-values": _edited(422, "bad-geometry", ImageOrientationPatient=["1", "0", "0"]),
            "dicom-orientation-overflow": _edited(
                422, "bad-geometry", ImageOrientationPatient=["1e400", "0", "0", "0", "1", "0"]
            ),
            "dicom-position-nan": _edited(422, "bad-geometry", ImagePositionPatient=["NaN", "0", "0"]),
            "dicom-spacing-nan": _edited(422, "bad-geometry", PixelSpacing=["nan", "1"]),
            "dicom-spacing-zero": _edited(422, "bad-spacing", PixelSpacing=["0", "0"]),
            "dicom-slope-inf": _edited(422, "bad-geometry", RescaleSlope="inf"),
            "dicom-intercept-nan": _edited(422, "bad-geometry", RescaleIntercept="NaN"),
            "dicom-thickness-nan": _edited(422, "bad-geometry", SliceThickness="NaN"),
            "dicom-colour": _edited(422, "unsupported-dimension", SamplesPerPixel=3, PhotometricInterpretation="RGB"),
            "dicom-tilted-stack": Case(
                lambda b: _dicom_parts(b.ct[0], _dicom(b, 1, ImagePositionPatient=["5", "0", "2"]), b.ct[2]),
                422,
                "inconsistent-orientation",
            ),
            "dicom-duplicate-slice": Case(lambda b: _dicom_parts(b.ct[0], b.ct[0]), 422, "duplicate-slice"),
            "dicom-mixed-sizes": Case(
                lambda b: _dicom_parts(b.ct[0], _dicom(b, 1, Rows=8, PixelData=bytes(8 * 16 * 2))),
                422,
                "inconsistent-size",
            ),
            "dicom-random-bytes": Case(
                lambda b: _dicom_parts(bytes(np.random.default_rng(2).integers(0, 256, 1024, np.uint8))),
                400,
                "not-dicom",
            ),
            "dicom-preamble-then-garbage": Case(lambda b: _dicom_parts(bytes(128) + b"DICM" + b"\xff" * 400), 400),
            "dicom-png-bytes": Case(lambda b: _dicom_parts(b"\x89PNG\r\n\x1a\n" + bytes(200)), 400, "not-dicom"),
        }
    )
    return cases


def _zip_cases() -> dict[str, Case]:
    def member(b: Base) -> bytes:
        return b.ct[0]

    return {
        "zip-slip-parent": Case(lambda b: _zip_part(_zip({f"../{NAME}.dcm": member(b)})), 400, "zip-slip"),
        "zip-slip-inner-parent": Case(lambda b: _zip_part(_zip({f"a/../../{NAME}.dcm": member(b)})), 400, "zip-slip"),
        "zip-slip-absolute": Case(lambda b: _zip_part(_zip({f"/tmp/{NAME}.dcm": member(b)})), 400, "zip-slip"),
        "zip-slip-drive": Case(lambda b: _zip_part(_zip({f"C:/{NAME}.dcm": member(b)})), 400, "zip-slip"),
        "zip-slip-backslash": Case(lambda b: _zip_part(_zip({f"..\\{NAME}.dcm": member(b)})), 400, "zip-slip"),
        "zip-symlink": Case(lambda b: _zip_part(_symlink_zip()), 400, "zip-slip"),
        "zip-100k-entries": Case(lambda b: _zip_part(_many_entries(100_000)), 413, "too-many-files"),
        "zip-5000-directories": Case(lambda b: _zip_part(_many_entries(5000, directories=True)), 413, "too-many-files"),
        "zip-nested-by-name": Case(
            lambda b: _zip_part(_zip({f"{NAME}/inner.zip": _zip({"a.dcm": member(b)})})), 422, "nested-zip"
        ),
        "zip-nested-by-content": Case(
            lambda b: _zip_part(_zip({f"{NAME}/a.dcm": _zip({"a.dcm": member(b)})})), 422, "nested-zip"
        ),
        "zip-encrypted": Case(
            lambda b: _zip_part(_zip_patched({f"{NAME}/a.dcm": member(b)}, b"PK\x01\x02", 8, b"\x01\x00")),
            422,
            "encrypted-zip",
        ),
        "zip-ratio-bomb": Case(
            lambda b: _zip_part(_zip({f"{NAME}/zeros.dcm": bytes(40 * 1024 * 1024)})), 413, "zip-bomb"
        ),
        "zip-lying-size": Case(
            lambda b: _zip_part(
                _zip_patched({f"{NAME}/a.dcm": bytes(range(256)) * 64}, b"PK\x01\x02", 24, (100).to_bytes(4, "little"))
            ),
            400,
            "corrupt-zip",
        ),
        "zip-unknown-method": Case(
            lambda b: _zip_part(_zip_patched({f"{NAME}/a.dcm": member(b)}, b"PK\x01\x02", 10, b"\x63\x00")),
            400,
            "corrupt-zip",
        ),
        "zip-component-300-bytes": Case(
            lambda b: _zip_part(_zip({"A" * 300 + "/x.dcm": member(b)})), 400, "bad-member-name"
        ),
        "zip-deeper-than-path-max": Case(
            lambda b: _zip_part(_zip({"a/" * 3000 + "x.dcm": member(b)})), 400, "bad-member-name"
        ),
        "zip-40-folders-deep": Case(
            lambda b: _zip_part(_zip({"abc/" * 40 + "x.dcm": member(b)})), 400, "bad-member-name"
        ),
        "zip-long-unicode-name": Case(
            lambda b: _zip_part(_zip({"é" * 200 + ".dcm": member(b)})), 400, "bad-member-name"
        ),
        "zip-duplicate-names": Case(
            lambda b: _zip_part(
                _zip_patched({f"{NAME}/a.dcm": member(b), f"{NAME}/b.dcm": member(b)}, b"PK", 0, b"PK").replace(
                    f"{NAME}/b.dcm".encode(), f"{NAME}/a.dcm".encode()
                )
            ),
            400,
            "corrupt-zip",
        ),
        "zip-empty": Case(lambda b: _zip_part(_zip({})), 422, "empty-upload"),
        "zip-only-folders-and-junk": Case(
            lambda b: _zip_part(_zip({f"{NAME}/": b"", "__MACOSX/._a.dcm": b"x", f"{NAME}/.DS_Store": b"x"})),
            422,
            "empty-upload",
        ),
        "zip-cut-short": Case(lambda b: _zip_part(_zip({f"{NAME}/a.dcm": member(b)})[:300]), 400, "corrupt-zip"),
        "zip-random-bytes": Case(
            lambda b: _zip_part(b"PK\x03\x04" + bytes(np.random.default_rng(3).integers(0, 256, 2000, np.uint8))),
            400,
            "corrupt-zip",
        ),
        "zip-directory-out-of-range": Case(
            lambda b: _zip_part(
                _zip_patched({f"{NAME}/a.dcm": member(b)}, b"PK\x05\x06", 12, (10**9).to_bytes(4, "little"))
            ),
            400,
            "corrupt-zip",
        ),
        "zip-holding-junk-j2k": Case(
            lambda b: _zip_part(_zip({f"{NAME}/a.dcm": _encapsulated(b, [JUNK_J2K], uid.JPEG2000Lossless)})),
            422,
            "undecodable-pixel-data",
        ),
        "zip-holding-nifti": Case(lambda b: _zip_part(_zip({f"{NAME}.nii": b.nifti})), 400, "not-dicom"),
        "zip-holding-cut-dicom": Case(
            lambda b: _zip_part(_zip({f"{NAME}/a.dcm": member(b)[:-50]})), 400, "truncated-dicom"
        ),
        "zip-holding-two-series": Case(
            lambda b: _zip_part(
                _zip(
                    {
                        f"{NAME}/a.dcm": b.ct[0],
                        f"{NAME}/b.dcm": _dicom(b, 1, SeriesInstanceUID=pydicom.uid.generate_uid()),
                    }
                )
            ),
            422,
            "mixed-series",
        ),
    }


def _multipart_cases() -> dict[str, Case]:
    return {
        "zip-plus-another-file": Case(
            lambda b: _zip_part(_zip({"a.dcm": b.ct[0]})) + _dicom_parts(b.ct[1]), 422, "mixed-upload"
        ),
        "two-niftis": Case(lambda b: _nifti_part(b.nifti) + _nifti_part(b.nifti, ".nii.gz"), 422, "mixed-upload"),
        "nifti-plus-dicom": Case(lambda b: _nifti_part(b.nifti) + _dicom_parts(b.ct[0]), 422, "mixed-upload"),
        "part-type-text-html": Case(lambda b: [(f"{NAME}.dcm", b.ct[0], "text/html")], 415, "unsupported-media-type"),
        "empty-part": Case(lambda b: _dicom_parts(b""), 422, "empty-upload"),
    }


CASES = {**_nifti_cases(), **_dicom_cases(), **_zip_cases(), **_multipart_cases()}


# -------------------------------------------------------------------------------------- tests


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    folder = tmp_path_factory.mktemp("hostile")
    image = sitk.GetImageFromArray(np.ones((4, 8, 8), np.float32))
    sitk.WriteImage(image, str(folder / "base.nii"))
    volume = (np.arange(3 * 16 * 16).reshape(3, 16, 16) % 300).astype(np.int16)
    ct = write_dicom_series(volume, directory=folder / "ct", spacing=(1.0, 1.0, 2.0))
    return Base(nifti=(folder / "base.nii").read_bytes(), ct=[p.read_bytes() for p in ct], folder=folder)


def test_corpus_is_large_enough():
    assert len(CASES) >= 100


def test_junk_j2k_really_aborts_a_process(base, tmp_path):
    """The crash case is real: decoding it outside the sandbox kills the process with SIGABRT."""
    path = tmp_path / "junk.dcm"
    path.write_bytes(CASES["dicom-j2k-junk-codestream-aborts-gdcm"].build(base)[0][1])
    code = "import sys; from pathlib import Path; from worker.imaging.ingest import ingest; ingest([Path(sys.argv[1])], workdir=Path(sys.argv[2]))"
    proc = subprocess.run(
        [sys.executable, "-c", code, str(path), str(tmp_path / "work")],
        capture_output=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert proc.returncode == -6, proc.stderr[-2000:]


@pytest.mark.parametrize("name", list(CASES))
def test_hostile_upload_is_a_clean_4xx(embedded_stack, base, name):
    case = CASES[name]
    before = state(embedded_stack)
    files = [("files", part) for part in case.build(base)]
    response = embedded_stack.client().post("/v1/images", files=files, timeout=120)
    assert_refused(embedded_stack, response, before, case.status, case.code)


def test_api_survived_the_corpus_within_its_memory(embedded_stack):
    """Same API process, peak RSS under 1.5 GiB, no ingest child left, no client file name in the log."""
    api = embedded_stack.api
    assert api.poll() is None
    peak = peak_rss_bytes(api.pid)
    print(f"API peak RSS (VmHWM) since the stack started: {peak / 2**20:.0f} MiB")
    assert peak < PEAK_RSS_LIMIT, f"API peak RSS {peak / 2**20:.0f} MiB"
    # what may remain: the forkserver (and multiprocessing's resource tracker), never an ingest child
    names = [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in descendants(api.pid)]
    assert all(b"forkserver" in cmd or b"resource_tracker" in cmd for cmd in names), names
    assert "DOE" not in embedded_stack.log("api")


def test_a_valid_upload_still_works_after_the_corpus(embedded_stack, base):
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "ok.nii.gz"
        path.write_bytes(_gz(base.nifti))
        response = embedded_stack.client().post(
            "/v1/images", files=[("files", (f"{NAME}.nii.gz", path.read_bytes(), "application/gzip"))]
        )
    assert response.status_code == 201, response.text
    assert response.json()["size"] == [8, 8, 4]
    assert "DOE" not in response.text
