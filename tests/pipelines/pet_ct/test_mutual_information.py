"""mi-3d and mi-slice on small phantoms, elastix hygiene and failure mapping."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from tests.phantoms.pet_ct import SIZES, as_input, thesis_phantom
from worker.imaging.elastix import run_elastix, transform_map_to_matrix, write_transform_parameter_file
from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct.mutual_information import MiSettings, parameter_map, register
from worker.pipelines.pet_ct.params import PetCtParams
from worker.pipelines.pet_ct.resample import resample_onto

SMALL = SIZES["small"]
CT_VOXEL = np.asarray(SMALL["ct_spacing"])
#: Fewer iterations than the service default: enough on the small phantom, and quick.
FAST = MiSettings(iterations=(120, 120))


def _register(case, tmp_path: Path, settings: MiSettings = FAST, **params):
    p = PetCtParams(fov_offset_mm=case.fov_offset_mm, thresholds={"ct": 18, "pet": 20}, **params)
    return register(
        fixed=as_input(case.ct, modality="CT"),
        moving=as_input(case.pet, modality="PT"),
        params=p,
        progress=lambda stage, fraction: None,
        workdir=tmp_path,
        settings=settings,
    )


def _errors(case, matrix: np.ndarray) -> np.ndarray:
    mapped = case.points_fixed_mm @ matrix[:3, :3].T + matrix[:3, 3]
    return np.abs(mapped - case.points_moving_mm)


def test_mi_3d_recovers_a_known_misalignment_within_two_ct_voxels(tmp_path: Path) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(3.0, -2.0, 4.0),
        translation_mm=(2.5, -3.0, 1.5),
        z_offset_mm=7.0,
        rng=np.random.default_rng(3),
    )
    before = _errors(case, np.eye(4) + np.pad(np.array(case.fov_offset_mm)[:, None], ((0, 1), (3, 0))))
    assert (before.max(axis=0) > 2 * CT_VOXEL).any()  # the offset alone does not align them
    result = _register(case, tmp_path)
    assert (_errors(case, result.matrix) <= 2 * CT_VOXEL).all()
    assert result.transform_type == "rigid"
    np.testing.assert_allclose(result.matrix[:3, :3] @ result.matrix[:3, :3].T, np.eye(3), atol=1e-6)
    names = {a.name for a in result.artifacts}
    assert {"TransformParameters.txt", "elastix.log", "mask_ct.png", "mask_pet.png", "metric_plot.png"} <= names
    assert all(a.path.is_file() and a.path.parent == tmp_path for a in result.artifacts)
    steps = [s["step"] for s in result.report["steps"]]
    assert steps == ["prealign", "scaling", "binarisation", "hole_filling", "registration"]
    assert set(result.report["iterations"]) == {"prepass", "refine"}  # refine: "intensity" is the default
    assert len(result.report["iterations"]["prepass"]) == len(FAST.prepass_shrink)
    assert len(result.report["iterations"]["refine"]) == 1
    assert result.report["metric"]["value"] < 0  # elastix minimises -MI


@pytest.mark.parametrize("refine", ["intensity", "none"])
def test_mi_3d_captures_a_misalignment_wider_than_the_sampling_band(tmp_path: Path, refine: str) -> None:
    # 6–10° and 5–7 mm per axis: a mask pass sampled only in the 1.5 mm band sees a constant PET mask
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(8.0, -6.0, 10.0),
        translation_mm=(6.0, -7.0, 5.0),
        z_offset_mm=6.0,
        rng=np.random.default_rng(0),
    )
    result = _register(case, tmp_path, refine=refine)
    assert (_errors(case, result.matrix) <= 2 * CT_VOXEL).all()
    assert list(result.report["iterations"]) == ["prepass", "refine" if refine == "intensity" else "masks"]


def test_mi_3d_without_fov_offset_uses_centres_of_mass(tmp_path: Path) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(1.0, 2.0, -3.0),
        translation_mm=(1.0, 2.0, -1.0),
        z_offset_mm=6.0,
        rng=np.random.default_rng(4),
    )
    p = PetCtParams(thresholds={"ct": 18, "pet": 20})
    result = register(
        fixed=as_input(case.ct, modality="CT"),
        moving=as_input(case.pet, modality="PT"),
        params=p,
        progress=lambda stage, fraction: None,
        workdir=tmp_path,
        settings=FAST,
    )
    assert result.report["steps"][0]["params"]["source"] == "centres_of_mass"
    assert (_errors(case, result.matrix) <= 2 * CT_VOXEL).all()


def test_mi_3d_with_a_wrong_pet_header_and_scale_is_affine_in_header_space(tmp_path: Path) -> None:
    # the magnification case: the header says 1/3.4 of the true in-plane size, scale restores it
    case = thesis_phantom(
        **SMALL,
        pet_header_spacing=(0.8 / 3.4, 0.8 / 3.4, 1.5),
        rotation_deg=(0.0, 0.0, 3.0),
        translation_mm=(1.0, -1.0, 0.5),
        z_offset_mm=2.0,
        rng=np.random.default_rng(5),
    )
    result = _register(case, tmp_path, scale=case.scale)
    assert result.transform_type == "affine"
    np.testing.assert_allclose(result.matrix, case.matrix_true, atol=0.5)
    mapped = case.points_fixed_mm @ result.matrix[:3, :3].T + result.matrix[:3, 3]
    header = np.asarray(case.pet.GetSpacing())
    assert (np.abs(mapped - case.points_moving_mm) <= 2 * CT_VOXEL / np.asarray(case.scale)).all()
    assert (np.abs(mapped - case.points_moving_mm)[:, :2] <= 2 * CT_VOXEL[:2] / (0.8 / header[:2])).all()
    # the elastix artifact is the same matrix, on its own (no initial transform in the job's scratch)
    tmap = sitk.ReadParameterFile(str(tmp_path / "TransformParameters.txt"))
    assert tmap["InitialTransformParameterFileName"] == ("NoInitialTransform",)
    np.testing.assert_allclose(transform_map_to_matrix(tmap), result.matrix, atol=1e-9)


def test_transform_parameter_file_resamples_like_the_matrix(tmp_path: Path) -> None:
    fixed = sitk.Image([16, 20, 12], sitk.sitkFloat32)
    fixed.SetSpacing((0.7, 0.6, 1.1))
    fixed.SetOrigin((-3.0, 4.0, 10.0))
    noise = np.random.default_rng(8).normal(size=(14, 22, 18)).astype(np.float32)
    moving = sitk.SmoothingRecursiveGaussian(sitk.GetImageFromArray(noise), 1.5)
    moving.SetSpacing((0.6, 0.65, 1.0))
    moving.SetOrigin((-3.5, 3.0, 9.5))
    m = np.eye(4)  # an affine map: rotation with slight scaling
    m[:3, :3] = np.reshape(sitk.Euler3DTransform((0, 0, 0), 0.05, -0.03, 0.08).GetMatrix(), (3, 3)) @ np.diag(
        [1.03, 0.98, 1.0]
    )
    m[:3, 3] = (0.4, -0.3, 0.6)
    path = write_transform_parameter_file(matrix4=m, reference=fixed, path=tmp_path / "TransformParameters.txt")
    tmap = sitk.ReadParameterFile(str(path))
    np.testing.assert_allclose(transform_map_to_matrix(tmap), m, atol=1e-12)
    tfx = sitk.TransformixImageFilter()
    tfx.SetTransformParameterMap(tmap)
    tfx.SetMovingImage(moving)
    tfx.SetOutputDirectory(str(tmp_path))
    tfx.LogToConsoleOff()
    tfx.Execute()
    out = tfx.GetResultImage()
    assert out.GetSize() == fixed.GetSize() and np.allclose(out.GetOrigin(), fixed.GetOrigin())
    expected = sitk.GetArrayFromImage(resample_onto(moving=moving, reference=fixed, matrix=m))
    ones = sitk.Image(moving.GetSize(), sitk.sitkFloat32) + 1.0
    ones.CopyInformation(moving)
    inside = sitk.GetArrayFromImage(resample_onto(moving=ones, reference=fixed, matrix=m, interpolator="nearest")) > 0
    diff = np.abs(sitk.GetArrayFromImage(out) - expected)[inside]
    assert inside.sum() > 1000
    assert diff.max() < 1e-3 * np.ptp(sitk.GetArrayFromImage(moving))


def test_mi_slice_recovers_an_in_plane_misalignment(tmp_path: Path) -> None:
    # z is exactly right after the FOV offset: only rotation about z and an x/y shift remain
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(0.0, 0.0, 4.0),
        translation_mm=(3.0, -2.0, 0.0),
        z_offset_mm=5.0,
        rng=np.random.default_rng(6),
    )
    result = _register(case, tmp_path, method="mi-slice")
    err = _errors(case, result.matrix)
    assert (err <= 2 * CT_VOXEL).all()
    assert result.matrix[2, :3] == pytest.approx([0.0, 0.0, 1.0])  # z untouched
    assert "z is not corrected" in result.report["limitation"]


def test_mi_slice_captures_a_wide_in_plane_misalignment(tmp_path: Path) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(0.0, 0.0, -10.0),
        translation_mm=(8.0, -8.0, 0.0),
        z_offset_mm=5.0,
        rng=np.random.default_rng(6),
    )
    result = _register(case, tmp_path, method="mi-slice")
    assert (_errors(case, result.matrix) <= 2 * CT_VOXEL).all()


def test_mi_slice_cannot_correct_z(tmp_path: Path) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(0.0, 0.0, 2.0),
        translation_mm=(1.0, 1.0, 3.0),
        z_offset_mm=5.0,
        rng=np.random.default_rng(7),
    )
    result = _register(case, tmp_path, method="mi-slice")
    err = _errors(case, result.matrix)
    assert (err[:, :2] <= 2 * CT_VOXEL[:2]).all()
    np.testing.assert_allclose(err[:, 2], 3.0, atol=1e-6)  # the 3 mm residual z shift stays


def test_elastix_writes_nothing_into_the_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(0.0, 0.0, 1.0),
        translation_mm=(0.5, 0.0, 0.0),
        z_offset_mm=0.0,
        rng=np.random.default_rng(8),
    )
    work = tmp_path / "work"
    work.mkdir()
    before = sorted(os.listdir(cwd))
    _register(case, work)
    assert sorted(os.listdir(cwd)) == before
    assert not list(work.rglob("result.*"))


def test_elastix_failure_becomes_a_pipeline_error_with_log_lines(tmp_path: Path) -> None:
    img = sitk.GetImageFromArray(np.random.default_rng(0).random((8, 8, 8)).astype(np.float32))
    pmap = parameter_map(dimension=3, transform="rigid", metric="mi", settings=FAST)
    pmap["Metric"] = "NoSuchMetric"
    with pytest.raises(PipelineError) as err:
        run_elastix(fixed=img, moving=img, parameter_maps=[pmap], output_dir=tmp_path / "run")
    assert err.value.code == "elastix-failed"
    assert "NoSuchMetric" in err.value.detail
    assert any("NoSuchMetric" in e["log_line"] for e in err.value.errors)
    assert (tmp_path / "run" / "elastix.log").is_file()


def test_euler_map_converts_to_the_itk_matrix() -> None:
    tmap = {
        "Transform": ("EulerTransform",),
        "FixedImageDimension": ("3",),
        "TransformParameters": ("0.1", "-0.05", "0.2", "1", "2", "3"),
        "CenterOfRotationPoint": ("5", "6", "7"),
    }
    m = transform_map_to_matrix(tmap)
    tx = sitk.Euler3DTransform((5, 6, 7), 0.1, -0.05, 0.2, (1, 2, 3))
    p = np.array([1.0, -4.0, 9.0])
    np.testing.assert_allclose(m[:3, :3] @ p + m[:3, 3], tx.TransformPoint(tuple(p)), atol=1e-9)


def test_parameter_map_refuses_unknown_choices() -> None:
    with pytest.raises(ValueError, match="transform"):
        parameter_map(dimension=3, transform="shear", metric="mi", settings=FAST)
    with pytest.raises(ValueError, match="metric"):
        parameter_map(dimension=3, transform="rigid", metric="cc", settings=FAST)


def test_refine_and_nonrigid_passes(tmp_path: Path) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(2.0, 1.0, -3.0),
        translation_mm=(1.5, -1.0, 1.0),
        z_offset_mm=4.0,
        rng=np.random.default_rng(9),
    )
    light = MiSettings(iterations=(100, 100), samples=2000, refine_iterations=60, nonrigid_iterations=20)
    result = _register(case, tmp_path, settings=light, refine="intensity", nonrigid=True)
    assert (_errors(case, result.matrix) <= 2 * CT_VOXEL).all()  # the linear part
    assert set(result.report["iterations"]) == {"prepass", "refine", "nonrigid"}
    assert "LINEAR part" in result.report["nonrigid"]
    field = sitk.ReadImage(str(next(a.path for a in result.artifacts if a.name == "deformation_field.nii.gz")))
    assert field.GetNumberOfComponentsPerPixel() == 3
    # p + u(p) is the PET point: check at the validation points (nearest voxel of the field)
    for p, q in zip(case.points_fixed_mm, case.points_moving_mm, strict=True):
        u = np.array(field[field.TransformPhysicalPointToIndex(tuple(p))])
        assert np.all(np.abs(p + u - q) <= 2 * CT_VOXEL + np.asarray(field.GetSpacing()))
    assert not list(tmp_path.glob("deformationField.*"))


@pytest.mark.parametrize(("transform", "metric"), [("similarity", "ncc"), ("affine", "msd")])
def test_other_transforms_and_metrics(tmp_path: Path, transform: str, metric: str) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(1.0, -2.0, 2.0),
        translation_mm=(1.0, 1.5, -1.0),
        z_offset_mm=2.0,
        rng=np.random.default_rng(10),
    )
    result = _register(case, tmp_path, transform=transform, metric=metric)
    assert result.transform_type == transform
    assert result.report["metric"]["name"] in {"AdvancedNormalizedCorrelation", "AdvancedMeanSquares"}
    assert (_errors(case, result.matrix) <= 2 * CT_VOXEL).all()


def test_elastix_console_output_goes_to_the_run_log_not_stdout(tmp_path: Path, capfd) -> None:
    case = thesis_phantom(
        **SMALL,
        rotation_deg=(1.0, 0.0, 1.0),
        translation_mm=(0.5, 0.0, 0.0),
        z_offset_mm=1.0,
        rng=np.random.default_rng(8),
    )
    result = _register(case, tmp_path, refine="none")
    captured = capfd.readouterr()
    assert "Writing image" not in captured.out and "Writing image" not in captured.err
    assert result.report["metric"]["value"] < 0
