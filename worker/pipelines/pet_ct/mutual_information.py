"""Mutual-information registration of binarised CT/PET (thesis methods 1 and 2: ``mi-slice``, ``mi-3d``).

Steps, each recorded in the report with its parameters and wall time:

1. ``prealign`` — initial fixed → moving translation from ``fov_offset_mm`` or the centres of mass
   of the binarised objects (:mod:`.prealign`);
2. ``scaling`` — PET header spacing × ``scale`` (centre kept), CT block-averaged to the working grid,
   PET resampled onto it with a cubic B-spline through the initial translation (:mod:`.scaling`);
3. ``binarisation`` — min–max rescale to 0–255 and thresholds (:mod:`.binarisation`);
4. ``hole_filling`` — 3D plus slice-wise 2D fill (:mod:`.hole_filling`), when ``fill_holes``;
5. ``registration`` — SimpleElastix on the two objects' masks: the PET object is the PET mask's
   largest component, the CT object the CT mask's component under it (not the scanner table,
   which can be the larger one). ``mi-3d`` finds a 3D transform (its linear passes see only the
   box holding the PET object plus ``crop_margin_mm``), ``mi-slice`` a 2D rigid transform on the
   central axial slice applied to every slice (it cannot correct z). A coarse mask pre-pass over
   the whole box (or slice) first brings the surfaces together; then the mask schedule sampled
   near the CT surface, or ``refine: "intensity"`` (a rigid pass on the working-grid
   intensities, sampled in and near the CT object); optional ``nonrigid`` (a B-spline step; the
   4×4 is then the linear part and the deformation field is an artifact).

The returned ``matrix`` maps fixed (CT) LPS mm to moving (PET) LPS mm in the UPLOADED PET's header
space: ``header_from_true · T(t0) · M_elastix`` — so a ``scale`` other than 1 makes it affine.
The ``TransformParameters.txt`` artifact is that matrix as a self-contained transformix file on
the uploaded CT's grid; the passes' own maps live in the pre-aligned working space (CT working
grid → PET resampled through ``t0``) and are kept in ``elastix.log``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

from worker.imaging.elastix import (
    ElastixRun,
    final_metric_values,
    run_elastix,
    transform_map_to_matrix,
    write_transform_parameter_file,
)
from worker.pipelines.base import Artifact, PipelineInput, Progress
from worker.pipelines.pet_ct.binarisation import binarise
from worker.pipelines.pet_ct.hole_filling import fill_holes
from worker.pipelines.pet_ct.mi_artifacts import deformation_field, metric_plot, save_mask_png
from worker.pipelines.pet_ct.mi_settings import METRICS, MiSettings, parameter_map
from worker.pipelines.pet_ct.params import PetCtParams
from worker.pipelines.pet_ct.prealign import initial_translation
from worker.pipelines.pet_ct.registration import Registration
from worker.pipelines.pet_ct.sampling import (
    band,
    central_slice,
    largest_component,
    object_box,
    overlapping_component,
    region,
    sampler_for,
    surface_distance,
)
from worker.pipelines.pet_ct.scaling import apply_scale, header_from_true, resample_into, working_grid

#: The part of the job's progress this step reports in (pipeline.py owns the rest).
_PROGRESS_SPAN = (0.05, 0.6)


def _slice_to_3d(m2: np.ndarray) -> np.ndarray:
    """Embed a 2D (x, y) homogeneous transform as a 3D one that leaves z unchanged."""
    m = np.eye(4)
    m[:2, :2] = m2[:2, :2]
    m[:2, 3] = m2[:2, 2]
    return m


def _linear_matrix(run: ElastixRun, dimension: int) -> np.ndarray:
    """Compose the linear maps of one run (elastix applies the first map first to a fixed point)."""
    total = np.eye(dimension + 1)
    for tmap in run.transform_maps:
        if tmap["Transform"][0] != "BSplineTransform":
            total = transform_map_to_matrix(tmap) @ total
    return total


def _linear_passes(
    *,
    masks: tuple[sitk.Image, sitk.Image],
    intensities: tuple[sitk.Image, sitk.Image] | None,
    distance: sitk.Image,
    transform: str,
    metric: str,
    settings: MiSettings,
    output_dir: Path,
) -> list[tuple[str, ElastixRun]]:
    """The mask pre-pass, then the banded mask schedule — or, with ``intensities``, the rigid intensity refine.

    ``masks`` and ``intensities`` are (fixed, moving) float images on one grid, 2D or 3D; ``distance``
    the CT object's signed surface distance on it (:func:`surface_distance`). The pre-pass
    (``prepass_*``, sampled over ``prepass_band_mm``) brings the two surfaces together: a pass sampled
    only in the thin band cannot see a PET surface further away than the band. The pass after it
    starts from its transform (elastix ``Compose``). Returns the ``(name, run)`` pairs in order:
    ``prepass`` then ``masks`` or ``refine``.
    """
    dimension = masks[0].GetDimension()

    def mask_pass(name: str, band_mm: float | None, initial: Path | None, **schedule: Any) -> ElastixRun:
        pmap = parameter_map(dimension=dimension, transform=transform, metric=metric, settings=settings, **schedule)
        sampled = band(distance, band_mm)
        pmap["ImageSampler"] = sampler_for(sampled)
        return run_elastix(
            fixed=masks[0],
            moving=masks[1],
            parameter_maps=[pmap],
            output_dir=output_dir / name,
            initial_transform=initial,
            fixed_mask=sampled,
        )

    iterations = settings.prepass_iterations if dimension == 3 else settings.slice_prepass_iterations
    prepass = mask_pass(
        "prepass",
        settings.prepass_band_mm,
        None,
        shrink=settings.prepass_shrink,
        iterations=iterations,
        samples=settings.prepass_samples,
    )
    start = prepass.transform_paths[-1]
    if intensities is None:
        return [("prepass", prepass), ("masks", mask_pass("masks", settings.boundary_band_mm, start))]
    rmap = parameter_map(
        dimension=dimension,
        transform="rigid",
        metric="mi",
        settings=settings,
        shrink=(1,),
        iterations=(settings.refine_iterations,),
        samples=settings.refine_samples,
    )
    sampled = region(distance, settings.refine_margin_mm)
    rmap["ImageSampler"] = sampler_for(sampled)
    refine = run_elastix(
        fixed=intensities[0],
        moving=intensities[1],
        parameter_maps=[rmap],
        output_dir=output_dir / "refine",
        initial_transform=start,
        fixed_mask=sampled,
    )
    return [("prepass", prepass), ("refine", refine)]


def register(
    *,
    fixed: PipelineInput,
    moving: PipelineInput,
    params: PetCtParams,
    progress: Progress | Callable[[str, float], None],
    workdir: Path,
    settings: MiSettings | None = None,
) -> Registration:
    """Register PET (``moving``) to CT (``fixed``) by MI on binarised, hole-filled volumes.

    ``fixed``/``moving`` are the uploaded inputs (their ``image`` is used). ``params`` is a
    ``PetCtParams`` (fields read: ``method``, ``scale``, ``thresholds``, ``fill_holes``,
    ``fov_offset_mm``, ``transform``, ``metric``, ``refine``, ``nonrigid``).
    Files are written only under ``workdir``. Returns the 4×4 fixed → moving matrix (LPS mm),
    its type, the step report and the artifacts.
    """
    settings = settings or MiSettings()
    workdir = Path(workdir)
    fixed_img, moving_img = fixed.image, moving.image
    method = params.method
    transform, metric, nonrigid = params.transform, params.metric, params.nonrigid
    refine = params.refine if method == "mi-3d" else "none"  # mi-slice is one 2D rigid pass
    steps: list[dict[str, Any]] = []
    lo, hi = _PROGRESS_SPAN

    def step(name: str, index: int, start: float, **step_params: Any) -> None:
        steps.append({"step": name, "params": step_params, "seconds": round(time.perf_counter() - start, 4)})
        progress(f"register:{name}", lo + (hi - lo) * index / 5.0)

    thresholds = {k: getattr(params.thresholds, k) for k in ("ct", "pet")}

    # 1. pre-alignment (and the CT working grid it needs for centres of mass)
    t = time.perf_counter()
    moving_true = apply_scale(image=moving_img, scale=params.scale)
    fixed_w = working_grid(image=fixed_img, spacing_mm=settings.working_spacing_mm)
    masks = None
    if params.fov_offset_mm is None:
        masks = (
            binarise(image=fixed_w, threshold=thresholds["ct"], which="ct"),
            binarise(image=moving_true, threshold=thresholds["pet"], which="pet"),
        )
    t0, source = initial_translation(
        fixed=fixed_img,
        moving=moving_true,
        fov_offset_mm=params.fov_offset_mm,
        fixed_mask=masks[0].mask if masks else None,
        moving_mask=masks[1].mask if masks else None,
    )
    step("prealign", 1, t, source=source, translation_mm=[round(float(v), 4) for v in t0])

    # 2. scaling / resampling onto the working grid
    t = time.perf_counter()
    moving_w = resample_into(moving=moving_true, reference=fixed_w, translation_mm=t0)
    step(
        "scaling",
        2,
        t,
        scale=list(params.scale) if params.scale else None,
        pet_spacing_mm=[round(v, 5) for v in moving_true.GetSpacing()],
        working_spacing_mm=[round(v, 5) for v in fixed_w.GetSpacing()],
        working_size=list(fixed_w.GetSize()),
        interpolation="bspline3",
    )

    # 3. binarisation
    t = time.perf_counter()
    ct_bin = binarise(image=fixed_w, threshold=thresholds["ct"], which="ct")
    pet_bin = binarise(image=moving_w, threshold=thresholds["pet"], which="pet")
    step(
        "binarisation",
        3,
        t,
        range="min-max to 0-255",
        thresholds={"ct": round(ct_bin.threshold, 3), "pet": round(pet_bin.threshold, 3)},
        requested=dict(thresholds),
        foreground_fraction={"ct": round(ct_bin.foreground_fraction, 5), "pet": round(pet_bin.foreground_fraction, 5)},
    )

    # 4. hole filling
    t = time.perf_counter()
    ct_mask, pet_mask = ct_bin.mask, pet_bin.mask
    if params.fill_holes:
        ct_mask, pet_mask = fill_holes(mask=ct_mask), fill_holes(mask=pet_mask)
    step("hole_filling", 4, t, enabled=bool(params.fill_holes), mode="3d+axial-2d")

    # 5. registration: the PET object, and the CT component under it (not the table)
    t = time.perf_counter()
    pet_object = largest_component(pet_mask)
    if method == "mi-slice":
        k = fixed_w.GetSize()[2] // 2
        ct_object = overlapping_component(central_slice(ct_mask, k), central_slice(pet_object, k))
        masks = (sitk.Cast(ct_object, sitk.sitkFloat32), sitk.Cast(central_slice(pet_object, k), sitk.sitkFloat32))
        distance = surface_distance(ct_object)
        intensities = None
        method_info: dict[str, Any] = {
            "central_slice_index": k,
            "central_slice_z_mm": round(fixed_w.TransformIndexToPhysicalPoint((0, 0, k))[2], 4),
        }
    else:
        # the box is the PET object's plus the margin: the CT around it (the table) holds nothing to match
        index, size = object_box(pet_object, margin_mm=settings.crop_margin_mm)
        crop = lambda image: sitk.RegionOfInterest(image, size, index)  # noqa: E731  (same LPS mm positions)
        ct_object = overlapping_component(crop(ct_mask), crop(pet_object))
        masks = (sitk.Cast(ct_object, sitk.sitkFloat32), sitk.Cast(crop(pet_object), sitk.sitkFloat32))
        distance = surface_distance(ct_object)
        intensities = (crop(fixed_w), crop(moving_w)) if refine == "intensity" else None
        method_info = {"box_voxels": {"index": index, "size": size}}  # working-grid (x, y, z) voxels
    runs = _linear_passes(
        masks=masks,
        intensities=intensities,
        distance=distance,
        transform=transform if method == "mi-3d" else "rigid",
        metric=metric,
        settings=settings,
        output_dir=workdir / "elastix",
    )
    dimension = masks[0].GetDimension()
    linear = np.eye(dimension + 1)
    for _, run in runs:
        linear = _linear_matrix(run, dimension) @ linear
    inner = _slice_to_3d(linear) if dimension == 2 else linear
    if nonrigid:  # mi-3d only (params refuse it with mi-slice)
        # on the images of the last linear pass, with a bending-energy penalty: binary masks say
        # nothing about the interior, and an unpenalised B-spline drifts there
        images = (
            (fixed_w, moving_w)
            if refine == "intensity"
            else (sitk.Cast(ct_mask, sitk.sitkFloat32), sitk.Cast(pet_mask, sitk.sitkFloat32))
        )
        bmap = parameter_map(
            dimension=3,
            transform="rigid",
            metric="mi" if refine == "intensity" else metric,
            settings=settings,
            shrink=(2, 1),
            iterations=(settings.nonrigid_iterations,) * 2,
        )
        bmap.update(
            {
                "Registration": "MultiMetricMultiResolutionRegistration",
                "Metric": [bmap["Metric"], "TransformBendingEnergyPenalty"],
                "Metric0Weight": 1.0,
                "Metric1Weight": settings.nonrigid_bending_weight,
                "ASGDParameterEstimationMethod": "DisplacementDistribution",  # fast with many parameters
                "NoiseCompensation": False,
                "Transform": "BSplineTransform",
                "FinalGridSpacingInPhysicalUnits": settings.nonrigid_grid_spacing_mm,
            }
        )
        run = run_elastix(
            fixed=images[0],
            moving=images[1],
            parameter_maps=[bmap],
            output_dir=workdir / "elastix" / "nonrigid",
            initial_transform=runs[-1][1].transform_paths[-1],
        )
        runs.append(("nonrigid", run))
    outer = header_from_true(image=moving_img, scale=params.scale)
    pre = np.eye(4)
    pre[:3, 3] = t0
    matrix = outer @ pre @ inner
    iterations = {name: [len(v) for levels in r.metric_values for v in levels] for name, r in runs}
    finals = {name: [round(v, 6) for v in final_metric_values(r)] for name, r in runs}
    step(
        "registration",
        5,
        t,
        method=method,
        transform=transform if method == "mi-3d" else "rigid-2d",
        metric=metric,
        refine=refine,
        nonrigid=nonrigid,
        settings=asdict(settings),
        **method_info,
    )

    # outputs
    artifacts = []
    last = runs[-1][1]
    path = write_transform_parameter_file(matrix4=matrix, reference=fixed_img, path=workdir / "TransformParameters.txt")
    artifacts.append(Artifact("TransformParameters.txt", path, "text/plain"))
    (workdir / "elastix.log").write_text("".join(f"===== {name} =====\n{r.log}\n" for name, r in runs))
    artifacts.append(Artifact("elastix.log", workdir / "elastix.log", "text/plain"))
    artifacts.append(Artifact("mask_ct.png", save_mask_png(ct_mask, workdir / "mask_ct.png"), "image/png"))
    artifacts.append(Artifact("mask_pet.png", save_mask_png(pet_mask, workdir / "mask_pet.png"), "image/png"))
    artifacts.append(Artifact("metric_plot.png", metric_plot(runs, workdir / "metric_plot.png"), "image/png"))
    if nonrigid:
        path = deformation_field(
            run=last, reference=fixed_w, outer=outer, t0=t0, path=workdir / "deformation_field.nii.gz"
        )
        artifacts.append(Artifact("deformation_field.nii.gz", path, "application/gzip"))

    linear_type = "rigid" if method == "mi-slice" else transform
    transform_type = linear_type if params.scale is None or np.allclose(params.scale, 1.0) else "affine"
    report = {
        "method": method,
        "steps": steps,
        "metric": {
            "name": METRICS[metric],
            "value": finals[runs[-1][0]][-1] if finals[runs[-1][0]] else None,
            "final_value_per_pass": finals,
        },
        "iterations": iterations,
        "registration_seconds": round(sum(r.seconds for _, r in runs), 4),
        "pass_seconds": {name: round(r.seconds, 4) for name, r in runs},
        "transform_parameter_file": "TransformParameters.txt is result.matrix (the linear part with nonrigid) "
        "for transformix, on the uploaded CT's grid with a cubic B-spline: "
        "transformix -in <uploaded PET> -tp TransformParameters.txt resamples the "
        "PET onto the CT; the passes' own elastix maps (CT working grid → PET "
        "resampled through the pre-alignment) are in elastix.log",
    }
    if nonrigid:
        report["nonrigid"] = (
            "matrix is the LINEAR part only; deformation_field.nii.gz holds the full "
            "displacement u (mm, LPS) on the CT working grid: p + u(p) is the PET point"
        )
    if method == "mi-slice":
        report["limitation"] = "mi-slice finds a 2D rigid transform on the central axial slice; z is not corrected"
    return Registration(matrix=matrix, transform_type=transform_type, report=report, artifacts=artifacts)
