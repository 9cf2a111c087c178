"""Mutual-information registration of binarised CT/PET (thesis methods 1 and 2: ``mi-slice``, ``mi-3d``).

Steps, each recorded in the report with its parameters and wall time:

1. ``prealign`` — initial fixed → moving translation from ``fov_offset_mm`` or the centres of mass
   of the binarised objects (:mod:`.prealign`);
2. ``scaling`` — PET header spacing × ``scale`` (centre kept), CT block-averaged to the working grid,
   PET resampled onto it with a cubic B-spline through the initial translation (:mod:`.scaling`);
3. ``binarisation`` — min–max rescale to 0–255 and thresholds (:mod:`.binarisation`);
4. ``hole_filling`` — 3D plus slice-wise 2D fill (:mod:`.hole_filling`), when ``fill_holes``;
5. ``registration`` — SimpleElastix on the two masks: ``mi-3d`` a 3D transform (its linear passes
   see only the box holding both objects plus ``crop_margin_mm``), ``mi-slice`` a 2D rigid
   transform on the central axial slice applied to every slice (it cannot correct z). A coarse
   mask pre-pass over the whole box (or slice) first brings the surfaces together; then the mask
   schedule sampled near the CT surface, or ``refine: "intensity"`` (a rigid pass on the
   working-grid intensities); optional ``nonrigid`` (a B-spline step; the 4×4 is then the linear
   part and the deformation field is an artifact).

The returned ``matrix`` maps fixed (CT) LPS mm to moving (PET) LPS mm in the UPLOADED PET's header
space: ``header_from_true · T(t0) · M_elastix`` — so a ``scale`` other than 1 makes it affine.
The ``TransformParameters.txt`` artifact is that matrix as a self-contained transformix file on
the uploaded CT's grid; the passes' own maps live in the pre-aligned working space (CT working
grid → PET resampled through ``t0``) and are kept in ``elastix.log``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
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
from worker.pipelines.pet_ct.params import PetCtParams
from worker.pipelines.pet_ct.pipeline import Registration
from worker.pipelines.pet_ct.prealign import initial_translation
from worker.pipelines.pet_ct.scaling import apply_scale, header_from_true, resample_into, working_grid

_TRANSFORMS = {"rigid": "EulerTransform", "similarity": "SimilarityTransform", "affine": "AffineTransform"}
_METRICS = {
    "mi": "AdvancedMattesMutualInformation",
    "ncc": "AdvancedNormalizedCorrelation",
    "msd": "AdvancedMeanSquares",
}
#: The part of the job's progress this step reports in (pipeline.py owns the rest).
_PROGRESS_SPAN = (0.05, 0.6)


@dataclass(frozen=True)
class MiSettings:
    """Tuning of the elastix runs (chosen by measurement with benchmarks/pet_ct.py; see its docstring).

    Measured on phantom 2 (masks only, mean TRE / elastix seconds): a 0.25 mm working grid with
    three resolutions (4, 2, 1) × 200 iterations and 2000 samples gave 0.215 mm on 6 half-size
    cases; 5000 samples 0.095 mm (full size: 0.107 mm, 10 s per register() call); a 0.5 mm grid
    with (2, 1) × 150 iterations and 5000 samples about the same accuracy with the sampling band
    below, in 2–4 s at full size. ``refine: "intensity"`` on the 0.5 mm grid brought the mean
    TRE to ≈ 0.04 mm for ≈ 1 s more.

    The intensity pass sets the accuracy, so before it the mask pass only has to bring it within
    reach (``prepass_*``; the full mask schedule follows the pre-pass for ``refine: "none"``, the
    thesis method, and for ``mi-slice``). ``register()`` at half size (seeds 1000–1002, load
    average ≈ 2 from another job) took 3.1 s with the full mask schedule before a 150-iteration × 5000-sample
    whole-grid refine; elastix's automatic step-size estimation alone took 0.85 s of it, mostly
    its 100 000-sample exact gradient — 10 000 (``exact_gradient_samples``) cut that to 0.05 s,
    same TRE. A coarser working grid (0.67 or 1 mm) halved the time but lost accuracy (worst case
    mean 0.08 mm against 0.03 mm). Sampling the refine only in the object and
    ``refine_margin_mm`` around it (~90 % of the working grid is air, with no information) kept
    the TRE at 2000 samples; then a mask pre-pass of one coarse level (shrink 2) × 100 iterations
    × 2000 samples and a 100 × 2000 refine gave, on 20 half-size cases, mean TRE 0.037 mm (worst
    case mean 0.076, worst point 0.096) in 0.96 s (load ≈ 3); without the coarse level's
    smoothing (shrink 1, or elastix's shrinking pyramid) 0.043 mm for 0.05–0.1 s less. That
    pre-pass alone is no thesis method: 0.89 mm mean, one case 2.96 mm off, on 4 cases. Refine
    iterations on those 20 cases (quiet machine, same run): 100 → mean 0.037 mm, worst case mean
    0.076, worst point 0.096 mm; 60 → 0.037, 0.064, 0.082 mm, 0.15 s less; 40 → 0.044, 0.128,
    0.136 mm; 60 with 1500 samples → 0.047, 0.085, 0.109 mm. But 60 was tuned on those seeds: on
    20 fresh ones (2000–2019, with the box below) 60 gave 0.058 mm mean, 80 0.047, 100 0.039, and
    300 × 5000 samples 0.040 — 100 is where the intensity optimum is reached, so 100 it is.

    The linear ``mi-3d`` passes run on the box holding both objects' largest components plus
    ``crop_margin_mm`` (at half size 69×78×129 of the 100×100×150 working grid, 46 % fewer voxels):
    the air around the box only costs pyramid, interpolator and metric set-up. On 5 half-size cases
    (seeds 1000–1004, quiet machine) it took the elastix time of a ``register()`` call from 0.47 to
    0.27 s at 60 refine iterations; on 20 (1000–1019) the mean TRE went 0.037 → 0.039 mm. 5 mm
    exceeds the residual misalignment after pre-alignment on the phantoms (≤ 4 mm and 5° per
    axis); the masks-only method's worst
    case moves with the box as it does with any change of the random samples (seed 2000: 0.205 mm
    on the whole grid, 0.377 mm with a 5 mm box, 0.205 mm from a 20 mm box on).

    The band also limits the capture range to about its width: a mask pass sampled only within
    1.5 mm of the CT surface sees a constant PET mask once the two surfaces are further apart. On
    10 half-size cases misaligned by up to 10° and 8 mm per axis (seeds 3000–3009, beyond the
    benchmark's 5° and 4 mm) the masks-only method ended 4.7 mm off on average (4/10 within
    0.25 mm), and the default 8/10 within 0.25 mm; with the pre-pass sampling the whole box
    (``prepass_band_mm`` None) the default got 10/10 (mean 0.037 mm, worst 0.064 / 0.068 mm), and
    8/10 at 15° and 12 mm (against 3/10 banded). On the benchmark's 20 + 20 cases (seeds 1000– and
    2000–) it kept the accuracy: mean 0.0365 / 0.0387 mm, worst case 0.080 / 0.084 mm, same time.
    The same pre-pass before the banded schedule of the masks-only method: 10/10 at 10° and 8 mm
    (mean 0.095 mm, worst 0.169 / 0.196 mm); on seeds 1000– mean 0.120 mm, worst case 0.198 /
    0.312 mm (was 0.122, 0.205 / 0.329), for 0.2 s more (1.2 → 1.4 s). ``mi-slice`` at 10° and
    8 mm in plane had not moved (6 half-size cases, 10.9–12.0 mm off); its 2D pre-pass needs more
    iterations than the 3D one (``slice_prepass_iterations``): with 100, 4 of those 6 ended within
    0.3 mm; with 300, 8 of 8 within 0.33 mm, and at 5° and 4 mm 8 of 8 within 0.15 mm.

    ``working_spacing_mm``: target voxel size of the working grid (mm); ``shrink`` the pyramid
    shrink factor per resolution (coarse first, per axis the same); ``iterations`` per resolution;
    ``samples`` random coordinates per iteration; ``prepass_*`` the same for the mask pre-pass that
    starts every ``mi-3d`` and ``mi-slice`` registration; ``bins`` Mattes histogram bins;
    ``interpolation_order`` of the B-spline interpolator used during optimisation;
    ``boundary_band_mm``: the full mask schedule (``refine: "none"``, ``mi-slice``) samples the
    metric only within this distance of the CT mask's surface (a binary image has no gradient
    elsewhere; measured on 6 half-size cases it halved the TRE: mean 0.197 → 0.111 mm, worst point
    0.383 → 0.177 mm); ``None`` samples everywhere (in the box); ``prepass_band_mm`` the same for
    the pre-pass, ``slice_prepass_iterations`` its iterations on the central slice (``mi-slice``);
    ``exact_gradient_samples``: samples of the exact gradient in the optimizer's automatic
    parameter estimation (every pass); ``refine_*`` the intensity pass (one
    resolution; ``refine_margin_mm`` None samples the whole working grid); ``nonrigid_*`` the
    B-spline step: control-point spacing (mm), iterations per resolution (two) and the weight of
    the bending-energy penalty against the metric; ``crop_margin_mm``: margin of the linear passes'
    box around the objects (mm).
    """

    working_spacing_mm: float = 0.5
    shrink: tuple[int, ...] = (2, 1)
    iterations: tuple[int, ...] = (150, 150)
    samples: int = 5000
    prepass_shrink: tuple[int, ...] = (2,)
    prepass_iterations: tuple[int, ...] = (100,)
    prepass_samples: int = 2000
    prepass_band_mm: float | None = None
    slice_prepass_iterations: tuple[int, ...] = (300,)
    bins: int = 32
    interpolation_order: int = 1
    boundary_band_mm: float | None = 1.5
    exact_gradient_samples: int = 10000
    refine_iterations: int = 100
    refine_samples: int = 2000
    refine_margin_mm: float | None = 1.5
    crop_margin_mm: float = 5.0
    nonrigid_grid_spacing_mm: float = 8.0
    nonrigid_iterations: int = 200
    nonrigid_bending_weight: float = 50.0


def parameter_map(
    *,
    dimension: int,
    transform: str,
    metric: str,
    settings: MiSettings,
    shrink: Sequence[int] | None = None,
    iterations: Sequence[int] | None = None,
    samples: int | None = None,
) -> dict[str, Any]:
    """An elastix parameter map (plain dict) for one linear registration pass.

    Euler/Similarity/Affine transform, AdaptiveStochasticGradientDescent, RandomCoordinate
    sampling, B-spline interpolation, multi-resolution smoothing pyramids with the given shrink
    factors (per resolution, coarse first). ``shrink``, ``iterations`` and ``samples`` default to
    the settings' (full) mask-pass values.
    """
    if transform not in _TRANSFORMS:
        msg = f"transform must be one of {sorted(_TRANSFORMS)}, got {transform!r}"
        raise ValueError(msg)
    if metric not in _METRICS:
        msg = f"metric must be one of {sorted(_METRICS)}, got {metric!r}"
        raise ValueError(msg)
    shrink = tuple(shrink or settings.shrink)
    iterations = tuple(iterations or settings.iterations)
    if len(iterations) != len(shrink):
        msg = f"one iteration count per resolution is needed, got {len(iterations)} for {len(shrink)}"
        raise ValueError(msg)
    return {
        "Registration": "MultiResolutionRegistration",
        "FixedImagePyramid": "FixedRecursiveImagePyramid",
        "MovingImagePyramid": "MovingRecursiveImagePyramid",
        "NumberOfResolutions": len(shrink),
        "ImagePyramidSchedule": [s for s in shrink for _ in range(dimension)],
        "Transform": _TRANSFORMS[transform],
        "AutomaticScalesEstimation": True,
        "AutomaticTransformInitialization": False,
        "HowToCombineTransforms": "Compose",
        "Metric": _METRICS[metric],
        "NumberOfHistogramBins": settings.bins,
        "Optimizer": "AdaptiveStochasticGradientDescent",
        "AutomaticParameterEstimation": True,
        "MaximumNumberOfIterations": list(iterations),
        "ImageSampler": "RandomCoordinate",
        "NumberOfSpatialSamples": samples or settings.samples,
        "NumberOfSamplesForExactGradient": settings.exact_gradient_samples,
        "NewSamplesEveryIteration": True,
        "CheckNumberOfSamples": True,
        "ErodeMask": False,  # a sampling band is thin: do not erode it at coarse levels
        "MaximumNumberOfSamplingAttempts": 8,
        "Interpolator": "BSplineInterpolator",
        "BSplineInterpolationOrder": settings.interpolation_order,
        # elastix always resamples a result image, which we discard: nearest neighbour is cheapest
        "ResampleInterpolator": "FinalNearestNeighborInterpolator",
        "Resampler": "DefaultResampler",
        "DefaultPixelValue": 0,
        "FixedInternalImagePixelType": "float",
        "MovingInternalImagePixelType": "float",
        "ResultImageFormat": "nii",
    }


def _largest_component(mask: sitk.Image) -> sitk.Image:
    """The mask's largest connected component (0/1 uint8): the object without isolated noise voxels."""
    return sitk.RelabelComponent(sitk.ConnectedComponent(mask), sortByObjectSize=True) == 1


