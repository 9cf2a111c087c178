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
