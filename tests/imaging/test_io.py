"""Tests for worker.imaging.io: NIfTI/DICOM/zip ingestion, refusals, canonical store copy and meta JSON."""

from __future__ import annotations

import gzip
import json
import random
import shutil
import struct
import zipfile
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.data import get_testdata_file
from pydicom.uid import JPEG2000Lossless, JPEGLSLossless, RLELossless, generate_uid
from scipy.spatial.transform import Rotation

from tests.phantoms.dicom import write_dicom_series, write_enhanced_volume, write_nifti, write_xa
from worker.imaging.io import (
    CArmTags,
    ImageValidationError,
    UploadLimits,
    ingest,
    load_canonical,
    meta_from_json,
    meta_to_json,
    save_canonical,
    select_frame,
)

OBLIQUE = Rotation.from_euler("xyz", [20.0, -10.0, 35.0], degrees=True).as_matrix()


def _refused(paths, workdir, *, code, status, limits=UploadLimits()):
    with pytest.raises(ImageValidationError) as caught:
        ingest(paths, workdir=workdir, limits=limits)
    assert (caught.value.code, caught.value.status) == (code, status), caught.value.detail
    return caught.value


@pytest.fixture
def volume() -> np.ndarray:
    return np.random.default_rng(7).integers(-1000, 1000, (6, 8, 10)).astype(np.int16)


@pytest.fixture
def series(tmp_path, volume) -> list[Path]:
    return write_dicom_series(
        volume, directory=tmp_path / "series", spacing=(0.5, 0.7, 2.0), origin=(10.0, -20.0, 30.0), direction=OBLIQUE
    )


def _edit(path: Path, **attributes) -> Path:
    ds = pydicom.dcmread(path)
    for keyword, value in attributes.items():
        setattr(ds, keyword, value)
    ds.save_as(path)
    return path


# ----------------------------------------------------------------------------------- NIfTI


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
    _refused([_patched_pixdim(path, 2, value)], tmp_path, code="bad-spacing", status=422)


def test_nifti_4d_vector_and_rgb_refused(tmp_path):
    four = sitk.GetImageFromArray(np.zeros((2, 3, 4, 5), np.float32), isVector=False)
    sitk.WriteImage(four, str(tmp_path / "four.nii"))
    _refused([tmp_path / "four.nii"], tmp_path, code="unsupported-dimension", status=422)
    rgb = sitk.Compose([sitk.Image([4, 5], sitk.sitkUInt8)] * 3)
    sitk.WriteImage(rgb, str(tmp_path / "rgb.nii.gz"))
    _refused([tmp_path / "rgb.nii.gz"], tmp_path, code="unsupported-dimension", status=422)


