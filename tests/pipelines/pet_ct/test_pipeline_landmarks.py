"""The whole ``pet-ct`` pipeline with ``method: "landmarks"`` on a small generated CT/PET pair."""

import json
import subprocess
import sys
import types

import numpy as np
import pytest
import SimpleITK as sitk
from PIL import Image
from pydantic import ValidationError
from scipy import ndimage
from scipy.spatial.transform import Rotation

from worker.imaging.meta import ImageMeta
from worker.imaging.transforms import apply_matrix, sitk_to_matrix
from worker.pipelines import PIPELINES
from worker.pipelines.base import Artifact, PipelineInput, Progress
from worker.pipelines.errors import Cancelled, PipelineError
from worker.pipelines.pet_ct import mutual_information
from worker.pipelines.pet_ct.params import PetCtParams
from worker.pipelines.pet_ct.pipeline import run
from worker.pipelines.pet_ct.registration import Registration

#: Sphere centres in CT physical space, LPS mm: spread over z so they are not coplanar.
SPHERES_MM = np.array([[-3.0, -5.5, -6.0], [8.0, -4.0, -2.0], [0.0, 6.0, 3.0], [6.0, 4.0, 7.0], [2.0, -1.5, 0.0]])
SPHERE_RADIUS_MM = 2.0
CYLINDER_CENTRE_MM = (2.0, -1.5)  # off the image centre (0, 0) on purpose
CYLINDER_RADIUS_MM = 10.5
CYLINDER_HALF_LENGTH_MM = 10.0
ARTIFACTS = [
    "transform.json",
    "transform.tfm",
    "pet_on_ct.nii",
    "fusion_axial.png",
    "fusion_coronal.png",
    "fusion_sagittal.png",
    "checkerboard_axial.png",
    "fusion_montage.png",
    "report.json",
]


def _truth() -> np.ndarray:
    """Known rigid misalignment, fixed (CT) → moving (PET), LPS mm: a few degrees and mm."""
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("xyz", [4.0, -3.0, 6.0], degrees=True).as_matrix()
    matrix[:3, 3] = [1.5, -1.0, 0.8]
    return matrix


def _grid(size, spacing, origin):
    """Physical centres (n, 3), LPS mm, of an identity-direction grid, in numpy [k, j, i] order."""
    k, j, i = np.meshgrid(*(np.arange(n) for n in size[::-1]), indexing="ij")
    return np.stack([i, j, k], axis=-1).reshape(-1, 3) * spacing + origin


def _object(points_mm: np.ndarray, *, cylinder: float, sphere: float) -> np.ndarray:
    """Cylinder along z with hot spheres, evaluated at points in CT space (mm)."""
    radial = np.hypot(points_mm[:, 0] - CYLINDER_CENTRE_MM[0], points_mm[:, 1] - CYLINDER_CENTRE_MM[1])
    inside = (radial <= CYLINDER_RADIUS_MM) & (np.abs(points_mm[:, 2]) <= CYLINDER_HALF_LENGTH_MM)
    values = np.where(inside, cylinder, 0.0)
    for centre in SPHERES_MM:
        values[np.linalg.norm(points_mm - centre, axis=1) <= SPHERE_RADIUS_MM] = sphere
    return values


def _image(values: np.ndarray, size, spacing, origin) -> sitk.Image:
    image = sitk.GetImageFromArray(values.reshape(size[::-1]).astype(np.float32))
    image.SetSpacing(spacing)
    image.SetOrigin(origin)
    return image


def _input(image: sitk.Image, modality: str) -> PipelineInput:
    meta = ImageMeta(
        kind="volume",
        modality=modality,
        size=image.GetSize(),
        spacing=image.GetSpacing(),
        origin=image.GetOrigin(),
        direction=image.GetDirection(),
    )
    return PipelineInput(image=image, meta=meta)