def _object_box(*objects: sitk.Image, margin_mm: float) -> tuple[list[int], list[int]]:
    """(index, size) of the voxel box holding every ``objects`` mask plus ``margin_mm`` on each side.

    All masks share one grid; the box is clipped to it. An empty union gives the whole grid.
    """
    union = np.zeros(sitk.GetArrayViewFromImage(objects[0]).shape, dtype=bool)
    for mask in objects:
        union |= sitk.GetArrayViewFromImage(mask) > 0
    grid = objects[0].GetSize()
    index, size = [], []
    for axis, (n, spacing) in enumerate(zip(grid, objects[0].GetSpacing(), strict=True)):  # x, y, z
        occupied = np.flatnonzero(union.any(axis=tuple(a for a in range(3) if a != 2 - axis)))
        if occupied.size == 0:
            return [0, 0, 0], list(grid)
        pad = int(np.ceil(margin_mm / spacing))
        first, last = max(0, int(occupied[0]) - pad), min(n - 1, int(occupied[-1]) + pad)
        index.append(first)
        size.append(last - first + 1)
    return index, size


def _surface_distance(largest: sitk.Image) -> sitk.Image:
    """Signed distance (mm, negative inside) to the surface of ``largest`` (:func:`_largest_component`).

    Without isolated noise voxels the band and region stay compact (elastix samples inside a mask's
    bounding box). One Maurer distance map gives both; it replaced a dilation and an erosion
    (measured 165 → 58 ms on a 100×100×150 mask, the half-size working grid).
    """
    return sitk.SignedMaurerDistanceMap(largest, insideIsPositive=False, squaredDistance=False, useImageSpacing=True)