@pytest.mark.parametrize(("value", "dtype"), [(np.nan, np.float32), (np.inf, np.float32), (-np.inf, np.float64)])
def test_nifti_non_finite_voxels_refused(tmp_path, value, dtype):
    """ITK would read NaN as 0, so the file itself is scanned."""
    array = np.ones((3, 4, 5), dtype)
    array[1, 2, 3] = value
    path = write_nifti(array, path=tmp_path / "bad.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0))
    _refused([path], tmp_path, code="non-finite-voxels", status=422)


def test_nifti_unreadable_files_refused(tmp_path):
    good = write_nifti(np.ones((3, 4, 5), np.float32), path=tmp_path / "good.nii", spacing=(1, 1, 1), origin=(0, 0, 0))
    (tmp_path / "empty.nii.gz").write_bytes(b"")
    (tmp_path / "cut.nii.gz").write_bytes(gzip.compress(good.read_bytes())[:-40])
    (tmp_path / "cut.nii").write_bytes(good.read_bytes()[:-40])
    (tmp_path / "text.nii").write_text("not an image\n" * 40)
    (tmp_path / "text.nii.gz").write_bytes(gzip.compress(b"not an image\n" * 40))
    for name in ("empty.nii.gz", "cut.nii.gz", "cut.nii", "text.nii", "text.nii.gz"):
        error = _refused([tmp_path / name], tmp_path, code="not-an-image", status=400)
        assert name in error.detail and str(tmp_path) not in error.detail


def test_nifti_over_limits_refused(tmp_path):
    zeros = np.zeros((20, 20, 20), np.float32)
    path = write_nifti(zeros, path=tmp_path / "z.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0))
    assert path.stat().st_size < 4000  # zeros compress well: only the decompressed count catches it
    _refused([path], tmp_path, code="too-large", status=413, limits=UploadLimits(max_total_bytes=10_000))
    _refused([path], tmp_path, code="too-large", status=413, limits=UploadLimits(max_voxels=1000))


# ------------------------------------------------------------------------------ DICOM series


def test_shuffled_series_matches_simpleitk_series_reader(tmp_path, series, volume):
    shuffled = series[:]
    random.Random(3).shuffle(shuffled)
    result = ingest(shuffled, workdir=tmp_path / "work")
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(p) for p in series])
    reference = reader.Execute()
    image = result.image
    assert image.GetSize() == reference.GetSize() == (10, 8, 6)
    np.testing.assert_allclose(image.GetOrigin(), reference.GetOrigin(), atol=1e-6)
    np.testing.assert_allclose(image.GetSpacing(), reference.GetSpacing(), atol=1e-6)
    np.testing.assert_allclose(image.GetDirection(), reference.GetDirection(), atol=1e-6)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), sitk.GetArrayFromImage(reference))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), volume)
    assert result.dicom_files == tuple(series)
    assert result.meta.kind == "volume" and result.meta.modality == "CT"
    assert result.meta.series_instance_uid == pydicom.dcmread(series[0]).SeriesInstanceUID
    assert result.meta.frame_of_reference_uid is not None


def test_rescale_keeps_integers_when_exact_and_gives_float32_otherwise(tmp_path, volume):
    integer = write_dicom_series(volume, directory=tmp_path / "a", rescale_slope=2.0, rescale_intercept=-1024.0)
    image = ingest(integer, workdir=tmp_path).image
    assert image.GetPixelID() == sitk.sitkInt16
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), volume.astype(np.int32) * 2 - 1024)
    fractional = write_dicom_series(volume, directory=tmp_path / "b", modality="PT", rescale_slope=0.25)
    image = ingest(fractional, workdir=tmp_path).image
    assert image.GetPixelID() == sitk.sitkFloat32
    np.testing.assert_allclose(sitk.GetArrayFromImage(image), volume * 0.25)


def test_files_with_different_pixel_types_widen(tmp_path, volume):
    uid = generate_uid()
    signed = write_dicom_series(volume[:3], directory=tmp_path / "signed", series_uid=uid)
    unsigned = (volume[3:].astype(np.int32) + 40000).astype(np.uint16)  # above the int16 range
    upper = write_dicom_series(unsigned, directory=tmp_path / "unsigned", series_uid=uid, origin=(0, 0, 3.0))
    image = ingest([*upper, *signed], workdir=tmp_path).image
    assert image.GetPixelID() == sitk.sitkInt32
    expected = np.concatenate([volume[:3].astype(np.int32), unsigned.astype(np.int32)])
    np.testing.assert_array_equal(sitk.GetArrayFromImage(image), expected)


def test_single_slice_is_a_one_slice_volume(tmp_path, series):
    result = ingest([series[2]], workdir=tmp_path)
    assert result.meta.kind == "volume" and result.meta.size == (10, 8, 1)
    assert result.meta.spacing[2] == pytest.approx(2.0)  # SliceThickness


def test_gap_in_series_refused_naming_where(tmp_path, series):
    error = _refused(series[:3] + series[4:], tmp_path, code="slice-gap", status=422)
    assert "slice_002.dcm" in error.detail and "slice_004.dcm" in error.detail
    assert error.errors[0]["step_mm"] == pytest.approx(4.0, abs=1e-4)


def test_duplicate_position_refused(tmp_path, series):
    copy = tmp_path / "copy.dcm"
    shutil.copy(series[1], copy)
    _edit(copy, SOPInstanceUID=generate_uid())
    _refused([*series, copy], tmp_path, code="duplicate-slice", status=422)


