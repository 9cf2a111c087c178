"""Binarisation: min–max rescale to 0–255, then threshold (thesis §2.2.1: 18 CT, 20 PET, or Otsu).

The rescale is the volume's own min–max: v' = 255 (v − min) / (max − min), computed over the
volume as it is binarised (for the MI methods that is the working-grid volume). A voxel is
foreground when v' > threshold (strictly, as the thesis' ε). ``"auto"`` takes Otsu's threshold
on the 256-bin histogram of the rescaled values (the thesis' "future work": a threshold derived
from the intensity statistics).

Measured (benchmarks on phantom 2, half size, 6 cases, masks-only mi-3d): the thesis' fixed
thresholds gave a mean TRE of 0.095 mm (worst point 0.19 mm), Otsu 0.41 mm (worst 0.56 mm). Why:
Otsu puts both boundaries at about half the object level — the CT's at the body's outer surface,
the PET's at the inside of the PE wall, which holds no activity — so the two masks differ by the
wall thickness, unevenly around the flat side and the filling port. The low fixed PET threshold
(20/255, a quarter of the chamber level) takes in the blur spill-out across the wall and lands
near the CT outline. So the fixed thresholds are the default; ``"auto"`` stays available for
volumes whose range the fixed values do not suit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import SimpleITK as sitk

from worker.pipelines.errors import PipelineError

#: The thesis' thresholds on the 0–255 rescaled range.
THESIS_THRESHOLDS = {"ct": 18.0, "pet": 20.0}
#: Above this foreground fraction the mask is "full": with a strict ``>`` the darkest voxel is always
#: background, so a threshold at or just above 0 leaves only noise-level background and no object
#: boundary to register (below 0.5 % background).
MAX_FOREGROUND_FRACTION = 0.995


@dataclass(frozen=True)
class Binarised:
    """A 0/1 uint8 mask on the input's grid, the threshold used (0–255 scale) and the foreground fraction."""

    mask: sitk.Image
    threshold: float
    foreground_fraction: float


def rescale_255(values: np.ndarray) -> np.ndarray:
    """Min–max rescale to [0, 255] as float32 (a constant volume maps to all zeros)."""
    v = np.asarray(values, dtype=np.float32)
    lo, hi = float(v.min()), float(v.max())
    if hi <= lo:
        return np.zeros_like(v)
    return (v - np.float32(lo)) * np.float32(255.0 / (hi - lo))


def otsu_255(rescaled: np.ndarray) -> float:
    """Otsu's threshold of values on [0, 255] from a 256-bin histogram (returned as a bin edge)."""
    hist, edges = np.histogram(rescaled, bins=256, range=(0.0, 255.0))
    p = hist.astype(float) / max(hist.sum(), 1)
    omega = np.cumsum(p)
    centres = (edges[:-1] + edges[1:]) / 2.0
    mu = np.cumsum(p * centres)
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu[-1] * omega - mu) ** 2 / (omega * (1.0 - omega))
    between[~np.isfinite(between)] = -1.0
    return float(edges[int(np.argmax(between)) + 1])


def binarise(*, image: sitk.Image, threshold: float | str, which: str) -> Binarised:
    """Threshold ``image`` on its 0–255 rescaled range; ``which`` is ``"ct"`` or ``"pet"`` (for messages).

    Raises ``PipelineError("empty-mask" | "full-mask", …, field="params.thresholds")`` when no
    voxel is foreground, or more than :data:`MAX_FOREGROUND_FRACTION` of them are.
    """
    values = rescale_255(sitk.GetArrayViewFromImage(image))
    used = otsu_255(values) if threshold == "auto" else float(threshold)
    if not np.isfinite(used) or not 0.0 <= used <= 255.0:
        msg = f"threshold must be 'auto' or in [0, 255], got {threshold}"
        raise ValueError(msg)
    fg = values > np.float32(used)
    fraction = float(fg.mean())
    label = f"{which.upper()} threshold {used:.1f}" + (" (auto, Otsu)" if threshold == "auto" else "")
    if fraction == 0.0:
        raise PipelineError(
            "empty-mask", f"{label} on the 0-255 rescaled range leaves no foreground voxel", field="params.thresholds"
        )
    if fraction > MAX_FOREGROUND_FRACTION:
        raise PipelineError(
            "full-mask",
            f"{label} on the 0-255 rescaled range makes {100 * fraction:.2f}% of "
            f"the voxels foreground (at most {100 * MAX_FOREGROUND_FRACTION:.1f}% allowed)",
            field="params.thresholds",
        )
    mask = sitk.GetImageFromArray(fg.astype(np.uint8))
    mask.CopyInformation(image)
    return Binarised(mask=mask, threshold=used, foreground_fraction=fraction)