def _phantom(truth: np.ndarray) -> dict[str, PipelineInput]:
    """CT 64×64×48 at 0.5 mm; PET 32×32×24 at 1 mm, blurred, showing the object moved by ``truth``."""
    ct_size, ct_spacing = (64, 64, 48), (0.5, 0.5, 0.5)
    ct_origin = tuple(-(n - 1) / 2 * s for n, s in zip(ct_size, ct_spacing, strict=True))
    ct_values = _object(_grid(ct_size, ct_spacing, ct_origin), cylinder=100.0, sphere=400.0)
    ct_values += np.random.default_rng(0).normal(0.0, 5.0, size=ct_values.shape)

    pet_size, pet_spacing, pet_origin = (32, 32, 24), (1.0, 1.0, 1.0), (-15.0, -16.0, -11.0)
    pet_points = _grid(pet_size, pet_spacing, pet_origin)
    in_ct = (pet_points - truth[:3, 3]) @ truth[:3, :3]  # truth⁻¹ applied to each PET point (rotation orthonormal)
    pet_values = _object(in_ct, cylinder=50.0, sphere=1000.0).reshape(pet_size[::-1])
    pet_values = ndimage.gaussian_filter(pet_values, sigma=1.0)
    return {
        "fixed": _input(_image(ct_values, ct_size, ct_spacing, ct_origin), "CT"),
        "moving": _input(_image(pet_values, pet_size, pet_spacing, pet_origin), "PT"),
    }