def test_mixed_series_refused_listing_uids(tmp_path, series, volume):
    other = write_dicom_series(volume[:2], directory=tmp_path / "other")
    error = _refused([*series, *other], tmp_path, code="mixed-series", status=422)
    found = {item["series_instance_uid"] for item in error.errors}
    assert found == {pydicom.dcmread(series[0]).SeriesInstanceUID, pydicom.dcmread(other[0]).SeriesInstanceUID}


def test_inconsistent_orientation_spacing_size_and_tilt_refused(tmp_path, series, volume):
    _edit(series[3], ImageOrientationPatient=[0, 1, 0, 1, 0, 0])
    _refused(series, tmp_path, code="inconsistent-orientation", status=422)
    spacing = write_dicom_series(volume, directory=tmp_path / "spacing")
    _edit(spacing[2], PixelSpacing=[0.9, 1.0])
    _refused(spacing, tmp_path, code="inconsistent-spacing", status=422)
    uid = generate_uid()
    size = write_dicom_series(volume, directory=tmp_path / "size", series_uid=uid)
    small = write_dicom_series(volume[:, :4, :4], directory=tmp_path / "small", series_uid=uid, origin=(0, 0, 12.0))
    _refused([*size, *small], tmp_path, code="inconsistent-size", status=422)
    tilted = write_dicom_series(volume, directory=tmp_path / "tilt")
    for k, path in enumerate(tilted):  # shift each slice 0.5 mm in y per slice: a gantry tilt
        _edit(path, ImagePositionPatient=[0.0, 0.5 * k, float(k)])
    _refused(tilted, tmp_path, code="inconsistent-orientation", status=422)


def test_malformed_geometry_attributes_refused(tmp_path, series, volume):
    _edit(series[1], ImagePositionPatient=[1.0, 2.0])
    _refused(series, tmp_path, code="bad-geometry", status=422)
    path = write_enhanced_volume(volume, path=tmp_path / "enhanced.dcm")
    ds = pydicom.dcmread(path)
    del ds.PerFrameFunctionalGroupsSequence[-1]
    ds.save_as(path)
    _refused([path], tmp_path, code="bad-geometry", status=422)


def test_paths_must_be_files(tmp_path):
    with pytest.raises(ValueError, match="regular file"):
        ingest([tmp_path], workdir=tmp_path)


def test_missing_pixel_spacing_is_bad_spacing(tmp_path, series):
    ds = pydicom.dcmread(series[0])
    del ds.PixelSpacing
    ds.save_as(series[0])
    _refused(series, tmp_path, code="bad-spacing", status=422)


@pytest.mark.filterwarnings("ignore::UserWarning")  # pydicom warns about malformed input
def test_truncated_dicom_refused(tmp_path, series, volume):
    data = series[2].read_bytes()
    series[2].write_bytes(data[:-50])  # native pixel data cut short
    _refused(series, tmp_path, code="truncated-dicom", status=400)
    rle = write_dicom_series(volume, directory=tmp_path / "rle", transfer_syntax=RLELossless)
    rle[0].write_bytes(rle[0].read_bytes()[:-30])  # encapsulated pixel data cut short
    _refused(rle, tmp_path, code="truncated-dicom", status=400)
    header = tmp_path / "header.dcm"
    for cut in (300, 460, 800):  # inside the file meta, after the SOP class, after the positions
        header.write_bytes(data[:cut])
        _refused([header], tmp_path, code="truncated-dicom", status=400)


def test_non_dicom_refused(tmp_path, series):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n" * 100)
    error = _refused([*series, text], tmp_path, code="not-dicom", status=400)
    assert "notes.txt" in error.detail
    (tmp_path / "empty.dcm").write_bytes(b"")
    _refused([tmp_path / "empty.dcm"], tmp_path, code="not-dicom", status=400)


def test_dataset_without_preamble_is_read(tmp_path, series, volume):
    ds = pydicom.dcmread(series[0])
    ds.preamble = None
    ds.file_meta = pydicom.dataset.FileMetaDataset()
    raw = tmp_path / "raw.dcm"
    pydicom.dcmwrite(raw, ds, implicit_vr=True, little_endian=True)
    assert raw.read_bytes()[128:132] != b"DICM"
    result = ingest([raw], workdir=tmp_path)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image)[0], volume[0])


