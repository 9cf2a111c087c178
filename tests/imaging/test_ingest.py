"""worker.imaging.ingest: the shape of an upload as a whole, zips, and damage that must stay a refusal."""

from __future__ import annotations

import random
import re
import zipfile

import numpy as np
import pytest
import SimpleITK as sitk
from pydicom.uid import RLELossless

from tests.imaging.support import refused
from tests.phantoms.dicom import write_dicom_series, write_enhanced_volume, write_nifti, write_xa
from worker.imaging.errors import ImageValidationError, UploadLimits
from worker.imaging.ingest import ingest


def test_upload_shape_refusals(tmp_path, series):
    nifti = write_nifti(np.zeros((3, 4, 5), np.int16), path=tmp_path / "v.nii", spacing=(1, 1, 1), origin=(0, 0, 0))
    other = write_nifti(np.zeros((3, 4, 5), np.int16), path=tmp_path / "w.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0))
    refused([], tmp_path, code="empty-upload")
    refused([nifti, other], tmp_path, code="mixed-upload")
    refused([nifti, series[0]], tmp_path, code="mixed-upload")
    refused(series, tmp_path, code="too-many-files", limits=UploadLimits(max_files=3))
    refused(series, tmp_path, code="too-large", limits=UploadLimits(max_total_bytes=1000))
    refused(series, tmp_path, code="too-large", limits=UploadLimits(max_voxels=100))


def test_zip_of_series_is_extracted_into_workdir(tmp_path, series, volume):
    archive = tmp_path / "upload.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as handle:
        for path in reversed(series):
            handle.write(path, f"study/{path.name}")
        handle.writestr("__MACOSX/study/._slice_000.dcm", b"junk")
        handle.writestr("study/.DS_Store", b"junk")
    workdir = tmp_path / "work"
    result = ingest([archive], workdir=workdir)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image), volume)
    assert [p.name for p in result.dicom_files] == [p.name for p in series]
    assert all(p.is_relative_to(workdir) for p in result.dicom_files)
    unnamed = archive.rename(tmp_path / "upload")  # recognised by its signature too
    np.testing.assert_array_equal(sitk.GetArrayFromImage(ingest([unnamed], workdir=workdir).image), volume)


def test_zip_with_non_dicom_member_refused_and_cleaned(tmp_path, series):
    archive = tmp_path / "upload.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as handle:
        for path in series:
            handle.write(path, f"study/{path.name}")
        handle.writestr("study/readme.txt", "not an image")
    workdir = tmp_path / "work"
    error = refused([archive], workdir, code="not-dicom")
    assert error.detail == f"zip member {len(series) + 1} is not a DICOM file"
    assert list(workdir.iterdir()) == []




@pytest.mark.filterwarnings("ignore::UserWarning")  # pydicom warns about malformed input
def test_damaged_files_only_ever_raise_validation_errors(tmp_path, series, volume):
    """Random byte damage to DICOM (plain, RLE, multi-frame), NIfTI and zip uploads never escapes
    as anything but an ImageValidationError (which the service turns into a 4xx)."""
    archive = tmp_path / "series.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as handle:
        for path in series:
            handle.write(path, path.name)
    sources = [
        series[0],
        write_dicom_series(volume[:1], directory=tmp_path / "rle", transfer_syntax=RLELossless)[0],
        write_xa(np.zeros((2, 8, 8), np.uint8), path=tmp_path / "xa.dcm"),
        write_enhanced_volume(volume, path=tmp_path / "enhanced.dcm"),
        write_nifti(volume.astype(np.float32), path=tmp_path / "v.nii", spacing=(1, 1, 1), origin=(0, 0, 0)),
        write_nifti(volume, path=tmp_path / "v.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0)),
        archive,
    ]
    rng = random.Random(11)
    for trial in range(300):
        source = sources[trial % len(sources)]
        data = bytearray(source.read_bytes())
        if rng.random() < 0.25:
            data = data[: rng.randrange(len(data))]
        else:
            for _ in range(rng.randint(1, 6)):  # damage mostly the headers, where parsing happens
                data[rng.randrange(min(len(data), 1500))] = rng.randrange(256)
        damaged = tmp_path / "damaged" / f"{trial}{''.join(source.suffixes)}"
        damaged.parent.mkdir(exist_ok=True)
        damaged.write_bytes(bytes(data))
        try:
            ingest([damaged], workdir=tmp_path / "work" / str(trial))
        except ImageValidationError as error:
            assert re.fullmatch(r"[a-z]+(-[a-z]+)*", error.code) and error.detail