def _params(truth: np.ndarray, **extra) -> PetCtParams:
    return PetCtParams.model_validate(
        {
            "method": "landmarks",
            "landmarks": {"fixed_mm": SPHERES_MM.tolist(), "moving_mm": apply_matrix(truth, SPHERES_MM).tolist()},
            **extra,
        }
    )


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One affine landmark run on the phantom, with validation points and a recording progress."""
    truth = _truth()
    inputs = _phantom(truth)
    calls = []
    validation_ct = np.array([[0.0, 0.0, -8.0], [5.0, 5.0, 5.0], [-4.0, 3.0, 1.0]])
    params = _params(
        truth,
        validation_points={
            "fixed_mm": validation_ct.tolist(),
            "moving_mm": apply_matrix(truth, validation_ct).tolist(),
        },
    )
    progress = Progress(lambda stage, fraction: calls.append((stage, fraction)))
    workdir = tmp_path_factory.mktemp("landmarks")
    result = run(inputs, params, progress, workdir)
    return types.SimpleNamespace(truth=truth, inputs=inputs, calls=calls, result=result, workdir=workdir)


def test_run_recovers_the_known_matrix(finished):
    transform = finished.result.summary["transform"]
    assert transform["type"] == "affine"
    assert np.max(np.abs(np.array(transform["matrix"]) - finished.truth)) < 1e-6


def test_every_artifact_exists_and_decodes(finished):
    artifacts = {artifact.name: artifact for artifact in finished.result.artifacts}
    assert list(artifacts) == ARTIFACTS
    for artifact in artifacts.values():
        assert artifact.path.is_file()
        assert artifact.path.parent == finished.workdir
    ct = finished.inputs["fixed"].image
    resampled = sitk.ReadImage(str(artifacts["pet_on_ct.nii"].path))
    assert resampled.GetSize() == ct.GetSize()
    assert resampled.GetSpacing() == pytest.approx(ct.GetSpacing())
    assert resampled.GetOrigin() == pytest.approx(ct.GetOrigin())
    tfm = sitk_to_matrix(sitk.ReadTransform(str(artifacts["transform.tfm"].path)))
    assert np.max(np.abs(tfm - finished.truth)) < 1e-6
    assert json.loads(artifacts["transform.json"].path.read_text()) == finished.result.summary["transform"]
    assert json.loads(artifacts["report.json"].path.read_text()) == finished.result.summary["report"]
    for name in ARTIFACTS:
        if name.endswith(".png"):
            with Image.open(artifacts[name].path) as image:
                image.load()
                assert image.mode == ("L" if name.startswith("checkerboard") else "RGB")
    with Image.open(artifacts["fusion_axial.png"].path) as image:
        assert image.size == (64, 64)
    with Image.open(artifacts["fusion_montage.png"].path) as image:
        assert image.size == (4 * 64 + 3 * 2, 3 * 64 + 2 * 2)  # 12 axial slices, 4 per row


def test_pet_on_ct_puts_each_hot_sphere_on_its_ct_position(finished):
    resampled = sitk.ReadImage(str(finished.workdir / "pet_on_ct.nii"))
    values = sitk.GetArrayFromImage(resampled).ravel()
    points = _grid(resampled.GetSize(), resampled.GetSpacing(), resampled.GetOrigin())
    for centre in SPHERES_MM:
        near = np.linalg.norm(points - centre, axis=1) <= 3.5
        weights = np.clip(values[near] - 50.0, 0.0, None)  # above the cylinder's uptake
        centroid = (points[near] * weights[:, None]).sum(axis=0) / weights.sum()
        assert np.linalg.norm(centroid - centre) < 0.3


def test_report_holds_fre_validation_stages_and_fused_slices(finished):
    report = finished.result.summary["report"]
    assert report["method"] == "landmarks"
    registration = report["registration"]
    assert registration["n_points"] == len(SPHERES_MM)
    assert len(registration["fre_mm"]["per_point"]) == len(SPHERES_MM)
    assert registration["fre_mm"]["max"] < 1e-6
    assert registration["metric"]["value"] == pytest.approx(registration["fre_mm"]["mean"])
    validation = report["validation"]
    assert validation["n"] == 3
    for key in ("MD_x", "MD_y", "MD_z", "MDE_xy", "mean_3d_mm", "max_3d_mm"):
        assert validation[key] < 1e-6
    assert set(report["stage_seconds"]) == {"register", "resample", "fuse", "report"}
    document = {**finished.result.summary, "artifacts": [a.name for a in finished.result.artifacts]}
    assert PIPELINES["pet-ct"].result_document(document) == document
    assert [stage for stage, _ in finished.calls] == ["register", "resample", "fuse", "report"]
    fractions = [fraction for _, fraction in finished.calls]
    assert fractions == sorted(fractions)


def test_fused_slices_pass_through_the_ct_object_centre(finished):
    ct = finished.inputs["fixed"].image
    foreground = np.argwhere(sitk.GetArrayViewFromImage(ct) > 50.0)[:, ::-1]  # ITK (i, j, k)
    expected = np.rint(foreground.mean(axis=0))
    fusion = finished.result.summary["report"]["fusion"]
    assert np.abs(np.array(fusion["centre_index"]) - expected).max() <= 1
    assert fusion["centre_index"][:2] != [31, 31]  # the object is off the image centre
    assert fusion["slices"] == {
        "axial": fusion["centre_index"][2],
        "coronal": fusion["centre_index"][1],
        "sagittal": fusion["centre_index"][0],
    }
    low, high = foreground[:, 2].min(), foreground[:, 2].max()
    assert len(fusion["montage_axial"]) == 12
    assert low <= min(fusion["montage_axial"]) and max(fusion["montage_axial"]) <= high


def test_rigid_landmarks_recover_the_rigid_matrix(tmp_path):
    truth = _truth()
    result = run(_phantom(truth), _params(truth, landmark_transform="rigid"), Progress(), tmp_path)
    assert result.summary["transform"]["type"] == "rigid"
    assert np.max(np.abs(np.array(result.summary["transform"]["matrix"]) - truth)) < 1e-6
    assert "validation" not in result.summary["report"]


def test_a_method_only_supplies_a_registration(tmp_path, monkeypatch):
    """An MI-style method module: its matrix is used as is and its artifacts are appended."""
    truth = _truth()
    extra = tmp_path / "elastix.log"
    extra.write_text("log\n")
    seen = {}

    def register(*, fixed, moving, params, progress, workdir):
        seen.update(fixed=fixed, moving=moving, workdir=workdir)
        return Registration(
            matrix=truth,
            transform_type="rigid",
            report={"metric": {"name": "mi", "value": -0.5}, "iterations": 3},
            artifacts=[Artifact("elastix.log", extra, "text/plain")],
        )

    monkeypatch.setattr(mutual_information, "register", register)
    inputs = _phantom(truth)
    result = run(inputs, PetCtParams(method="mi-3d"), Progress(), tmp_path)
    assert seen["fixed"] is inputs["fixed"] and seen["moving"] is inputs["moving"] and seen["workdir"] == tmp_path
    assert result.summary["transform"] == {"type": "rigid", "matrix": truth.tolist()}
    assert result.summary["report"]["registration"]["iterations"] == 3
    assert [artifact.name for artifact in result.artifacts] == [*ARTIFACTS, "elastix.log"]


def test_cancellation_at_a_stage_boundary_stops_the_run(tmp_path):
    def report(stage, fraction):
        if stage == "fuse":
            raise Cancelled

    truth = _truth()
    with pytest.raises(Cancelled):
        run(_phantom(truth), _params(truth), Progress(report), tmp_path)
    assert (tmp_path / "pet_on_ct.nii").is_file()
    assert not (tmp_path / "report.json").exists()


def test_inputs_must_be_present_3d_volumes(tmp_path):
    truth = _truth()
    inputs = _phantom(truth)
    with pytest.raises(PipelineError) as caught:
        run({"fixed": inputs["fixed"]}, _params(truth), Progress(), tmp_path)
    assert (caught.value.code, caught.value.field) == ("missing-input", "inputs.moving")
    flat = _input(sitk.Image(8, 8, sitk.sitkFloat32), "PT")
    with pytest.raises(PipelineError) as caught:
        run({"fixed": inputs["fixed"], "moving": flat}, _params(truth), Progress(), tmp_path)
    assert (caught.value.code, caught.value.field) == ("not-a-volume", "inputs.moving")


@pytest.mark.parametrize(
    ("payload", "loc"),
    [
        ({"scale": [1.0, 0.0, 1.0]}, ("scale", 1)),
        ({"scale": [1.0, 1.0]}, ("scale", 2)),
        ({"thresholds": {"ct": 300}}, ("thresholds", "ct")),
        ({"thresholds": {"pet": -1}}, ("thresholds", "pet")),
        ({"fusion": {"alpha_ct": 1.5}}, ("fusion", "alpha_ct")),
        ({"fusion": {"alpha_pet": -0.1}}, ("fusion", "alpha_pet")),
        ({"validation_points": {"fixed_mm": [], "moving_mm": []}}, ("validation_points", "fixed_mm")),
        ({"validation_points": {"fixed_mm": [[0, 0, 0]], "moving_mm": [[0, 0, 0], [1, 1, 1]]}}, ("validation_points",)),
        ({"method": "icp"}, ("method",)),
        ({"colour": "red"}, ("colour",)),
    ],
)
def test_bad_params_name_their_field(payload, loc):
    with pytest.raises(ValidationError) as caught:
        PetCtParams.model_validate(payload)
    assert loc in [error["loc"] for error in caught.value.errors()]


def test_geometry_corrections_are_refused_with_landmarks():
    truth = _truth()
    for name in ("scale", "fov_offset_mm"):
        with pytest.raises(ValidationError) as caught:
            _params(truth, **{name: [1.0, 1.0, 1.0]})
        assert (name,) in [error["loc"] for error in caught.value.errors()]


def test_params_defaults_and_auto_thresholds():
    params = PetCtParams.model_validate({"thresholds": "auto"})
    assert params.method == "mi-3d"
    assert (params.thresholds.ct, params.thresholds.pet) == ("auto", "auto")
    assert params.fill_holes is True
    assert (params.fusion.alpha_ct, params.fusion.alpha_pet) == (0.4, 0.6)
    assert PetCtParams.model_validate({"thresholds": {"ct": 18, "pet": 20}}).thresholds.ct == 18
    with pytest.raises(ValidationError):
        params.method = "landmarks"  # frozen


def test_a_few_stray_bright_voxels_do_not_stretch_the_montage(tmp_path, finished):
    truth = _truth()
    inputs = _phantom(truth)
    ct = inputs["fixed"].image
    for index in ((0, 0, 0), (63, 63, 47), (0, 63, 1)):
        ct[index] = 400.0
    result = run({"fixed": _input(ct, "CT"), "moving": inputs["moving"]}, _params(truth), Progress(), tmp_path)
    assert (
        result.summary["report"]["fusion"]["montage_axial"]
        == finished.result.summary["report"]["fusion"]["montage_axial"]
    )


def test_params_load_without_simpleitk_or_numba():
    """The API validates job parameters without loading the imaging stack."""
    code = "import sys, worker.pipelines.pet_ct.params; print(sorted({'SimpleITK', 'numba'} & set(sys.modules)))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == "[]"


def _in_plane_truth() -> np.ndarray:
    """A misalignment the thesis' slice affine can express: in-plane rotation and shift, and the z
    offset between the phantom's central slices (PET 1.0 mm − CT 0.25 mm)."""
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("z", 5.0, degrees=True).as_matrix()
    matrix[:3, 3] = [1.5, -1.0, 0.75]
    return matrix


