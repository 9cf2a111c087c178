"""Every kind of DICOM object the service writes passes dciodvfy (dicom3tools) and reads back.

An output may report no ``Error`` line its source objects do not already carry: with minimal
phantom sources (which lack many PET attributes), the outputs' errors are a subset of the sources';
with complete sources, the outputs have none but dciodvfy's ``Laterality`` quirk (Type 2C, reported
on every object of an unpaired body part). Skipped only when ``dciodvfy`` is not installed
(Debian: ``apt-get install dicom3tools``).
"""

from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.dataset import Dataset
from pydicom.uid import generate_uid

from tests.phantoms import dicom as phantom_dicom
from tests.phantoms.pet_ct import write_dicom_series
from worker.imaging.dicom_out import (
    registration_matrix,
    write_pet_series_zip,
    write_secondary_capture,
    write_spatial_registration,
)

pytestmark = pytest.mark.skipif(shutil.which("dciodvfy") is None, reason="dciodvfy (dicom3tools) is not installed")

#: dciodvfy reports Laterality (Type 2C) missing on every object without it, whatever the body part.
LATERALITY_QUIRK = "Error - Missing attribute Type 2C Conditional Element=<Laterality> Module=<GeneralSeries>"


def dciodvfy_errors(path: Path) -> set[str]:
    """The distinct ``Error`` lines dciodvfy prints for one file."""
    run = subprocess.run(["dciodvfy", str(path)], capture_output=True, text=True, check=False)
    lines = (run.stdout + run.stderr).splitlines()
    return {line.strip() for line in lines if line.startswith("Error")}


def _volume(size, spacing, origin, seed) -> sitk.Image:
    img = sitk.GetImageFromArray(np.random.default_rng(seed).uniform(0, 100, size[::-1]).astype(np.float32))
    img.SetSpacing(spacing)
    img.SetOrigin(origin)
    return img


def _complete(paths: list[Path], modality: str) -> None:
    """Add what a scanner writes (patient, study, equipment, CT/PET image and PET series attributes)."""
    for index, path in enumerate(paths):
        ds = pydicom.dcmread(path)
        ds.PatientBirthDate = "19700101"
        ds.PatientSex = "O"
        ds.StudyTime = "101500"
        ds.ReferringPhysicianName = "REFERRER^A"
        ds.StudyID = "S1"
        ds.AccessionNumber = "A1"
        ds.PositionReferenceIndicator = ""
        ds.Manufacturer = "PHANTOM"
        ds.AcquisitionDate = "20260101"
        ds.AcquisitionTime = "101600"
        if modality == "CT":
            ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
            ds.PatientPosition = "HFS"  # a PET has PatientOrientationCodeSequence instead
            ds.KVP = "120"
            ds.AcquisitionNumber = 1
        else:
            ds.ImageType = ["ORIGINAL", "PRIMARY"]
            ds.SeriesDate = "20260101"
            ds.SeriesTime = "101600"
            ds.CountsSource = "EMISSION"
            ds.SeriesType = ["STATIC", "IMAGE"]
            ds.NumberOfSlices = len(paths)
            ds.ImageIndex = index + 1
            ds.CorrectedImage = ["DECY", "ATTN"]
            ds.DecayCorrection = "START"
            ds.CollimatorType = "NONE"
            ds.FrameReferenceTime = "0"
            ds.DecayFactor = "1"
            ds.ActualFrameDuration = 600000
            radiopharmaceutical = Dataset()
            radiopharmaceutical.RadionuclideTotalDose = "370000000"
            radiopharmaceutical.RadionuclideHalfLife = "6586.2"
            radiopharmaceutical.RadionuclideCodeSequence = []
            ds.RadiopharmaceuticalInformationSequence = [radiopharmaceutical]
            ds.PatientOrientationCodeSequence = []
            ds.PatientGantryRelationshipCodeSequence = []
        ds.save_as(path, enforce_file_format=True)


def _study(tmp_path: Path, *, complete: bool) -> dict:
    study = generate_uid()
    ct = _volume((12, 10, 6), (0.5, 0.5, 1.0 / 3.0), (-3.0, -2.5, 10.0), 0)  # 1/3 mm: a DS longer than 16 chars
    pet = _volume((8, 8, 4), (0.8, 0.8, 1.5), (-3.0, -3.0, 12.0), 1)
    ct_files = write_dicom_series(ct, tmp_path / "ct", modality="CT", study_uid=study, frame_uid=generate_uid())
    pet_files = write_dicom_series(pet, tmp_path / "pet", modality="PT", study_uid=study, frame_uid=generate_uid())
    if complete:
        _complete(ct_files, "CT")
        _complete(pet_files, "PT")
    return {"ct": ct, "pet": pet, "ct_files": ct_files, "pet_files": pet_files, "study": study}