def _band(distance: sitk.Image, width_mm: float | None) -> sitk.Image | None:
    """Voxels within ``width_mm`` of the surface (``distance`` from :func:`_surface_distance`), or None (everywhere).

    That is where a binary image has gradient.
    """
    if width_mm is None:
        return None
    return sitk.Abs(distance) <= width_mm


def _region(distance: sitk.Image, settings: MiSettings) -> sitk.Image | None:
    """The object and its surroundings up to ``refine_margin_mm`` outside its surface, or None (everywhere)."""
    if settings.refine_margin_mm is None:
        return None
    return distance <= settings.refine_margin_mm


def _central_slice(image: sitk.Image, k: int) -> sitk.Image:
    """Axial slice ``k`` (z index) as a 2D image keeping x/y spacing and origin (LPS mm)."""
    size = list(image.GetSize())
    return sitk.Extract(image, [size[0], size[1], 0], [0, 0, k])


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
    the CT object's signed surface distance on it (:func:`_surface_distance`). The pre-pass
    (``prepass_*``, sampled over ``prepass_band_mm``) brings the two surfaces together: a pass sampled
    only in the thin band cannot see a PET surface further away than the band. The pass after it
    starts from its transform (elastix ``Compose``). Returns the ``(name, run)`` pairs in order:
    ``prepass`` then ``masks`` or ``refine``.
    """
    dimension = masks[0].GetDimension()

    def mask_pass(name: str, band_mm: float | None, initial: Path | None, **schedule: Any) -> ElastixRun:
        pmap = parameter_map(dimension=dimension, transform=transform, metric=metric, settings=settings,
                             **schedule)
        return run_elastix(fixed=masks[0], moving=masks[1], parameter_maps=[pmap], output_dir=output_dir / name,
                           initial_transform=initial, fixed_mask=_band(distance, band_mm))

    iterations = settings.prepass_iterations if dimension == 3 else settings.slice_prepass_iterations
    prepass = mask_pass("prepass", settings.prepass_band_mm, None, shrink=settings.prepass_shrink,
                        iterations=iterations, samples=settings.prepass_samples)
    start = prepass.transform_paths[-1]
    if intensities is None:
        return [("prepass", prepass), ("masks", mask_pass("masks", settings.boundary_band_mm, start))]
    rmap = parameter_map(dimension=dimension, transform="rigid", metric="mi", settings=settings, shrink=(1,),
                         iterations=(settings.refine_iterations,), samples=settings.refine_samples)
    refine = run_elastix(fixed=intensities[0], moving=intensities[1], parameter_maps=[rmap],
                         output_dir=output_dir / "refine", initial_transform=start,
                         fixed_mask=_region(distance, settings))
    return [("prepass", prepass), ("refine", refine)]


def _save_mask_png(mask: sitk.Image, path: Path) -> Path:
    from PIL import Image

    arr = sitk.GetArrayViewFromImage(mask)
    Image.fromarray((arr[arr.shape[0] // 2] > 0).astype(np.uint8) * 255).save(path)
    return path


def _metric_plot(runs: Sequence[tuple[str, ElastixRun]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    start = 0
    for name, run in runs:
        for k, levels in enumerate(run.metric_values):
            for r, values in enumerate(levels):
                xs = np.arange(start, start + len(values))
                ax.plot(xs, values, label=f"{name} map {k} R{r}")
                start += len(values)
    ax.set_xlabel("iteration (all resolutions in sequence)")
    ax.set_ylabel("metric value (elastix minimises)")
    ax.legend(fontsize=7)
    # fixed margins rather than tight_layout (~0.05 s of a ~1 s registration at half size); fast zlib
    fig.subplots_adjust(left=0.12, right=0.98, bottom=0.12, top=0.97)
    fig.savefig(path, pil_kwargs={"compress_level": 1})
    plt.close(fig)
    return path


def _deformation_field(
    *, run: ElastixRun, reference: sitk.Image, outer: np.ndarray, t0: np.ndarray, path: Path
) -> Path:
    """Write the displacement field u (mm, LPS) on the CT working grid: p + u(p) is the PET header point."""
    tfx = sitk.TransformixImageFilter()
    vec = sitk.VectorOfParameterMap()
    for tmap in run.transform_maps:
        m = sitk.ParameterMap()
        for key, value in tmap.items():
            m[key] = value
        vec.append(m)
    tfx.SetTransformParameterMap(vec)
    tfx.SetMovingImage(reference)
    tfx.ComputeDeformationFieldOn()
    out_dir = path.parent / "elastix" / "transformix"  # its own files (deformationField, result) stay here
    out_dir.mkdir(parents=True, exist_ok=True)
    tfx.SetOutputDirectory(str(out_dir))
    tfx.LogToConsoleOff()
    tfx.LogToFileOn()
    tfx.Execute()
    disp = sitk.GetArrayFromImage(tfx.GetDeformationField()).astype(np.float64)  # (z, y, x, 3)
    size = reference.GetSize()
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in size[::-1]], indexing="ij")[::-1], axis=-1).astype(float)
    d = np.asarray(reference.GetDirection()).reshape(3, 3) * np.asarray(reference.GetSpacing())
    p = idx @ d.T + np.asarray(reference.GetOrigin())
    q = (p + disp + t0) @ outer[:3, :3].T + outer[:3, 3]
    field_img = sitk.GetImageFromArray((q - p).astype(np.float32), isVector=True)
    field_img.CopyInformation(reference)
    sitk.WriteImage(field_img, str(path))
    for leftover in out_dir.glob("*.nii*"):
        leftover.unlink()
    return path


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
        masks = (binarise(image=fixed_w, threshold=thresholds["ct"], which="ct"),
                 binarise(image=moving_true, threshold=thresholds["pet"], which="pet"))
    t0, source = initial_translation(
        fixed=fixed_img, moving=moving_true, fov_offset_mm=params.fov_offset_mm,
        fixed_mask=masks[0].mask if masks else None, moving_mask=masks[1].mask if masks else None,
    )
    step("prealign", 1, t, source=source, translation_mm=[round(float(v), 4) for v in t0])

    # 2. scaling / resampling onto the working grid
    t = time.perf_counter()
    moving_w = resample_into(moving=moving_true, reference=fixed_w, translation_mm=t0)
    step("scaling", 2, t, scale=list(params.scale) if params.scale else None,
         pet_spacing_mm=[round(v, 5) for v in moving_true.GetSpacing()],
         working_spacing_mm=[round(v, 5) for v in fixed_w.GetSpacing()],
         working_size=list(fixed_w.GetSize()), interpolation="bspline3")

    # 3. binarisation
    t = time.perf_counter()
    ct_bin = binarise(image=fixed_w, threshold=thresholds["ct"], which="ct")
    pet_bin = binarise(image=moving_w, threshold=thresholds["pet"], which="pet")
    step("binarisation", 3, t, range="min-max to 0-255",
         thresholds={"ct": round(ct_bin.threshold, 3), "pet": round(pet_bin.threshold, 3)},
         requested=dict(thresholds),
         foreground_fraction={"ct": round(ct_bin.foreground_fraction, 5), "pet": round(pet_bin.foreground_fraction, 5)})

    # 4. hole filling
    t = time.perf_counter()
    ct_mask, pet_mask = ct_bin.mask, pet_bin.mask
    if params.fill_holes:
        ct_mask, pet_mask = fill_holes(mask=ct_mask), fill_holes(mask=pet_mask)
    step("hole_filling", 4, t, enabled=bool(params.fill_holes), mode="3d+axial-2d")

    # 5. registration
    t = time.perf_counter()
    fixed_reg = sitk.Cast(ct_mask, sitk.sitkFloat32)
    moving_reg = sitk.Cast(pet_mask, sitk.sitkFloat32)
    if method == "mi-slice":
        k = fixed_w.GetSize()[2] // 2
        masks = (_central_slice(fixed_reg, k), _central_slice(moving_reg, k))
        distance = _surface_distance(_largest_component(_central_slice(ct_mask, k)))
        intensities = None
        method_info: dict[str, Any] = {"central_slice_index": k,
                                      "central_slice_z_mm": round(fixed_w.TransformIndexToPhysicalPoint((0, 0, k))[2], 4)}
    else:
        ct_object = _largest_component(ct_mask)
        index, size = _object_box(ct_object, _largest_component(pet_mask), margin_mm=settings.crop_margin_mm)
        crop = lambda image: sitk.RegionOfInterest(image, size, index)  # noqa: E731  (same LPS mm positions)
        masks = (crop(fixed_reg), crop(moving_reg))
        distance = _surface_distance(crop(ct_object))
        intensities = (crop(fixed_w), crop(moving_w)) if refine == "intensity" else None
        method_info = {"box_voxels": {"index": index, "size": size}}  # working-grid (x, y, z) voxels
    runs = _linear_passes(masks=masks, intensities=intensities, distance=distance,
                          transform=transform if method == "mi-3d" else "rigid", metric=metric,
                          settings=settings, output_dir=workdir / "elastix")
    dimension = masks[0].GetDimension()
    linear = np.eye(dimension + 1)
    for _, run in runs:
        linear = _linear_matrix(run, dimension) @ linear
    inner = _slice_to_3d(linear) if dimension == 2 else linear
    if nonrigid:  # mi-3d only (params refuse it with mi-slice)
        # on the images of the last linear pass, with a bending-energy penalty: binary masks say
        # nothing about the interior, and an unpenalised B-spline drifts there
        images = (fixed_w, moving_w) if refine == "intensity" else (fixed_reg, moving_reg)
        bmap = parameter_map(dimension=3, transform="rigid", metric="mi" if refine == "intensity" else metric,
                             settings=settings, shrink=(2, 1), iterations=(settings.nonrigid_iterations,) * 2)
        bmap.update({"Registration": "MultiMetricMultiResolutionRegistration",
                     "Metric": [bmap["Metric"], "TransformBendingEnergyPenalty"],
                     "Metric0Weight": 1.0, "Metric1Weight": settings.nonrigid_bending_weight,
                     "ASGDParameterEstimationMethod": "DisplacementDistribution",  # fast with many parameters
                     "NoiseCompensation": False,
                     "Transform": "BSplineTransform",
                     "FinalGridSpacingInPhysicalUnits": settings.nonrigid_grid_spacing_mm})
        run = run_elastix(fixed=images[0], moving=images[1], parameter_maps=[bmap],
                          output_dir=workdir / "elastix" / "nonrigid",
                          initial_transform=runs[-1][1].transform_paths[-1])
        runs.append(("nonrigid", run))
    outer = header_from_true(image=moving_img, scale=params.scale)
    pre = np.eye(4)
    pre[:3, 3] = t0
    matrix = outer @ pre @ inner
    iterations = {name: [len(v) for levels in r.metric_values for v in levels] for name, r in runs}
    finals = {name: [round(v, 6) for v in final_metric_values(r)] for name, r in runs}
    step("registration", 5, t, method=method, transform=transform if method == "mi-3d" else "rigid-2d",
         metric=metric, refine=refine, nonrigid=nonrigid, settings=asdict(settings), **method_info)

    # outputs
    artifacts = []
    last = runs[-1][1]
    path = write_transform_parameter_file(matrix4=matrix, reference=fixed_img, path=workdir / "TransformParameters.txt")
    artifacts.append(Artifact("TransformParameters.txt", path, "text/plain"))
    (workdir / "elastix.log").write_text("".join(f"===== {name} =====\n{r.log}\n" for name, r in runs))
    artifacts.append(Artifact("elastix.log", workdir / "elastix.log", "text/plain"))
    artifacts.append(Artifact("mask_ct.png", _save_mask_png(ct_mask, workdir / "mask_ct.png"), "image/png"))
    artifacts.append(Artifact("mask_pet.png", _save_mask_png(pet_mask, workdir / "mask_pet.png"), "image/png"))
    artifacts.append(Artifact("metric_plot.png", _metric_plot(runs, workdir / "metric_plot.png"), "image/png"))
    if nonrigid:
        path = _deformation_field(run=last, reference=fixed_w, outer=outer, t0=t0,
                                  path=workdir / "deformation_field.nii.gz")
        artifacts.append(Artifact("deformation_field.nii.gz", path, "application/gzip"))

    linear_type = "rigid" if method == "mi-slice" else transform
    transform_type = linear_type if params.scale is None or np.allclose(params.scale, 1.0) else "affine"
    report = {
        "method": method,
        "steps": steps,
        "metric": {"name": _METRICS[metric], "value": finals[runs[-1][0]][-1] if finals[runs[-1][0]] else None,
                   "final_value_per_pass": finals},
        "iterations": iterations,
        "registration_seconds": round(sum(r.seconds for _, r in runs), 4),
        "transform_parameter_file": "TransformParameters.txt is result.matrix (the linear part with nonrigid) "
                                    "for transformix, on the uploaded CT's grid with a cubic B-spline: "
                                    "transformix -in <uploaded PET> -tp TransformParameters.txt resamples the "
                                    "PET onto the CT; the passes' own elastix maps (CT working grid → PET "
                                    "resampled through the pre-alignment) are in elastix.log",
    }
    if nonrigid:
        report["nonrigid"] = ("matrix is the LINEAR part only; deformation_field.nii.gz holds the full "
                              "displacement u (mm, LPS) on the CT working grid: p + u(p) is the PET point")
    if method == "mi-slice":
        report["limitation"] = "mi-slice finds a 2D rigid transform on the central axial slice; z is not corrected"
    return Registration(matrix=matrix, transform_type=transform_type, report=report, artifacts=artifacts)
