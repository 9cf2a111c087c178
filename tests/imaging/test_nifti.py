"""worker.imaging.nifti: NIfTI geometry (RAS on disk, LPS in memory) and every refusal."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from tests.imaging.support import OBLIQUE, refused
from tests.phantoms.dicom import write_nifti
from worker.imaging.errors import UploadLimits
from worker.imaging.ingest import ingest


@pytest.mark.parametrize("suffix", [".nii", ".nii.gz"])
def test_nifti_3d_round_trip_keeps_lps_geometry(tmp_path, suffix):
    array = np.random.default_rng(1).normal(size=(5, 6, 7)).astype(np.float32)
    path = write_nifti(
        array, path=tmp_path / f"vol{suffix}", spacing=(0.8, 1.1, 2.5), origin=(12.0, -34.0, 56.0), direction=OBLIQUE
    )
    result = ingest([path], workdir=tmp_path / "work")
    assert result.meta.kind == "volume" and result.meta.modality == "OT" and result.dicom_files == ()
    assert result.meta.size == (7, 6, 5)
    np.testing.assert_allclose(result.meta.spacing, (0.8, 1.1, 2.5), atol=1e-6)
    np.testing.assert_allclose(result.meta.origin, (12.0, -34.0, 56.0), atol=1e-4)
    np.testing.assert_allclose(np.reshape(result.meta.direction, (3, 3)), OBLIQUE, atol=1e-5)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image), array)


def test_nifti_file_stores_ras_and_reads_back_lps(tmp_path):
    """The file's sform holds RAS (x, y negated); what ingest returns is LPS again."""
    path = write_nifti(
        np.zeros((3, 4, 5), np.int16), path=tmp_path / "v.nii", spacing=(1, 1, 1), origin=(12.0, -34.0, 56.0)
    )
    header = path.read_bytes()[:348]
    srow = [struct.unpack_from("<4f", header, offset) for offset in (280, 296, 312)]
    assert (srow[0][3], srow[1][3], srow[2][3]) == pytest.approx((-12.0, 34.0, 56.0))
    assert srow[0][0] == pytest.approx(-1.0) and srow[1][1] == pytest.approx(-1.0)
    assert ingest([path], workdir=tmp_path).meta.origin == pytest.approx((12.0, -34.0, 56.0))


def test_nifti_2d_and_one_voxel_deep_3d_are_projections(tmp_path):
    array = np.arange(20, dtype=np.uint16).reshape(4, 5)
    flat = ingest([write_nifti(array, path=tmp_path / "p.nii", spacing=(0.3, 0.4), origin=(1, 2))], workdir=tmp_path)
    assert flat.meta.kind == "projection" and flat.meta.size == (5, 4)
    assert flat.meta.spacing == pytest.approx((0.3, 0.4))
    deep = ingest(
        [write_nifti(array[None], path=tmp_path / "z1.nii.gz", spacing=(0.3, 0.4, 1.0), origin=(1, 2, 3))],
        workdir=tmp_path,
    )
    assert deep.image.GetDimension() == 2 and deep.meta.kind == "projection" and deep.meta.size == (5, 4)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(deep.image), array)
    for name, direction, expected in [
        ("flipped.nii", np.diag([-1.0, 1.0, -1.0]), (-1.0, 0.0, 0.0, 1.0)),  # orthonormal in-plane block: kept
        ("oblique.nii", OBLIQUE, (1.0, 0.0, 0.0, 1.0)),  # sheared in-plane block: identity
    ]:
        path = write_nifti(array[None], path=tmp_path / name, spacing=(1, 1, 1), origin=(0, 0, 0), direction=direction)
        assert ingest([path], workdir=tmp_path).meta.direction == pytest.approx(expected)


def _patched_pixdim(path: Path, axis: int, value: float) -> Path:
    data = bytearray(path.read_bytes())
    struct.pack_into("<f", data, 76 + 4 * axis, value)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("value", [0.0, -2.0, float("nan"), float("inf")])
def test_nifti_bad_spacing_refused(tmp_path, value):
    path = write_nifti(np.zeros((3, 4, 5), np.float32), path=tmp_path / "v.nii", spacing=(1, 2, 3), origin=(0, 0, 0))
    refused([_patched_pixdim(path, 2, value)], tmp_path, code="bad-spacing")