@pytest.mark.parametrize("syntax", [RLELossless, JPEG2000Lossless, JPEGLSLossless])
def test_compressed_series_decoded(tmp_path, syntax):
    volume = np.random.default_rng(2).integers(0, 4000, (3, 32, 32)).astype(np.uint16)  # J2K needs >= 32 px
    paths = write_dicom_series(volume, directory=tmp_path / "c", modality="MR", transfer_syntax=syntax)
    assert pydicom.dcmread(paths[0]).file_meta.TransferSyntaxUID == syntax
    result = ingest(paths, workdir=tmp_path)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image), volume)
    assert result.meta.extra["transfer_syntax_uid"] == syntax


def test_pydicom_shipped_compressed_files(tmp_path):
    rle = ingest([Path(get_testdata_file("MR_small_RLE.dcm"))], workdir=tmp_path)
    plain = ingest([Path(get_testdata_file("MR_small.dcm"))], workdir=tmp_path)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(rle.image), sitk.GetArrayFromImage(plain.image))
    assert rle.meta.origin == plain.meta.origin and rle.meta.kind == "volume"
    jpeg2000 = ingest([Path(get_testdata_file("JPEG2000.dcm"))], workdir=tmp_path)
    assert jpeg2000.meta.size == (256, 1024)
    reference = pydicom.dcmread(get_testdata_file("JPEG2000.dcm")).pixel_array
    np.testing.assert_array_equal(sitk.GetArrayFromImage(jpeg2000.image), reference)


def test_undecodable_transfer_syntaxes_refused(tmp_path, volume):
    lossy = tmp_path / "lossy.dcm"
    shutil.copy(get_testdata_file("JPEG-lossy.dcm"), lossy)  # no installed decoder reads it
    _refused([lossy], tmp_path, code="unsupported-transfer-syntax", status=422)
    mpeg = write_dicom_series(volume[:1], directory=tmp_path / "mpeg", transfer_syntax=RLELossless)[0]
    ds = pydicom.dcmread(mpeg)
    ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.100"  # MPEG2: no decoder at all
    ds.save_as(mpeg)
    _refused([mpeg], tmp_path, code="unsupported-transfer-syntax", status=422)


def test_missing_pixel_data_and_colour_refused(tmp_path, series):
    ds = pydicom.dcmread(series[0])
    for keyword in ("PixelData", "Rows", "Columns", "BitsAllocated", "BitsStored", "HighBit"):
        delattr(ds, keyword)
    ds.save_as(series[0])
    _refused([series[0]], tmp_path, code="truncated-dicom", status=400)  # a CT image without pixels
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"  # Basic Text SR
    ds.save_as(series[0])
    error = _refused([series[0]], tmp_path, code="missing-pixel-data", status=422)
    assert "Basic Text SR" in error.detail
    _edit(series[1], SamplesPerPixel=3, PhotometricInterpretation="RGB")
    _refused([series[1]], tmp_path, code="unsupported-dimension", status=422)


def test_enhanced_multiframe_volume_sorted_by_position(tmp_path, volume):
    path = write_enhanced_volume(
        volume,
        path=tmp_path / "enhanced.dcm",
        spacing=(0.5, 0.7, 2.0),
        origin=(10.0, -20.0, 30.0),
        direction=OBLIQUE,
        frame_order=[3, 0, 5, 1, 4, 2],
    )
    result = ingest([path], workdir=tmp_path)
    assert result.meta.kind == "volume" and result.meta.size == (10, 8, 6)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image), volume)
    np.testing.assert_allclose(result.meta.spacing, (0.5, 0.7, 2.0), atol=1e-5)
    np.testing.assert_allclose(result.meta.origin, (10.0, -20.0, 30.0), atol=1e-5)
    np.testing.assert_allclose(np.reshape(result.meta.direction, (3, 3)), OBLIQUE, atol=1e-6)


