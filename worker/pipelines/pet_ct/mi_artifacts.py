"""The MI methods' own artifacts: mask PNGs, the metric plot, the non-rigid deformation field."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from matplotlib.figure import Figure
from PIL import Image

from worker.imaging.elastix import ElastixRun


def save_mask_png(mask: sitk.Image, path: Path) -> Path:
    """PNG of the mask's central axial slice (white foreground)."""
    arr = sitk.GetArrayViewFromImage(mask)
    Image.fromarray((arr[arr.shape[0] // 2] > 0).astype(np.uint8) * 255).save(path)
    return path


def metric_plot(runs: Sequence[tuple[str, ElastixRun]], path: Path) -> Path:
    """PNG of every pass's metric value per iteration, resolutions in sequence."""
    fig = Figure(figsize=(7, 4), dpi=100)  # no pyplot: no global backend or figure registry
    ax = fig.subplots()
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
    return path


def deformation_field(*, run: ElastixRun, reference: sitk.Image, outer: np.ndarray, t0: np.ndarray, path: Path) -> Path:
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