def test_nifti_4d_vector_and_rgb_refused(tmp_path):
    four = sitk.GetImageFromArray(np.zeros((2, 3, 4, 5), np.float32), isVector=False)
    sitk.WriteImage(four, str(tmp_path / "four.nii"))
    refused([tmp_path / "four.nii"], tmp_path, code="unsupported-dimension")
    rgb = sitk.Compose([sitk.Image([4, 5], sitk.sitkUInt8)] * 3)
    sitk.WriteImage(rgb, str(tmp_path / "rgb.nii.gz"))
    refused([tmp_path / "rgb.nii.gz"], tmp_path, code="unsupported-dimension")


@pytest.mark.parametrize(("value", "dtype"), [(np.nan, np.float32), (np.inf, np.float32), (-np.inf, np.float64)])
def test_nifti_non_finite_voxels_refused(tmp_path, value, dtype):
    """ITK would read NaN as 0, so the file itself is scanned."""
    array = np.ones((3, 4, 5), dtype)
    array[1, 2, 3] = value
    path = write_nifti(array, path=tmp_path / "bad.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0))
    refused([path], tmp_path, code="non-finite-voxels")


def test_nifti_unreadable_files_refused(tmp_path):
    good = write_nifti(np.ones((3, 4, 5), np.float32), path=tmp_path / "good.nii", spacing=(1, 1, 1), origin=(0, 0, 0))
    (tmp_path / "empty.nii.gz").write_bytes(b"")
    (tmp_path / "cut.nii.gz").write_bytes(gzip.compress(good.read_bytes())[:-40])
    (tmp_path / "cut.nii").write_bytes(good.read_bytes()[:-40])
    (tmp_path / "text.nii").write_text("not an image\n" * 40)
    (tmp_path / "text.nii.gz").write_bytes(gzip.compress(b"not an image\n" * 40))
    for name in ("empty.nii.gz", "cut.nii.gz", "cut.nii", "text.nii", "text.nii.gz"):
        error = refused([tmp_path / name], tmp_path, code="not-an-image")
        assert error.detail.startswith("file 1 ") and name not in error.detail and str(tmp_path) not in error.detail


def test_nifti_over_limits_refused(tmp_path):
    zeros = np.zeros((20, 20, 20), np.float32)
    path = write_nifti(zeros, path=tmp_path / "z.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0))
    assert path.stat().st_size < 4000  # zeros compress well: only the decompressed count catches it
    refused([path], tmp_path, code="too-large", limits=UploadLimits(max_total_bytes=10_000))
    refused([path], tmp_path, code="too-large", limits=UploadLimits(max_voxels=1000))


# ------------------------------------------------------------------- hostile headers (issue 12)


def _header_patched(path: Path, **fields) -> Path:
    """Overwrite NIfTI-1 header fields of the file at ``path`` in place."""
    layout = {
        "dim": ("<8h", 40),
        "datatype": ("<h", 70),
        "bitpix": ("<h", 72),
        "qform_code": ("<h", 252),
        "sform_code": ("<h", 254),
        "quatern": ("<3f", 256),
        "qoffset": ("<3f", 268),
        "srow_z": ("<4f", 312),
    }
    data = bytearray(path.read_bytes())
    for name, value in fields.items():
        fmt, offset = layout[name]
        struct.pack_into(fmt, data, offset, *(value if isinstance(value, tuple) else (value,)))
    path.write_bytes(bytes(data))
    return path


def _small(tmp_path: Path, name: str = "v.nii") -> Path:
    return write_nifti(np.ones((4, 8, 8), np.float32), path=tmp_path / name, spacing=(1, 1, 1), origin=(0, 0, 0))


def test_bitpix_must_match_the_datatype(tmp_path):
    """The 357-byte file of issue 12: datatype float32 with bitpix 8 made np.frombuffer raise (a 500)."""
    path = tmp_path / "v.nii"
    path.write_bytes(_small(tmp_path, "base.nii").read_bytes()[:352] + bytes(5))
    _header_patched(path, dim=(3, 5, 1, 1, 1, 1, 1, 1), bitpix=8)
    assert path.stat().st_size == 357
    error = refused([path], tmp_path, code="not-an-image")
    assert "bitpix 8" in error.detail and "datatype 16" in error.detail


def test_huge_declared_dimensions_refused_from_the_header_alone(tmp_path):
    """1024³ float64 in a ~1 MB .nii.gz: refused before decompressing or allocating anything."""
    raw = _header_patched(_small(tmp_path, "base.nii"), dim=(3, 1024, 1024, 1024, 1, 1, 1, 1), datatype=64, bitpix=64)
    path = tmp_path / "huge.nii.gz"
    path.write_bytes(gzip.compress(raw.read_bytes()[:352] + bytes(1 << 20)))
    work = tmp_path / "work"
    error = refused([path], work, code="too-large", limits=UploadLimits(max_total_bytes=64 << 20))
    assert str(8 * 1024**3 + 352) in error.detail
    assert not work.exists() or list(work.iterdir()) == []


def test_declared_voxels_bounded_by_the_bytes_present(tmp_path):
    raw = _header_patched(_small(tmp_path, "base.nii"), dim=(3, 100, 100, 10, 1, 1, 1, 1))
    for name, data in (("short.nii", raw.read_bytes()), ("short.nii.gz", gzip.compress(raw.read_bytes()))):
        (tmp_path / name).write_bytes(data)
        error = refused([tmp_path / name], tmp_path / "work", code="not-an-image")
        assert "truncated" in error.detail


def test_gzip_ratio_bomb_refused_while_streaming(tmp_path):
    """Zeros compress about 1000:1; past the exempt size the ratio limit stops the stream."""
    raw = _header_patched(_small(tmp_path, "base.nii"), dim=(3, 256, 256, 64, 1, 1, 1, 1))
    path = tmp_path / "bomb.nii.gz"
    path.write_bytes(gzip.compress(raw.read_bytes()[:352] + bytes(256 * 256 * 64 * 4)))
    limits = UploadLimits(ratio_exempt_bytes=1 << 20)
    refused([path], tmp_path / "work", code="decompression-bomb", limits=limits)
    assert list((tmp_path / "work").iterdir()) == []  # the partial decompressed copy is gone
    assert ingest([path], workdir=tmp_path / "work2").meta.size == (256, 256, 64)  # default: exempt (64 MiB)
    assert list((tmp_path / "work2").iterdir()) == []  # the decompressed copy is removed after reading


@pytest.mark.parametrize(
    ("fields", "says"),
    [
        ({"qform_code": 1, "sform_code": 0, "quatern": (float("nan"), 0.0, 0.0)}, "non-finite qform"),
        ({"qform_code": 1, "sform_code": 0, "qoffset": (0.0, float("inf"), 0.0)}, "non-finite qform"),
        ({"qform_code": 1, "sform_code": 0, "quatern": (0.9, 0.9, 0.9)}, "degenerate qform"),
        ({"sform_code": 1, "srow_z": (float("nan"), 0.0, 1.0, 0.0)}, "non-finite sform"),
        ({"sform_code": 1, "srow_z": (0.0, 0.0, 0.0, 3.0)}, "degenerate (singular) sform"),
    ],
)
def test_non_finite_or_degenerate_orientation_refused_saying_which(tmp_path, fields, says):
    """ITK substitutes a default orientation for these silently: the image would land elsewhere."""
    error = refused([_header_patched(_small(tmp_path), **fields)], tmp_path, code="bad-geometry")
    assert says in error.detail


def test_nan_in_an_unused_form_is_harmless(tmp_path):
    """A form whose code is 0 is not read by anyone: its values do not matter."""
    path = _header_patched(_small(tmp_path), qform_code=0, sform_code=1, quatern=(float("nan"),) * 3)
    assert ingest([path], workdir=tmp_path).meta.size == (8, 8, 4)


def test_nifti2_refused_before_itk(tmp_path):
    """ITK's reader here is NIfTI-1 only and would read a NIfTI-2 file's fields at NIfTI-1 offsets."""
    header = bytearray(544)
    struct.pack_into("<i8s2h", header, 0, 540, b"n+2\0\r\n\x1a\n", 4, 16)
    struct.pack_into("<8q", header, 16, 3, 5, 4, 3, 1, 1, 1, 1)
    (tmp_path / "two.nii").write_bytes(bytes(header) + bytes(120))
    error = refused([tmp_path / "two.nii"], tmp_path, code="not-an-image")
    assert "NIfTI-2" in error.detail