@pytest.mark.filterwarnings("ignore::UserWarning")  # pydicom warns about malformed input
def test_rt_dose_grid_frames_match_simpleitk_and_are_scaled(tmp_path):
    path = Path(get_testdata_file("rtdose.dcm"))
    result = ingest([path], workdir=tmp_path)
    reference = sitk.ReadImage(str(path))  # GDCM also places frames by GridFrameOffsetVector
    assert result.meta.kind == "volume" and result.image.GetSize() == reference.GetSize() == (10, 10, 15)
    np.testing.assert_allclose(result.image.GetOrigin(), reference.GetOrigin(), atol=1e-6)
    np.testing.assert_allclose(result.image.GetSpacing(), reference.GetSpacing(), atol=1e-6)
    np.testing.assert_allclose(result.image.GetDirection(), reference.GetDirection(), atol=1e-6)
    scaling = float(pydicom.dcmread(path).DoseGridScaling)
    np.testing.assert_allclose(
        sitk.GetArrayFromImage(result.image), sitk.GetArrayFromImage(reference) * scaling, rtol=1e-6
    )
    big_endian = ingest([Path(get_testdata_file("rtdose_expb.dcm"))], workdir=tmp_path)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(big_endian.image), sitk.GetArrayFromImage(result.image))


def test_dicomdir_is_skipped(tmp_path, series, volume):
    archive = tmp_path / "cd.zip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as handle:
        handle.write(get_testdata_file("DICOMDIR"), "DICOMDIR")
        for path in series:
            handle.write(path, f"IMAGES/{path.stem}")
    result = ingest([archive], workdir=tmp_path / "work")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image), volume)
    assert len(result.dicom_files) == len(series)
    _refused([Path(get_testdata_file("DICOMDIR"))], tmp_path, code="empty-upload", status=422)


# -------------------------------------------------------------------------------- projections


def test_multiframe_xa_keeps_frames_and_reads_carm_tags(tmp_path):
    frames = np.random.default_rng(4).integers(0, 255, (4, 6, 7)).astype(np.uint8)
    path = write_xa(
        frames,
        path=tmp_path / "cine.dcm",
        source_detector_mm=1100.0,
        source_patient_mm=780.0,
        imager_pixel_spacing=(0.2, 0.3),
        primary_angle_deg=-30.0,
        secondary_angle_deg=15.0,
    )
    result = ingest([path], workdir=tmp_path)
    meta = result.meta
    assert (meta.kind, meta.modality, meta.number_of_frames) == ("projection", "XA", 4)
    assert meta.size == (7, 6) and meta.spacing == pytest.approx((0.3, 0.2))
    assert result.image.GetSize() == (7, 6, 4) and result.image.GetSpacing() == pytest.approx((0.3, 0.2, 1.0))
    assert meta.carm == CArmTags(
        source_detector_mm=1100.0,
        source_patient_mm=780.0,
        imager_pixel_spacing=(0.2, 0.3),
        primary_angle_deg=-30.0,
        secondary_angle_deg=15.0,
    )
    third = select_frame(result.image, frame=2)
    assert third.GetDimension() == 2 and third.GetSpacing() == pytest.approx((0.3, 0.2))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(third), frames[2])
    with pytest.raises(ValueError, match="frame must be in"):
        select_frame(result.image, frame=4)


def test_single_frame_rf_is_2d(tmp_path):
    image = np.arange(42, dtype=np.uint16).reshape(6, 7)
    result = ingest([write_xa(image, path=tmp_path / "rf.dcm", modality="RF")], workdir=tmp_path)
    assert result.image.GetDimension() == 2 and result.meta.kind == "projection"
    assert result.meta.number_of_frames == 1 and result.meta.carm.source_detector_mm == 1000.0
    np.testing.assert_array_equal(sitk.GetArrayFromImage(select_frame(result.image, frame=0)), image)


def test_monochrome1_projection_reads_like_monochrome2(tmp_path):
    image = np.array([[10, 20, 30], [40, 50, 200]], np.uint8)
    path = _edit(write_xa(image, path=tmp_path / "m1.dcm"), PhotometricInterpretation="MONOCHROME1")
    result = ingest([path], workdir=tmp_path)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(result.image), 210 - image)
    assert result.meta.extra["inverted_monochrome1"] is True
    plain = ingest([write_xa(image, path=tmp_path / "m2.dcm")], workdir=tmp_path)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(plain.image), image)
    assert plain.meta.extra["inverted_monochrome1"] is False


