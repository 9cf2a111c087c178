"""The canonical copy of a NIfTI upload: the upload's own voxel bytes where ITK would read them unchanged, the
same image either way (``worker.imaging.nifti.nifti_to_canonical``)."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from tests.imaging.support import OBLIQUE
from tests.phantoms.dicom import write_nifti
from worker.imaging import nifti
from worker.imaging.canonical import VOXEL_FILE, load_canonical, save_canonical
from worker.imaging.ingest import ingest, ingest_to

FLIPPED = np.diag([-1.0, -1.0, 1.0])  # RAS storage: x and y reversed against LPS


def _with_scaling(path: Path, slope: float, inter: float) -> Path:
    """``path`` (a plain .nii) with ``scl_slope``/``scl_inter`` set: ITK then reads floats."""
    raw = bytearray(path.read_bytes())
    struct.pack_into("<2f", raw, 112, slope, inter)
    path.write_bytes(bytes(raw))
    return path


def _gzipped(path: Path) -> Path:
    target = path.with_name(path.name + ".gz")
    target.write_bytes(gzip.compress(path.read_bytes(), compresslevel=1))
    path.unlink()
    return target


def _case(tmp_path: Path, name: str):
    """(file, whether its voxels are copied) for each kind of NIfTI upload."""
    rng = np.random.default_rng(7)
    geometry = {"spacing": (0.6, 0.7, 0.8), "origin": (10.0, -20.0, 30.0)}
    volume = (5, 6, 7)
    if name == "float32-oblique":
        return write_nifti(
            rng.normal(0, 100, volume).astype(np.float32), path=tmp_path / "a.nii", direction=OBLIQUE, **geometry
        ), True
    if name == "int16-flipped-gz":
        path = write_nifti(
            rng.integers(-1000, 3000, volume).astype(np.int16), path=tmp_path / "a.nii", direction=FLIPPED, **geometry
        )
        return _gzipped(path), True
    if name in ("uint8", "int8", "uint16", "int32", "uint32"):
        info = np.iinfo(name)
        array = rng.integers(info.min, info.max, volume, endpoint=True).astype(name)
        return write_nifti(array, path=tmp_path / "a.nii", **geometry), True
    if name == "int16-scaled":
        path = write_nifti(rng.integers(0, 100, volume).astype(np.int16), path=tmp_path / "a.nii", **geometry)
        return _with_scaling(path, 2.5, -7.0), False
    if name == "float64":
        return write_nifti(rng.normal(size=volume), path=tmp_path / "a.nii", **geometry), False
    if name == "one-slice":
        return write_nifti(rng.normal(size=(1, 6, 7)).astype(np.float32), path=tmp_path / "a.nii", **geometry), False
    raise AssertionError(name)


CASES = [
    "float32-oblique",
    "int16-flipped-gz",
    "uint8",
    "int8",
    "uint16",
    "int32",
    "uint32",
    "int16-scaled",
    "float64",
    "one-slice",
]


@pytest.mark.parametrize("name", CASES)
def test_the_canonical_copy_is_the_image_itk_reads(tmp_path, monkeypatch, name):
    path, copied = _case(tmp_path, name)
    reference = ingest([path], workdir=tmp_path / "ref-work")
    save_canonical(reference.image, tmp_path / "reference.mha")
    expected = load_canonical(tmp_path / "reference.mha")

    full_reads = []
    read_with_itk = nifti._read_with_itk
    monkeypatch.setattr(nifti, "_read_with_itk", lambda *a, **k: full_reads.append(1) or read_with_itk(*a, **k))
    meta = ingest_to([path], dest=tmp_path / "stored", workdir=tmp_path / "work")
    got = load_canonical(tmp_path / "stored" / "image.mha")

    assert full_reads == ([] if copied else [1])  # voxels copied exactly where ITK would not change them
    assert meta == reference.meta
    assert got.GetPixelID() == expected.GetPixelID()
    assert (got.GetSize(), got.GetSpacing(), got.GetOrigin(), got.GetDirection()) == (
        expected.GetSize(),
        expected.GetSpacing(),
        expected.GetOrigin(),
        expected.GetDirection(),
    )
    np.testing.assert_array_equal(sitk.GetArrayViewFromImage(got), sitk.GetArrayViewFromImage(expected))
    stored = sorted(p.name for p in (tmp_path / "stored").iterdir())  # no partial file left
    assert stored == (["image.mha", VOXEL_FILE] if copied else ["image.mha"])
    assert path.exists() != (copied and path.suffix == ".nii")  # a plain file's bytes moved into the copy
    assert not list((tmp_path / "work").glob("*.nii"))  # a .nii.gz's decompressed copy is gone


def test_a_refused_copyable_nifti_leaves_no_folder(tmp_path):
    array = np.zeros((5, 6, 7), np.float32)
    array[2, 3, 4] = np.nan
    path = write_nifti(array, path=tmp_path / "a.nii", spacing=(1, 1, 1), origin=(0, 0, 0))
    with pytest.raises(nifti.ImageValidationError) as refused:
        ingest_to([path], dest=tmp_path / "stored", workdir=tmp_path / "work")
    assert refused.value.code == "non-finite-voxels"
    assert not (tmp_path / "stored").exists()
