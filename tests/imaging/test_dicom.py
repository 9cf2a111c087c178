"""worker.imaging.dicom and dicom_file: series, multi-frame and projection reading, and every refusal."""

from __future__ import annotations

import json
import random
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.data import get_testdata_file
from pydicom.uid import JPEG2000Lossless, JPEGLSLossless, RLELossless, generate_uid

from tests.imaging.support import OBLIQUE, edit, refused
from tests.phantoms.dicom import write_dicom_series, write_enhanced_volume, write_xa
from worker.imaging.canonical import select_frame
from worker.imaging.ingest import ingest
from worker.imaging.meta import CArmTags, meta_to_json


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
    error = refused(series[:3] + series[4:], tmp_path, code="slice-gap")
    assert "between file 3 and file 4" in error.detail and "slice_" not in error.detail
    assert error.errors[0]["step_mm"] == pytest.approx(4.0, abs=1e-4)


def test_duplicate_position_refused(tmp_path, series):
    copy = tmp_path / "copy.dcm"
    shutil.copy(series[1], copy)
    edit(copy, SOPInstanceUID=generate_uid())
    refused([*series, copy], tmp_path, code="duplicate-slice")


def test_mixed_series_refused_listing_uids(tmp_path, series, volume):
    other = write_dicom_series(volume[:2], directory=tmp_path / "other")
    error = refused([*series, *other], tmp_path, code="mixed-series")
    found = {item["series_instance_uid"] for item in error.errors}
    assert found == {pydicom.dcmread(series[0]).SeriesInstanceUID, pydicom.dcmread(other[0]).SeriesInstanceUID}


def test_inconsistent_orientation_spacing_size_and_tilt_refused(tmp_path, series, volume):
    edit(series[3], ImageOrientationPatient=[0, 1, 0, 1, 0, 0])
    refused(series, tmp_path, code="inconsistent-orientation")
    spacing = write_dicom_series(volume, directory=tmp_path / "spacing")
    edit(spacing[2], PixelSpacing=[0.9, 1.0])
    refused(spacing, tmp_path, code="inconsistent-spacing")
    uid = generate_uid()
    size = write_dicom_series(volume, directory=tmp_path / "size", series_uid=uid)
    small = write_dicom_series(volume[:, :4, :4], directory=tmp_path / "small", series_uid=uid, origin=(0, 0, 12.0))
    refused([*size, *small], tmp_path, code="inconsistent-size")
    tilted = write_dicom_series(volume, directory=tmp_path / "tilt")
    for k, path in enumerate(tilted):  # shift each slice 0.5 mm in y per slice: a gantry tilt
        edit(path, ImagePositionPatient=[0.0, 0.5 * k, float(k)])
    refused(tilted, tmp_path, code="inconsistent-orientation")


def test_malformed_geometry_attributes_refused(tmp_path, series, volume):
    edit(series[1], ImagePositionPatient=[1.0, 2.0])
    refused(series, tmp_path, code="bad-geometry")
    path = write_enhanced_volume(volume, path=tmp_path / "enhanced.dcm")
    ds = pydicom.dcmread(path)
    del ds.PerFrameFunctionalGroupsSequence[-1]
    ds.save_as(path)
    refused([path], tmp_path, code="bad-geometry")


def test_paths_must_be_files(tmp_path):
    with pytest.raises(ValueError, match="regular file"):
        ingest([tmp_path], workdir=tmp_path)


def test_missing_pixel_spacing_is_bad_spacing(tmp_path, series):
    ds = pydicom.dcmread(series[0])
    del ds.PixelSpacing
    ds.save_as(series[0])
    refused(series, tmp_path, code="bad-spacing")


@pytest.mark.filterwarnings("ignore::UserWarning")  # pydicom warns about malformed input
def test_truncated_dicom_refused(tmp_path, series, volume):
    data = series[2].read_bytes()
    series[2].write_bytes(data[:-50])  # native pixel data cut short
    refused(series, tmp_path, code="truncated-dicom")
    rle = write_dicom_series(volume, directory=tmp_path / "rle", transfer_syntax=RLELossless)
    rle[0].write_bytes(rle[0].read_bytes()[:-30])  # encapsulated pixel data cut short
    refused(rle, tmp_path, code="truncated-dicom")
    header = tmp_path / "header.dcm"
    for cut in (300, 460, 800):  # inside the file meta, after the SOP class, after the positions
        header.write_bytes(data[:cut])
        refused([header], tmp_path, code="truncated-dicom")


def test_non_dicom_refused(tmp_path, series):
    text = tmp_path / "notes.txt"
    text.write_text("hello\n" * 100)
    error = refused([*series, text], tmp_path, code="not-dicom")
    assert error.detail == "file 7 is not a DICOM file"
    (tmp_path / "empty.dcm").write_bytes(b"")
    refused([tmp_path / "empty.dcm"], tmp_path, code="not-dicom")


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
    refused([lossy], tmp_path, code="unsupported-transfer-syntax")
    mpeg = write_dicom_series(volume[:1], directory=tmp_path / "mpeg", transfer_syntax=RLELossless)[0]
    ds = pydicom.dcmread(mpeg)
    ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.100"  # MPEG2: no decoder at all
    ds.save_as(mpeg)
    refused([mpeg], tmp_path, code="unsupported-transfer-syntax")


def test_missing_pixel_data_and_colour_refused(tmp_path, series):
    ds = pydicom.dcmread(series[0])
    for keyword in ("PixelData", "Rows", "Columns", "BitsAllocated", "BitsStored", "HighBit"):
        delattr(ds, keyword)
    ds.save_as(series[0])
    refused([series[0]], tmp_path, code="truncated-dicom")  # a CT image without pixels
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"  # Basic Text SR
    ds.save_as(series[0])
    error = refused([series[0]], tmp_path, code="missing-pixel-data")
    assert "Basic Text SR" in error.detail
    edit(series[1], SamplesPerPixel=3, PhotometricInterpretation="RGB")
    refused([series[1]], tmp_path, code="unsupported-dimension")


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
    refused([Path(get_testdata_file("DICOMDIR"))], tmp_path, code="empty-upload")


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
    path = edit(write_xa(image, path=tmp_path / "m1.dcm"), PhotometricInterpretation="MONOCHROME1")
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
    edit(second, SeriesInstanceUID=pydicom.dcmread(first).SeriesInstanceUID)
    refused([first, second], tmp_path, code="multiple-projections")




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
