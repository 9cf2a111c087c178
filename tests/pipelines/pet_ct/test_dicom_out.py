"""DICOM outputs: REG read back, PT series zip in the CT frame, RGB Secondary Capture."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.uid import generate_uid

from tests.phantoms.pet_ct import write_dicom_series
from worker.imaging.dicom_out import (
    PET_IMAGE_SOP_CLASS,
    SPATIAL_REGISTRATION_SOP_CLASS,
    registration_matrix,
    write_pet_series_zip,
    write_secondary_capture,
    write_spatial_registration,
)


def _volume(size, spacing, origin, seed) -> sitk.Image:
    img = sitk.GetImageFromArray(np.random.default_rng(seed).uniform(0, 100, size[::-1]).astype(np.float32))
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    return img


@pytest.fixture
def series(tmp_path: Path) -> dict:
    ct_frame, pet_frame = generate_uid(), generate_uid()
    ct = _volume((12, 10, 6), (0.5, 0.5, 1.0), (-3.0, -2.5, 10.0), 0)
    pet = _volume((8, 8, 4), (0.8, 0.8, 1.5), (-3.0, -3.0, 12.0), 1)
    ct_files = write_dicom_series(ct, tmp_path / "ct", modality="CT", study_uid=generate_uid(), frame_uid=ct_frame)
    pet_files = write_dicom_series(pet, tmp_path / "pet", modality="PT", study_uid=generate_uid(), frame_uid=pet_frame)
    return {
        "ct": ct,
        "pet": pet,
        "ct_files": ct_files,
        "pet_files": pet_files,
        "ct_frame": ct_frame,
        "pet_frame": pet_frame,
    }


def test_spatial_registration_reads_back_the_same_matrix(series: dict, tmp_path: Path) -> None:
    m = np.eye(4)
    c, s = np.cos(0.1), np.sin(0.1)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = [1.5, -2.0, 7.25]
    path = write_spatial_registration(
        fixed_files=series["ct_files"],
        moving_files=series["pet_files"],
        matrix=m,
        transform_type="rigid",
        path=tmp_path / "registration.dcm",
    )
    ds = pydicom.dcmread(path)
    assert ds.SOPClassUID == SPATIAL_REGISTRATION_SOP_CLASS
    assert ds.Modality == "REG"
    assert ds.FrameOfReferenceUID == series["ct_frame"]
    np.testing.assert_allclose(registration_matrix(ds, series["ct_frame"]), np.eye(4))
    pet_to_ct = registration_matrix(ds, series["pet_frame"])
    np.testing.assert_allclose(np.linalg.inv(pet_to_ct), m, atol=1e-9)  # DICOM stores PET -> CT
    item = next(i for i in ds.RegistrationSequence if i.FrameOfReferenceUID == series["pet_frame"])
    assert item.MatrixRegistrationSequence[0].MatrixSequence[0].FrameOfReferenceTransformationMatrixType == "RIGID"
    # Common Instance Reference: the CT series in this study, the PET series in the other study
    ct_refs = ds.ReferencedSeriesSequence[0].ReferencedInstanceSequence
    assert {r.ReferencedSOPInstanceUID for r in ct_refs} == {
        pydicom.dcmread(p).SOPInstanceUID for p in series["ct_files"]
    }
    other = ds.StudiesContainingOtherReferencedInstancesSequence[0]
    assert len(other.ReferencedSeriesSequence[0].ReferencedInstanceSequence) == len(series["pet_files"])


def test_affine_matrix_type_and_bad_input(series: dict, tmp_path: Path) -> None:
    m = np.diag([1.1, 0.9, 1.0, 1.0])
    path = write_spatial_registration(
        fixed_files=series["ct_files"],
        moving_files=series["pet_files"],
        matrix=m,
        transform_type="affine",
        path=tmp_path / "r.dcm",
    )
    item = pydicom.dcmread(path).RegistrationSequence[1]
    assert item.MatrixRegistrationSequence[0].MatrixSequence[0].FrameOfReferenceTransformationMatrixType == "AFFINE"
    with pytest.raises(ValueError, match="invertible"):
        write_spatial_registration(
            fixed_files=series["ct_files"],
            moving_files=series["pet_files"],
            matrix=np.zeros((4, 4)),
            transform_type="rigid",
            path=tmp_path / "x.dcm",
        )


def test_pet_series_zip_opens_in_the_ct_frame_and_geometry(series: dict, tmp_path: Path) -> None:
    ct = series["ct"]
    pet_on_ct = sitk.Resample(series["pet"], ct, sitk.Transform(), sitk.sitkLinear, 0.0, sitk.sitkFloat32)
    path = write_pet_series_zip(
        pet_on_ct=pet_on_ct,
        fixed_files=series["ct_files"],
        moving_files=series["pet_files"],
        path=tmp_path / "pet_on_ct_dicom.zip",
    )
    out = tmp_path / "unzipped"
    with zipfile.ZipFile(path) as zf:
        zf.extractall(out)
    files = sorted(out.iterdir())
    assert len(files) == ct.GetSize()[2]
    headers = [pydicom.dcmread(f) for f in files]
    assert {h.FrameOfReferenceUID for h in headers} == {series["ct_frame"]}
    assert {h.SOPClassUID for h in headers} == {PET_IMAGE_SOP_CLASS}
    assert len({h.SeriesInstanceUID for h in headers}) == 1
    assert len({h.SOPInstanceUID for h in headers}) == len(files)  # one header reused: per-slice values still differ
    assert all(h.file_meta.MediaStorageSOPInstanceUID == h.SOPInstanceUID for h in headers)
    assert sorted(h.InstanceNumber for h in headers) == list(range(1, len(files) + 1))
    assert headers[0].SeriesInstanceUID not in {
        pydicom.dcmread(series["pet_files"][0]).SeriesInstanceUID,
        pydicom.dcmread(series["ct_files"][0]).SeriesInstanceUID,
    }
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(f) for f in files])
    img = reader.Execute()
    assert img.GetSize() == ct.GetSize()
    np.testing.assert_allclose(img.GetSpacing(), ct.GetSpacing(), atol=1e-6)
    np.testing.assert_allclose(img.GetOrigin(), ct.GetOrigin(), atol=1e-6)
    expected = sitk.GetArrayFromImage(pet_on_ct)
    np.testing.assert_allclose(sitk.GetArrayFromImage(img), expected, atol=expected.max() / 65535 + 1e-6)


def test_secondary_capture_opens_as_rgb(series: dict, tmp_path: Path) -> None:
    rgb = np.zeros((20, 30, 3), dtype=np.uint8)
    rgb[..., 0] = 200
    path = write_secondary_capture(
        rgb=rgb, fixed_files=series["ct_files"], path=tmp_path / "fusion_montage_sc.dcm", description="fusion montage"
    )
    ds = pydicom.dcmread(path)
    assert ds.PhotometricInterpretation == "RGB"
    assert ds.StudyInstanceUID == pydicom.dcmread(series["ct_files"][0]).StudyInstanceUID
    np.testing.assert_array_equal(ds.pixel_array, rgb)
    with pytest.raises(ValueError, match="uint8"):
        write_secondary_capture(
            rgb=rgb.astype(float), fixed_files=series["ct_files"], path=tmp_path / "y.dcm", description="x"
        )


@pytest.mark.slow  # seconds: a subprocess, a compile or a timed wait; make test runs it
def test_mi_pipeline_on_dicom_inputs_writes_the_dicom_outputs(tmp_path: Path) -> None:
    from tests.phantoms.pet_ct import SIZES, thesis_phantom
    from worker.imaging.meta import ImageMeta
    from worker.pipelines.base import PipelineInput, Progress
    from worker.pipelines.pet_ct.params import PetCtParams
    from worker.pipelines.pet_ct.pipeline import run

    case = thesis_phantom(
        **SIZES["small"],
        rotation_deg=(1.0, -1.0, 2.0),
        translation_mm=(1.0, 0.5, -0.5),
        z_offset_mm=3.0,
        rng=np.random.default_rng(11),
    )
    inputs = {}
    for role, image, modality in (("fixed", case.ct, "CT"), ("moving", case.pet, "PT")):
        files = write_dicom_series(
            image, tmp_path / modality, modality=modality, study_uid=generate_uid(), frame_uid=generate_uid()
        )
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames([str(f) for f in files])
        img = reader.Execute()
        meta = ImageMeta(
            kind="volume",
            modality=modality,
            size=img.GetSize(),
            spacing=img.GetSpacing(),
            origin=img.GetOrigin(),
            direction=img.GetDirection(),
        )
        inputs[role] = PipelineInput(image=img, meta=meta, dicom_files=tuple(files))
    params = PetCtParams(
        fov_offset_mm=case.fov_offset_mm,
        thresholds={"ct": 18, "pet": 20},
        validation_points={"fixed_mm": case.points_fixed_mm.tolist(), "moving_mm": case.points_moving_mm.tolist()},
    )
    result = run(inputs, params, Progress(), tmp_path / "work")
    names = {a.name: a.path for a in result.artifacts}
    assert {"registration.dcm", "pet_on_ct_dicom.zip", "fusion_montage_sc.dcm", "TransformParameters.txt"} <= set(names)
    matrix = np.array(result.summary["transform"]["matrix"])
    ds = pydicom.dcmread(names["registration.dcm"])
    pet_frame = pydicom.dcmread(inputs["moving"].dicom_files[0]).FrameOfReferenceUID
    np.testing.assert_allclose(np.linalg.inv(registration_matrix(ds, pet_frame)), matrix, atol=1e-9)
    assert result.summary["report"]["validation"]["max_3d_mm"] < 2 * max(SIZES["small"]["ct_spacing"])
    assert pydicom.dcmread(names["fusion_montage_sc.dcm"]).PhotometricInterpretation == "RGB"
    ct_frame = pydicom.dcmread(inputs["fixed"].dicom_files[0]).FrameOfReferenceUID
    with zipfile.ZipFile(names["pet_on_ct_dicom.zip"]) as zf:
        first = pydicom.dcmread(zf.open(zf.namelist()[0]))
        assert len(zf.namelist()) == case.ct.GetSize()[2]
    assert first.FrameOfReferenceUID == ct_frame


@pytest.mark.parametrize(("registration_type", "code"), [("image", "125024"), ("fiducials", "125022")])
def test_registration_type_code_says_how_the_transform_was_found(
    series: dict, tmp_path: Path, registration_type: str, code: str
) -> None:
    path = write_spatial_registration(
        fixed_files=series["ct_files"],
        moving_files=series["pet_files"],
        matrix=np.eye(4),
        transform_type="rigid",
        path=tmp_path / "r.dcm",
        registration_type=registration_type,
    )
    item = next(i for i in pydicom.dcmread(path).RegistrationSequence if i.FrameOfReferenceUID == series["pet_frame"])
    assert item.MatrixRegistrationSequence[0].RegistrationTypeCodeSequence[0].CodeValue == code