def test_two_projection_files_refused(tmp_path):
    image = np.zeros((6, 7), np.uint8)
    first = write_xa(image, path=tmp_path / "a.dcm")
    second = write_xa(image, path=tmp_path / "b.dcm")
    _edit(second, SeriesInstanceUID=pydicom.dcmread(first).SeriesInstanceUID)
    _refused([first, second], tmp_path, code="multiple-projections", status=422)


# ------------------------------------------------------------------------- uploads as a whole


def test_upload_shape_refusals(tmp_path, series):
    nifti = write_nifti(np.zeros((3, 4, 5), np.int16), path=tmp_path / "v.nii", spacing=(1, 1, 1), origin=(0, 0, 0))
    other = write_nifti(np.zeros((3, 4, 5), np.int16), path=tmp_path / "w.nii.gz", spacing=(1, 1, 1), origin=(0, 0, 0))
    _refused([], tmp_path, code="empty-upload", status=422)
    _refused([nifti, other], tmp_path, code="mixed-upload", status=422)
    _refused([nifti, series[0]], tmp_path, code="mixed-upload", status=422)
    _refused(series, tmp_path, code="too-many-files", status=413, limits=UploadLimits(max_files=3))
    _refused(series, tmp_path, code="too-large", status=413, limits=UploadLimits(max_total_bytes=1000))
    _refused(series, tmp_path, code="too-large", status=413, limits=UploadLimits(max_voxels=100))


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
    error = _refused([archive], workdir, code="not-dicom", status=400)
    assert "study/readme.txt" in error.detail
    assert list(workdir.iterdir()) == []


# ----------------------------------------------------------------------- store copy and JSON


def test_canonical_copy_is_lossless(tmp_path):
    image = sitk.GetImageFromArray(np.random.default_rng(5).normal(size=(4, 5, 6)).astype(np.float32))
    image.SetSpacing((0.5, 0.6, 0.7))
    image.SetOrigin((1.0, -2.0, 3.0))
    image.SetDirection(OBLIQUE.ravel().tolist())
    save_canonical(image, tmp_path / "copy.mha")
    back = load_canonical(tmp_path / "copy.mha")
    assert back.GetSpacing() == image.GetSpacing() and back.GetOrigin() == image.GetOrigin()
    assert back.GetDirection() == image.GetDirection()
    np.testing.assert_array_equal(sitk.GetArrayFromImage(back), sitk.GetArrayFromImage(image))
    assert [p.name for p in tmp_path.iterdir()] == ["copy.mha"]
    with pytest.raises(ValueError, match=r"\.mha"):
        save_canonical(image, tmp_path / "copy.nii")


def test_meta_json_round_trip_without_patient_data(tmp_path, series):
    xa = ingest([write_xa(np.zeros((2, 6, 7), np.uint8), path=tmp_path / "xa.dcm")], workdir=tmp_path).meta
    ct = ingest(series, workdir=tmp_path).meta
    for meta in (xa, ct):
        text = json.dumps(meta_to_json(meta))
        assert meta_from_json(json.loads(text)) == meta
        assert "PHANTOM" not in text
    with pytest.raises(ValueError, match="not an ImageMeta"):
        meta_from_json({**meta_to_json(ct), "patient_name": "x"})


def test_value_swallowing_the_patient_name_never_reaches_meta(tmp_path, series):
    """A damaged length makes Modality swallow the PatientName element that follows it."""
    data = series[0].read_bytes()
    name = data.index(b"\x10\x00\x10\x00PN")
    name_length = int.from_bytes(data[name + 6 : name + 8], "little")
    modality = data.index(b"\x08\x00\x60\x00CS\x02\x00CT")
    swallowed = (2 + 8 + name_length).to_bytes(2, "little")
    series[0].write_bytes(data[: modality + 6] + swallowed + data[modality + 8 :])
    assert pydicom.dcmread(series[0]).get("PatientName") is None
    meta = ingest([series[0]], workdir=tmp_path).meta
    assert meta.modality == "OT"
    assert "PHANTOM" not in json.dumps(meta_to_json(meta))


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
            assert error.status in (400, 413, 422)