def _slice_params(truth: np.ndarray, method: str = "landmarks") -> PetCtParams:
    """[x, y] landmarks on the central slices (CT z 0.25 mm), and validation points off that slice."""
    on_ct_slice = np.c_[SPHERES_MM[:, :2], np.full(len(SPHERES_MM), 0.25)]
    validation_ct = np.array([[0.0, 0.0, -8.0], [5.0, 5.0, 5.0], [-4.0, 3.0, 1.0]])
    return PetCtParams.model_validate(
        {
            "method": method,
            "landmarks": {
                "fixed_mm": on_ct_slice[:, :2].tolist(),
                "moving_mm": apply_matrix(truth, on_ct_slice)[:, :2].tolist(),
            },
            "validation_points": {
                "fixed_mm": validation_ct.tolist(),
                "moving_mm": apply_matrix(truth, validation_ct).tolist(),
            },
        }
    )


def test_slice_landmarks_give_the_thesis_affine_as_the_job_transform(tmp_path):
    truth = _in_plane_truth()
    result = run(_phantom(truth), _slice_params(truth), Progress(), tmp_path)
    transform, report = result.summary["transform"], result.summary["report"]
    assert transform["type"] == "affine"
    assert np.max(np.abs(np.array(transform["matrix"]) - truth)) < 1e-9
    assert report["registration"]["landmark_transform"] == "affine-2d"
    assert report["registration"]["fre_mm"]["max"] < 1e-9
    slice_fit = report["slice_landmarks"]
    assert slice_fit["matrix"] == transform["matrix"]
    assert slice_fit["central_slice_z_mm"] == pytest.approx({"fixed": 0.25, "moving": 1.0})
    assert np.array(slice_fit["matrix_2d"]).shape == (3, 3)
    for metrics in (report["validation"], slice_fit["validation"]):
        assert max(metrics["MD_x"], metrics["MD_y"], metrics["MD_z"], metrics["MDE_xy"]) < 1e-9


