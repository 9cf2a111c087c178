"""Settings of the MI methods' elastix passes and the parameter map of one linear pass.

The maps are plain dicts (see :func:`worker.imaging.elastix.run_elastix`); images are on the
working grid (LPS mm), the transforms fixed (CT) → moving (PET).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

_TRANSFORMS = {"rigid": "EulerTransform", "similarity": "SimilarityTransform", "affine": "AffineTransform"}
METRICS = {
    "mi": "AdvancedMattesMutualInformation",
    "ncc": "AdvancedNormalizedCorrelation",
    "msd": "AdvancedMeanSquares",
}


@dataclass(frozen=True)
class MiSettings:
    """Tuning of the MI methods' elastix passes; defaults chosen by measurement (benchmarks/README.md).

    Working grid: ``working_spacing_mm`` is the target voxel size (mm) the CT is block-averaged to
    and the PET resampled onto. Every pass uses Mattes MI with ``bins`` histogram bins (or the
    job's metric on the masks), a B-spline interpolator of ``interpolation_order`` while
    optimising, adaptive stochastic gradient descent on ``samples`` random coordinates per
    iteration, and ``exact_gradient_samples`` for its automatic step-size estimation.

    - ``prepass_*``: the mask pass that starts every registration (pyramid ``prepass_shrink`` per
      resolution, coarse first; ``prepass_iterations`` per resolution, ``slice_prepass_iterations``
      on the central slice for ``mi-slice``), sampled within ``prepass_band_mm`` of the CT surface
      (``None``: the whole box) — it brings the two surfaces together from the pre-alignment;
    - ``shrink``, ``iterations``, ``samples``: the full mask schedule after it (``refine: "none"``,
      ``mi-slice``), sampled within ``boundary_band_mm`` of the CT mask's surface, where a binary
      image has gradient (``None``: everywhere in the box);
    - ``refine_*``: the rigid intensity pass of ``refine: "intensity"`` (one resolution), sampled
      in the CT object and up to ``refine_margin_mm`` outside it (``None``: the whole grid);
    - ``crop_margin_mm``: the linear ``mi-3d`` passes see only the box holding the PET object plus
      this margin (mm); it must exceed the residual misalignment after the pre-alignment (4 mm and
      5° per axis on a ~30 mm object is ≈ 6.6 mm), and the CT around it (air, the table) holds
      nothing to match;
    - ``nonrigid_*``: the B-spline step — control-point spacing (mm), iterations per resolution
      (two) and the weight of the bending-energy penalty against the metric.
    """

    working_spacing_mm: float = 0.5
    shrink: tuple[int, ...] = (2, 1)
    iterations: tuple[int, ...] = (150, 150)
    samples: int = 5000
    prepass_shrink: tuple[int, ...] = (2,)
    prepass_iterations: tuple[int, ...] = (100,)
    prepass_samples: int = 1000
    prepass_band_mm: float | None = None
    slice_prepass_iterations: tuple[int, ...] = (300,)
    bins: int = 32
    interpolation_order: int = 1
    boundary_band_mm: float | None = 1.5
    exact_gradient_samples: int = 10000
    refine_iterations: int = 450
    refine_samples: int = 1000
    refine_margin_mm: float | None = 1.5
    crop_margin_mm: float = 7.0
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
    if metric not in METRICS:
        msg = f"metric must be one of {sorted(METRICS)}, got {metric!r}"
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
        "Metric": METRICS[metric],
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
