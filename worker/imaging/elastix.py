"""A small SimpleElastix runner: one output directory per run, log captured, failures typed.

docs/hazards.md rules applied here: elastix never writes into the current directory (every run gets
its own ``output_dir`` with ``LogToConsoleOff()`` / ``LogToFileOn()``); parameter maps are plain
dicts (``ParameterObject`` cannot be pickled); the thread count is set once per process through
``ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS`` (``SetNumberOfThreads`` per run is sticky and is not
used). A failed ``Execute()`` becomes ``PipelineError("elastix-failed", …)`` carrying the log
lines that explain it.

Transforms come back as 4×4 matrices in ITK's convention: a point in the fixed image's physical
space (LPS mm) → the corresponding point in the moving image's physical space.
"""

from __future__ import annotations

import os
import re
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# Once per process (docs/hazards.md). ITK reads this when its global thread pool first starts, so a
# worker that wants another count sets it in its environment before starting; the default here
# equals ITK's own (all cores) and only makes the choice explicit.
os.environ.setdefault("ITK_GLOBAL_DEFAULT_NUMBER_OF_THREADS", str(os.cpu_count() or 1))

import SimpleITK as sitk

from worker.imaging.transforms import matrix_to_sitk
from worker.pipelines.errors import PipelineError

ParameterMap = Mapping[str, str | float | int | bool | Sequence[str | float | int | bool]]

_ERROR_LINE = re.compile(r"error|exception|description|too many samples|could not|failed|invalid", re.IGNORECASE)


@dataclass(frozen=True)
class ElastixRun:
    """What one elastix run produced.

    ``transform_maps`` are the resulting transform parameter maps as plain dicts (one per input
    parameter map, elastix order: the first is applied first to a fixed point). ``metric_values``
    holds, per parameter map, per resolution, the metric value at every iteration.
    """

    transform_maps: list[dict[str, tuple[str, ...]]]
    log: str
    log_path: Path
    transform_paths: list[Path]
    metric_values: list[list[list[float]]]
    seconds: float


def _as_strings(value: object) -> tuple[str, ...]:
    if isinstance(value, bool):
        return ("true" if value else "false",)
    if isinstance(value, str | int | float):
        return (str(value),)
    return tuple("true" if v is True else "false" if v is False else str(v) for v in value)  # type: ignore[union-attr]


def _iteration_values(output_dir: Path, n_maps: int) -> list[list[list[float]]]:
    """Metric values from ``IterationInfo.<map>.R<level>.txt`` (second column)."""
    out: list[list[list[float]]] = []
    for k in range(n_maps):
        levels = []
        for path in sorted(output_dir.glob(f"IterationInfo.{k}.R*.txt"), key=lambda p: int(p.stem.split("R")[-1])):
            values = []
            for line in path.read_text(errors="replace").splitlines()[1:]:
                cols = line.split()
                if len(cols) >= 2:
                    try:
                        values.append(float(cols[1]))
                    except ValueError:
                        continue
            levels.append(values)
        out.append(levels)
    return out


def error_lines(log: str, *, limit: int = 20) -> list[str]:
    """The log lines that look like the reason for a failure (at most ``limit``, in order)."""
    return [line.strip() for line in log.splitlines() if _ERROR_LINE.search(line)][:limit]