def test_slice_landmarks_are_reported_beside_another_methods_fit(tmp_path, monkeypatch):
    """mi-3d (stubbed to a fit 1 mm off in x) is the job's transform; the slice affine and the error
    metrics of both sit side by side in the report."""
    truth = _in_plane_truth()
    off = truth.copy()
    off[0, 3] += 1.0

    def register(*, fixed, moving, params, progress, workdir):
        return Registration(matrix=off, transform_type="rigid", report={"metric": {"name": "mi", "value": -0.5}})

    monkeypatch.setattr(mutual_information, "register", register)
    result = run(_phantom(truth), _slice_params(truth, method="mi-3d"), Progress(), tmp_path)
    report = result.summary["report"]
    assert result.summary["transform"]["matrix"] == off.tolist()
    assert report["validation"]["MDE_xy"] == pytest.approx(1.0)  # 1 mm in PET x, turned 5° back into the CT frame
    assert report["validation"]["MD_z"] == pytest.approx(0.0, abs=1e-9)
    assert np.max(np.abs(np.array(report["slice_landmarks"]["matrix"]) - truth)) < 1e-9
    assert report["slice_landmarks"]["validation"]["MDE_xy"] < 1e-9


def test_slice_landmarks_on_an_oblique_image_are_refused_as_not_axial(tmp_path):
    truth = _in_plane_truth()
    inputs = _phantom(truth)
    ct = inputs["fixed"].image
    ct.SetDirection(Rotation.from_euler("x", 10.0, degrees=True).as_matrix().ravel().tolist())
    with pytest.raises(PipelineError) as caught:
        run({"fixed": _input(ct, "CT"), "moving": inputs["moving"]}, _slice_params(truth), Progress(), tmp_path)
    assert (caught.value.code, caught.value.field) == ("not-axial", "inputs.fixed")
    assert "10.00°" in caught.value.detail


def test_a_hand_built_landmark_params_without_landmarks_is_a_parameter_error(tmp_path):
    params = PetCtParams.model_construct(method="landmarks", landmarks=None)  # skips the validator
    with pytest.raises(PipelineError) as caught:
        run(_phantom(_truth()), params, Progress(), tmp_path)
    assert (caught.value.code, caught.value.field) == ("invalid-parameter", "params.landmarks")
