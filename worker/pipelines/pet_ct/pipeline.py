"""The ``pet-ct`` pipeline: register PET (moving) to CT (fixed), then resample, fuse and report.

Stages, in order (``progress.stage``): ``register`` (method-specific), ``resample``, ``fuse``,
``report``. A method only supplies a :class:`~.registration.Registration` — the fixed→moving 4×4 matrix, its
type, its own report and artifacts — and everything after it is shared:

- ``"landmarks"``: the closed-form point-pair fit of :mod:`worker.pipelines.pet_ct.landmarks`
  (3D points, or the thesis' ``[x, y]`` pairs on the central axial slices);
- ``"mi-3d"`` / ``"mi-slice"``: :func:`worker.pipelines.pet_ct.mutual_information.register`
  (mutual information on the binarised volumes, then on the intensities).

Artifacts (names are part of the README): ``transform.json``, ``transform.tfm``,
``pet_on_ct.nii``, ``fusion_axial.png``, ``fusion_coronal.png``, ``fusion_sagittal.png``,
``checkerboard_axial.png``, ``fusion_montage.png``, ``report.json``, then the method's own. When
both inputs were uploaded as DICOM (``PipelineInput.dicom_files`` non-empty) the ``dicom`` stage
adds ``registration.dcm`` (Spatial Registration), ``pet_on_ct_dicom.zip`` (the resampled PET as a
PT series in the CT's frame of reference) and ``fusion_montage_sc.dcm`` (RGB Secondary Capture of
the montage); see :mod:`worker.imaging.dicom_out`.
The fused slices pass through the centre of the CT's foreground (voxels above its Otsu
threshold); the montage shows :data:`MONTAGE_SLICES` axial slices spread over that foreground.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk
from PIL import Image

from worker.imaging import dicom_out, fusion
from worker.imaging.transforms import write_itk_transform
from worker.pipelines.base import Artifact, PipelineInput, PipelineResult, Progress
from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct import mutual_information
from worker.pipelines.pet_ct.landmarks import (
    central_slice_z_mm,
    fit_affine,
    fit_rigid,
    registration_errors,
    slice_affine,
)
from worker.pipelines.pet_ct.metrics import point_errors
from worker.pipelines.pet_ct.params import FusionParams, LandmarkPairs, PetCtParams, PointPairs
from worker.pipelines.pet_ct.registration import Registration
from worker.pipelines.pet_ct.resample import resample_onto

#: Overall job fraction at the start of each stage.
STAGES = {"register": 0.0, "resample": 0.7, "fuse": 0.8, "dicom": 0.9, "report": 0.95}
MONTAGE_SLICES = 12
MONTAGE_COLUMNS = 4
CHECKERBOARD_TILES = 8
#: Voxels the foreground centre is estimated from at most (the CT is block-averaged beyond that).
_CENTRE_VOXELS = 1 << 22
#: Fraction of the CT foreground left out at each end of its extent (see ``_object_centre``).
_EXTENT_TRIM = 0.005


def run(inputs: dict[str, PipelineInput], params: PetCtParams, progress: Progress, workdir: Path) -> PipelineResult:
    """Register ``inputs["moving"]`` (PET) to ``inputs["fixed"]`` (CT) and write every output into ``workdir``."""
    fixed, moving = _volume(inputs, "fixed"), _volume(inputs, "moving")
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with progress.stage("register", STAGES["register"]):
        registration = register(fixed=fixed, moving=moving, params=params, progress=progress, workdir=workdir)
    return write_outputs(
        fixed=fixed.image,
        moving=moving.image,
        registration=registration,
        params=params,
        progress=progress,
        workdir=workdir,
        dicom_files=(fixed.dicom_files, moving.dicom_files),
    )


def register(
    *,
    fixed: PipelineInput,
    moving: PipelineInput,
    params: PetCtParams,
    progress: Progress,
    workdir: Path,
) -> Registration:
    """Run the registration ``params.method`` names: the landmark fit or the MI methods."""
    if params.method == "landmarks":
        return _register_landmarks(params, fixed=fixed.image, moving=moving.image)
    return mutual_information.register(fixed=fixed, moving=moving, params=params, progress=progress, workdir=workdir)


def write_outputs(
    *,
    fixed: sitk.Image,
    moving: sitk.Image,
    registration: Registration,
    params: PetCtParams,
    progress: Progress,
    workdir: Path,
    dicom_files: tuple[Sequence[Path], Sequence[Path]] = ((), ()),
) -> PipelineResult:
    """Stages ``resample``, ``fuse``, ``dicom`` and ``report`` for any method's ``registration``; returns the job result.

    ``dicom_files`` are the (CT, PET) uploads' DICOM files; the ``dicom`` stage runs when both are non-empty.
    """
    matrix = np.asarray(registration.matrix, dtype=float)
    with progress.stage("resample", STAGES["resample"]):
        pet_on_ct = resample_onto(moving=moving, reference=fixed, matrix=matrix)
        resampled = _write_image(pet_on_ct, workdir / "pet_on_ct.nii")
    with progress.stage("fuse", STAGES["fuse"]):
        images, fused = _fuse(ct=fixed, pet=pet_on_ct, alphas=params.fusion, workdir=workdir)
    dicom_outputs = []
    if all(dicom_files):
        with progress.stage("dicom", STAGES["dicom"]):
            dicom_outputs = _write_dicom(
                fixed_files=dicom_files[0],
                moving_files=dicom_files[1],
                pet_on_ct=pet_on_ct,
                registration=registration,
                workdir=workdir,
                registration_type="fiducials" if params.method == "landmarks" else "image",
            )
    with progress.stage("report", STAGES["report"]):
        transform = {"type": registration.transform_type, "matrix": matrix.tolist()}
        transform_files = [
            _write_json(transform, workdir / "transform.json"),
            Artifact("transform.tfm", write_itk_transform(matrix, workdir / "transform.tfm"), "text/plain"),
        ]
        report: dict[str, Any] = {
            "method": params.method,
            "registration": registration.report,
            "fusion": fused,
        }
        if params.validation_points is not None:
            fixed_mm, moving_mm = params.validation_points.arrays()
            report["validation"] = point_errors(fixed_mm=fixed_mm, moving_mm=moving_mm, matrix=matrix)
        if params.landmarks is not None and params.landmarks.dimension == 2:
            slice_fit = _slice_landmarks(params.landmarks, params.validation_points, fixed=fixed, moving=moving)
            report["slice_landmarks"] = slice_fit.report
    # Written after the stage closes so that its own time is in the file.
    report["stage_seconds"] = dict(progress.stage_seconds)
    artifacts = [*transform_files, resampled, *images, *dicom_outputs, _write_json(report, workdir / "report.json")]
    return PipelineResult(
        summary={"transform": transform, "report": report},
        artifacts=[*artifacts, *registration.artifacts],
    )


def _write_dicom(
    *,
    fixed_files: Sequence[Path],
    moving_files: Sequence[Path],
    pet_on_ct: sitk.Image,
    registration: Registration,
    workdir: Path,
    registration_type: str,
) -> list[Artifact]:
    """REG, PT series zip and montage Secondary Capture (the montage PNG is already in ``workdir``).

    ``registration_type``: how the transform was found, for the REG's RegistrationTypeCodeSequence —
    ``"fiducials"`` for landmarks, ``"image"`` for mutual information.
    """
    reg = dicom_out.write_spatial_registration(
        fixed_files=fixed_files,
        moving_files=moving_files,
        matrix=np.asarray(registration.matrix, dtype=float),
        transform_type=registration.transform_type,
        path=workdir / "registration.dcm",
        registration_type=registration_type,
    )
    series = dicom_out.write_pet_series_zip(
        pet_on_ct=pet_on_ct,
        fixed_files=fixed_files,
        moving_files=moving_files,
        path=workdir / "pet_on_ct_dicom.zip",
    )
    with Image.open(workdir / "fusion_montage.png") as png:
        rgb = np.asarray(png.convert("RGB"))
    sc = dicom_out.write_secondary_capture(
        rgb=rgb,
        fixed_files=fixed_files,
        path=workdir / "fusion_montage_sc.dcm",
        description="PET/CT fusion montage",
    )
    return [
        Artifact(reg.name, reg, "application/dicom"),
        Artifact(series.name, series, "application/zip"),
        Artifact(sc.name, sc, "application/dicom"),
    ]


def _register_landmarks(params: PetCtParams, *, fixed: sitk.Image, moving: sitk.Image) -> Registration:
    """Closed-form landmark fit (no iterations); the metric is the mean fiducial registration error, mm.

    ``[x, y]`` landmarks give the thesis' slice affine (:func:`_slice_landmarks`), ``[x, y, z]`` ones the 3D fit.
    """
    landmarks = params.landmarks
    if landmarks is None:  # PetCtParams refuses method "landmarks" without them; a hand-built params may not
        raise PipelineError("invalid-parameter", "method 'landmarks' needs params.landmarks", field="params.landmarks")
    if landmarks.dimension == 2:
        return _slice_landmarks(landmarks, params.validation_points, fixed=fixed, moving=moving)
    fixed_mm, moving_mm = landmarks.arrays()
    fit = fit_affine if params.landmark_transform == "affine" else fit_rigid
    matrix = fit(fixed_mm=fixed_mm, moving_mm=moving_mm)
    return Registration(
        matrix=matrix,
        transform_type=params.landmark_transform,
        report={"landmark_transform": params.landmark_transform, **_fit_report(matrix, fixed_mm, moving_mm)},
    )


def _slice_landmarks(
    landmarks: LandmarkPairs, validation_points: PointPairs | None, *, fixed: sitk.Image, moving: sitk.Image
) -> Registration:
    """The thesis' 6-parameter affine of ``[x, y]`` landmarks on the central axial slices (eqs. 2.1–2.2).

    The report holds the 3×3 in-plane matrix (CT x, y → PET x, y, LPS mm), the slices' z, the
    in-plane fit residuals (mm) and, with ``validation_points``, the thesis' error metrics of
    the lifted 4×4 matrix. Raises ``not-axial`` for an oblique image, ``degenerate-landmarks``
    for points that determine no affine.
    """
    fixed_xy, moving_xy = landmarks.arrays()
    fixed_z, moving_z = central_slice_z_mm(fixed, role="fixed"), central_slice_z_mm(moving, role="moving")
    matrix_2d = fit_affine(fixed_mm=fixed_xy, moving_mm=moving_xy)
    matrix = slice_affine(matrix_2d, fixed_z_mm=fixed_z, moving_z_mm=moving_z)
    report: dict[str, Any] = {
        "landmark_transform": "affine-2d",
        "matrix_2d": matrix_2d.tolist(),
        "matrix": matrix.tolist(),
        "central_slice_z_mm": {"fixed": fixed_z, "moving": moving_z},
        **_fit_report(matrix_2d, fixed_xy, moving_xy),
    }
    if validation_points is not None:
        fixed_mm, moving_mm = validation_points.arrays()
        report["validation"] = point_errors(fixed_mm=fixed_mm, moving_mm=moving_mm, matrix=matrix)
    return Registration(matrix=matrix, transform_type="affine", report=report)


def _fit_report(matrix: np.ndarray, fixed_mm: np.ndarray, moving_mm: np.ndarray) -> dict[str, Any]:
    """Metric (mean FRE), iterations (0), per-point fiducial registration errors (mm) and count of a landmark fit."""
    errors = registration_errors(matrix, fixed_mm, moving_mm)
    return {
        "metric": {"name": "mean_fre_mm", "value": float(errors.mean())},
        "iterations": 0,
        "fre_mm": {"per_point": errors.tolist(), "mean": float(errors.mean()), "max": float(errors.max())},
        "n_points": len(fixed_mm),
    }


def _fuse(
    *, ct: sitk.Image, pet: sitk.Image, alphas: FusionParams, workdir: Path
) -> tuple[list[Artifact], dict[str, Any]]:
    """Fusion, checkerboard and montage PNGs of CT and the resampled PET (same grid); returns artifacts and report.

    The montage shows the axial slices in increasing slice index.
    """
    ct_window = fusion.percentile_window(sitk.GetArrayViewFromImage(ct), percentiles=fusion.CT_PERCENTILES)
    pet_window = fusion.percentile_window(sitk.GetArrayViewFromImage(pet), percentiles=fusion.PET_PERCENTILES)

    def blend(ct_slice: np.ndarray, pet_slice: np.ndarray) -> np.ndarray:
        return fusion.alpha_blend(
            ct=ct_slice,
            pet=pet_slice,
            ct_window=ct_window,
            pet_window=pet_window,
            alpha_ct=alphas.alpha_ct,
            alpha_pet=alphas.alpha_pet,
        )

    centre, foreground = _object_centre(ct)
    ct_slices = fusion.orthogonal_slices(ct, center_index=centre)
    pet_slices = fusion.orthogonal_slices(pet, center_index=centre)
    artifacts = [
        _write_png(blend(ct_slices[plane], pet_slices[plane]), workdir / f"fusion_{plane}.png")
        for plane in fusion.PLANES
    ]
    board = fusion.checkerboard(
        ct=fusion.to_uint8(ct_slices["axial"], window=ct_window),
        pet=fusion.to_uint8(pet_slices["axial"], window=pet_window),
        tiles=CHECKERBOARD_TILES,
    )
    artifacts.append(_write_png(board, workdir / "checkerboard_axial.png"))

    axis = fusion.slice_axis(ct, plane="axial")
    low, high = foreground[axis]
    # Centres of MONTAGE_SLICES equal bins over the foreground's extent along the axial axis.
    bins = (np.arange(MONTAGE_SLICES) + 0.5) / MONTAGE_SLICES
    positions = sorted({int(v) for v in np.floor(low + (high - low + 1) * bins)})
    tiles = []
    for position in positions:
        index = list(centre)
        index[axis] = position
        tiles.append(
            blend(
                fusion.orthogonal_slices(ct, center_index=index, planes=("axial",))["axial"],
                fusion.orthogonal_slices(pet, center_index=index, planes=("axial",))["axial"],
            )
        )
    artifacts.append(_write_png(fusion.montage(tiles, columns=MONTAGE_COLUMNS), workdir / "fusion_montage.png"))
    report = {
        "alpha_ct": alphas.alpha_ct,
        "alpha_pet": alphas.alpha_pet,
        "ct_window": list(ct_window),
        "pet_window": list(pet_window),
        "centre_index": list(centre),
        "centre_mm": list(ct.TransformIndexToPhysicalPoint(centre)),
        "slices": {plane: centre[fusion.slice_axis(ct, plane=plane)] for plane in fusion.PLANES},
        "montage_axial": positions,
    }
    return artifacts, report


def _object_centre(ct: sitk.Image) -> tuple[tuple[int, int, int], list[tuple[int, int]]]:
    """Voxel (ITK index) nearest the centroid of the CT voxels above its Otsu threshold, and their extent per axis.

    The extent along each index axis spans the slices holding the central 99 % of those voxels
    (:data:`_EXTENT_TRIM` cut at each end), so a few stray voxels do not stretch the montage.
    With no foreground (a constant image) the image centre and full extent are used.
    """
    size = ct.GetSize()
    # Otsu on a block-averaged copy of at most ~4 M voxels (3 s -> 0.1 s at the thesis' 600×600×300);
    # the centre and extent are scaled back to full-resolution indices.
    factor = max(1, int(np.ceil((float(np.prod(size)) / _CENTRE_VOXELS) ** (1 / 3))))
    small = sitk.BinShrink(ct, [factor] * 3) if factor > 1 else ct
    mask = sitk.GetArrayViewFromImage(sitk.OtsuThreshold(small, 0, 1))  # [k, j, i], 1 above the threshold
    total = int(mask.sum(dtype=np.int64))
    if total == 0:
        return tuple((n - 1) // 2 for n in size), [(0, n - 1) for n in size]
    centre, extent = [], []
    for axis in range(3):
        others = tuple(a for a in range(3) if a != 2 - axis)
        profile = mask.sum(axis=others, dtype=np.int64)
        mean = profile @ np.arange(len(profile)) / total
        centre.append(min(size[axis] - 1, int(np.rint((mean + 0.5) * factor - 0.5))))
        cumulative = np.cumsum(profile) / total
        low = int(np.searchsorted(cumulative, _EXTENT_TRIM, side="right"))  # first slice past the trimmed share
        high = int(np.searchsorted(cumulative, 1.0 - _EXTENT_TRIM, side="left"))
        extent.append((low * factor, min(size[axis] - 1, high * factor + factor - 1)))
    return tuple(centre), extent


def _volume(inputs: dict[str, PipelineInput], role: str) -> PipelineInput:
    if role not in inputs:
        detail = f"input {role!r} is required, got {sorted(inputs)}"
        raise PipelineError("missing-input", detail, field=f"inputs.{role}")
    image = inputs[role].image
    if image.GetDimension() != 3 or image.GetNumberOfComponentsPerPixel() != 1:
        detail = (
            f"input {role!r} must be a 3D scalar volume, got {image.GetDimension()}D with "
            f"{image.GetNumberOfComponentsPerPixel()} components per pixel"
        )
        raise PipelineError("not-a-volume", detail, field=f"inputs.{role}")
    return inputs[role]


def _write_image(image: sitk.Image, path: Path) -> Artifact:
    """Uncompressed NIfTI: gzip took 9.3 s of a 40 s thesis-size job for a 30 % smaller file (measured)."""
    sitk.WriteImage(image, str(path), useCompression=False)
    return Artifact(path.name, path, "application/octet-stream")


def _write_png(array: np.ndarray, path: Path) -> Artifact:
    return Artifact(path.name, fusion.write_png(path, array), "image/png")


def _write_json(document: dict[str, Any], path: Path) -> Artifact:
    path.write_text(json.dumps(document, indent=2) + "\n")
    return Artifact(path.name, path, "application/json")