@contextmanager
def _console_into(path: Path) -> Iterator[None]:
    """Send the process' stdout/stderr file descriptors to ``path`` for the duration of the block.

    elastix's C++ code still prints ("Writing image ...") with console logging off; those lines
    belong in the job's log, not in the worker's output. File-descriptor level, so it affects the
    whole process: one registration per worker process at a time is the rule anyway (docs/hazards.md).
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with path.open("ab") as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def run_elastix(
    *,
    fixed: sitk.Image,
    moving: sitk.Image,
    parameter_maps: Sequence[ParameterMap],
    output_dir: Path,
    initial_transform: Path | None = None,
    fixed_mask: sitk.Image | None = None,
) -> ElastixRun:
    """Register ``moving`` onto ``fixed`` with the given parameter maps (applied in sequence).

    ``output_dir`` is created if needed and receives ``elastix.log``, ``TransformParameters.<k>.txt``
    and ``IterationInfo.<k>.R<level>.txt`` (``WriteIterationInfo`` is forced on). No result image is
    written. ``initial_transform`` is an elastix transform parameter file applied before the first
    map. ``fixed_mask`` (0/1 uint8 on the fixed grid) restricts where the metric is sampled. Raises
    ``PipelineError("elastix-failed", …)`` with the relevant log lines on failure.
    """
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    params = sitk.VectorOfParameterMap()
    for pmap in parameter_maps:
        m = sitk.ParameterMap()
        for key, value in pmap.items():
            m[key] = _as_strings(value)
        m["WriteIterationInfo"] = ("true",)
        m["WriteResultImage"] = ("false",)
        params.append(m)

    filt = sitk.ElastixImageFilter()
    filt.SetFixedImage(fixed)
    filt.SetMovingImage(moving)
    filt.SetParameterMap(params)
    if initial_transform is not None:
        filt.SetInitialTransformParameterFileName(str(initial_transform))
    if fixed_mask is not None:
        filt.SetFixedMask(sitk.Cast(fixed_mask, sitk.sitkUInt8))
    filt.SetOutputDirectory(str(output_dir))
    filt.LogToConsoleOff()
    filt.LogToFileOn()
    log_path = output_dir / "elastix.log"
    start = time.perf_counter()
    console_path = output_dir / "console.txt"
    try:
        with _console_into(console_path):
            filt.Execute()
    except RuntimeError as exc:
        log = log_path.read_text(errors="replace") if log_path.exists() else ""
        lines = error_lines(log) or [str(exc).strip().splitlines()[-1] if str(exc).strip() else "unknown error"]
        reason = next((line for line in lines if line.lower().startswith("description")), lines[-1])
        raise PipelineError(
            "elastix-failed",
            f"elastix registration failed: {reason}",
            errors=[{"log_line": line} for line in lines],
        ) from exc
    seconds = time.perf_counter() - start
    for result in output_dir.glob("result.*"):  # written whatever WriteResultImage says (docs/hazards.md)
        result.unlink()
    log = log_path.read_text(errors="replace") if log_path.exists() else ""
    if console_path.exists() and console_path.stat().st_size:
        log += "\n===== console =====\n" + console_path.read_text(errors="replace")
    maps = [{k: tuple(v) for k, v in m.items()} for m in filt.GetTransformParameterMap()]
    paths = sorted(output_dir.glob("TransformParameters.*.txt"), key=lambda p: int(p.stem.split(".")[-1]))
    return ElastixRun(
        transform_maps=maps,
        log=log,
        log_path=log_path,
        transform_paths=paths,
        metric_values=_iteration_values(output_dir, len(parameter_maps)),
        seconds=seconds,
    )


def final_metric_values(run: ElastixRun) -> list[float]:
    """The metric value at the last iteration of each parameter map (last resolution)."""
    return [levels[-1][-1] for levels in run.metric_values if levels and levels[-1]]


def transform_map_to_matrix(tmap: Mapping[str, Sequence[str]]) -> np.ndarray:
    """4×4 (3D) or 3×3 (2D) homogeneous matrix of one linear elastix transform map.

    Supports ``EulerTransform``, ``SimilarityTransform`` and ``AffineTransform`` (elastix's names),
    with their ``CenterOfRotationPoint``: x ↦ A (x − c) + t + c, fixed → moving, mm.
    """
    name = tmap["Transform"][0]
    dim = int(tmap["FixedImageDimension"][0])
    params = [float(v) for v in tmap["TransformParameters"]]
    centre = [float(v) for v in tmap["CenterOfRotationPoint"]]
    if name == "EulerTransform":
        tx = sitk.Euler3DTransform() if dim == 3 else sitk.Euler2DTransform()
        if dim == 3:
            tx.SetComputeZYX(tmap.get("ComputeZYX", ("false",))[0] == "true")
    elif name == "SimilarityTransform":
        tx = sitk.Similarity3DTransform() if dim == 3 else sitk.Similarity2DTransform()
    elif name == "AffineTransform":
        tx = sitk.AffineTransform(dim)
    else:
        msg = f"only Euler, Similarity and Affine transforms convert to a matrix, got {name}"
        raise ValueError(msg)
    tx.SetCenter(centre)
    tx.SetParameters(params)
    a = np.array(tx.GetMatrix(), dtype=float).reshape(dim, dim)
    c = np.array(centre)
    out = np.eye(dim + 1)
    out[:dim, :dim] = a
    out[:dim, dim] = np.array(tx.GetTranslation()) + c - a @ c
    return out


def write_transform_parameter_file(*, matrix4: np.ndarray, reference: sitk.Image, path: Path) -> Path:
    """Write ``matrix4`` (fixed → moving, LPS mm) as a self-contained transformix parameter file.

    The ``AffineTransform`` of :func:`worker.imaging.transforms.matrix_to_sitk` (centre 0, the
    matrix checked there), with no initial transform, the output grid of ``reference`` (the fixed
    image) and a cubic B-spline resampler: ``transformix -in moving -tp <path>`` resamples the
    moving image onto the fixed grid through ``matrix4``, and :func:`transform_map_to_matrix` of the
    file gives ``matrix4`` back. Returns ``path``.
    """
    affine = matrix_to_sitk(matrix4)
    tmap = {
        "Transform": "AffineTransform",
        "NumberOfParameters": 12,
        "TransformParameters": affine.GetParameters(),
        "CenterOfRotationPoint": affine.GetFixedParameters(),
        "InitialTransformParameterFileName": "NoInitialTransform",
        "HowToCombineTransforms": "Compose",
        "FixedImageDimension": 3,
        "MovingImageDimension": 3,
        "FixedInternalImagePixelType": "float",
        "MovingInternalImagePixelType": "float",
        "Size": list(reference.GetSize()),
        "Index": [0, 0, 0],
        "Spacing": list(reference.GetSpacing()),
        "Origin": list(reference.GetOrigin()),
        "Direction": list(reference.GetDirection()),
        "UseDirectionCosines": True,
        "ResampleInterpolator": "FinalBSplineInterpolator",
        "FinalBSplineInterpolationOrder": 3,
        "Resampler": "DefaultResampler",
        "DefaultPixelValue": 0,
        "ResultImageFormat": "nii",
        "ResultImagePixelType": "float",
        "CompressResultImage": False,
    }
    pmap = sitk.ParameterMap()
    for key, value in tmap.items():
        pmap[key] = _as_strings(value)
    path = Path(path)
    sitk.WriteParameterFile(pmap, str(path))
    return path