def _outputs(case: dict, out: Path) -> dict[str, list[Path]]:
    """Write the REG, the resampled PT series and the Secondary Capture; returns the files of each kind."""
    out.mkdir()
    m = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    m[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = [1.234567891234567, -2.0, 7.25]
    reg = write_spatial_registration(
        fixed_files=case["ct_files"],
        moving_files=case["pet_files"],
        matrix=m,
        transform_type="rigid",
        path=out / "registration.dcm",
    )
    pet_on_ct = sitk.Resample(case["pet"], case["ct"], sitk.Transform(), sitk.sitkLinear, 0.0, sitk.sitkFloat32)
    archive = write_pet_series_zip(
        pet_on_ct=pet_on_ct,
        fixed_files=case["ct_files"],
        moving_files=case["pet_files"],
        path=out / "pet_on_ct_dicom.zip",
    )
    with zipfile.ZipFile(archive) as zf:
        zf.extractall(out / "pt")
    rgb = np.random.default_rng(2).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    sc = write_secondary_capture(
        rgb=rgb, fixed_files=case["ct_files"], path=out / "fusion_montage_sc.dcm", description="PET/CT fusion montage"
    )
    return {"REG": [reg], "PT": sorted((out / "pt").iterdir()), "SC": [sc], "matrix": m}


@pytest.mark.parametrize("complete", [False, True], ids=["minimal-sources", "complete-sources"])
def test_outputs_carry_no_error_their_sources_do_not(tmp_path: Path, complete: bool) -> None:
    case = _study(tmp_path, complete=complete)
    ct_errors = dciodvfy_errors(case["ct_files"][0])
    pet_errors = dciodvfy_errors(case["pet_files"][0])
    if complete:
        assert ct_errors <= {LATERALITY_QUIRK}, ct_errors  # the completed sources are themselves clean
        assert pet_errors <= {LATERALITY_QUIRK}, pet_errors
    outputs = _outputs(case, tmp_path / "out")
    allowed = {"REG": ct_errors | pet_errors, "PT": pet_errors | ct_errors, "SC": ct_errors}
    for kind in ("REG", "PT", "SC"):
        for path in outputs[kind]:
            errors = dciodvfy_errors(path)
            assert errors <= allowed[kind] | {LATERALITY_QUIRK}, (kind, path.name, sorted(errors - allowed[kind]))


def test_no_overlong_decimal_strings_and_pet_image_type(tmp_path: Path) -> None:
    """The two faults dciodvfy found on the earlier writer: DS over 16 characters, PET Image Type SECONDARY."""
    outputs = _outputs(_study(tmp_path, complete=False), tmp_path / "out")
    for path in [*outputs["REG"], *outputs["PT"]]:
        assert not [e for e in dciodvfy_errors(path) if "Length invalid" in e or "Image Type" in e], path.name
    pt = pydicom.dcmread(outputs["PT"][0])
    assert list(pt.ImageType)[:2] == ["DERIVED", "PRIMARY"]
    reg = pydicom.dcmread(outputs["REG"][0])
    for item in reg.RegistrationSequence:
        assert item.MatrixRegistrationSequence[0].RegistrationTypeCodeSequence[0].CodingSchemeDesignator == "DCM"


def test_outputs_are_files_a_pacs_accepts_in_the_sources_study(tmp_path: Path) -> None:
    case = _study(tmp_path, complete=True)
    outputs = _outputs(case, tmp_path / "out")
    ct0 = pydicom.dcmread(case["ct_files"][0])
    source_series = {ct0.SeriesInstanceUID, pydicom.dcmread(case["pet_files"][0]).SeriesInstanceUID}
    series = set()
    for kind in ("REG", "PT", "SC"):
        for path in outputs[kind]:
            raw = path.read_bytes()
            assert raw[:128] == bytes(128) and raw[128:132] == b"DICM", path.name  # preamble and prefix
            ds = pydicom.dcmread(path)  # strict about the file meta it has just checked
            assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
            assert ds.file_meta.MediaStorageSOPClassUID == ds.SOPClassUID
            assert ds.StudyInstanceUID == case["study"]
            for keyword in ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "AccessionNumber", "StudyID"):
                assert ds.get(keyword) == ct0.get(keyword), (kind, keyword)
            series.add(ds.SeriesInstanceUID)
    assert len(series) == 3 and not series & source_series  # three new series
    reg = pydicom.dcmread(outputs["REG"][0])
    pet_frame = pydicom.dcmread(case["pet_files"][0]).FrameOfReferenceUID
    np.testing.assert_allclose(np.linalg.inv(registration_matrix(reg, pet_frame)), outputs["matrix"], atol=1e-12)


def test_secondary_capture_in_an_mra_study_passes(tmp_path: Path) -> None:
    """dsa-mra's overlays are Secondary Captures in the MRA's study."""
    mra = phantom_dicom.write_dicom_series(
        np.zeros((4, 16, 16), dtype=np.uint16), directory=tmp_path / "mr", modality="MR"
    )
    sc = write_secondary_capture(
        rgb=np.full((16, 24, 3), 90, dtype=np.uint8),
        fixed_files=mra,
        path=tmp_path / "overlay_sc.dcm",
        description="DSA overlay",
    )
    assert dciodvfy_errors(sc) <= dciodvfy_errors(mra[0]) | {LATERALITY_QUIRK}
    assert pydicom.dcmread(sc).StudyInstanceUID == pydicom.dcmread(mra[0]).StudyInstanceUID
