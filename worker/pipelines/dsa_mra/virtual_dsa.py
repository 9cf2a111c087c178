"""Virtual DSA (the seed paper's §4.1) and the overlay pictures of the dsa-mra job.

The virtual DSA is "a simple MIP algorithm with a conic projection" of the whole MRA through the
registered pose: every detector pixel gets the maximum MRA intensity along its ray from the source
(A's ray caster, :func:`worker.pipelines.dsa_mra.projection.ray_cast`, trilinear samples every
``step_mm``). Pictures (RGB uint8 arrays; :func:`worker.imaging.fusion.write_png` writes them):

- :func:`transparency_overlay`: the original DSA in grey with the virtual DSA in red on top, the
  red opacity growing with the virtual DSA's brightness (the MRA background stays transparent);
- :func:`contour_overlay`: the outlines (one pixel wide, 8-connected boundary) of masks in colour
  over the DSA or the MIP — the projected MRA vessel, the DSA selection, the MIP selection;
- :func:`annealing_plot`: the energy and temperature of the Hybrid Simulated Annealing over its
  trajectories (matplotlib, Agg backend), one dashed line between registration passes.

Grey levels use a percentile window of the displayed image (1–99.5 %).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import numpy as np
import SimpleITK as sitk
from matplotlib import pyplot as plt
from scipy import ndimage

from worker.imaging.carm import CArmGeometry
from worker.imaging.fusion import percentile_window, to_uint8
from worker.pipelines.dsa_mra.projection import ray_cast

DISPLAY_PERCENTILES = (1.0, 99.5)
VIRTUAL_STRIDE = 2  # detector pixels per virtual-DSA ray, per axis


def virtual_dsa(*, mra: sitk.Image, geometry: CArmGeometry, transform: np.ndarray, step_mm: float) -> np.ndarray:
    """(H, W) float conic MIP of ``mra`` through ``transform`` (MRA LPS → C-arm) onto the detector of ``geometry``.

    Rays go through every ``VIRTUAL_STRIDE``-th detector pixel block (a picture for the eye: a
    quarter of the rays) and each ray's value fills its block."""
    _, mip = ray_cast(volume=mra, geometry=geometry, transform=transform, step_mm=step_mm, stride=VIRTUAL_STRIDE)
    rows, cols = geometry.shape
    return np.repeat(np.repeat(mip, VIRTUAL_STRIDE, axis=0), VIRTUAL_STRIDE, axis=1)[:rows, :cols]


def grey(*, image: np.ndarray, window: tuple[float, float] | None = None) -> np.ndarray:
    """uint8 grey levels of a 2D image in ``window`` (low, high), by default its 1–99.5 % percentile window."""
    values = np.asarray(image, dtype=np.float64)
    return to_uint8(values, window=window or percentile_window(values, percentiles=DISPLAY_PERCENTILES))


def transparency_overlay(
    *, dsa: np.ndarray, virtual: np.ndarray, opacity: float = 0.6, window: tuple[float, float] | None = None
) -> np.ndarray:
    """RGB (H, W, 3) uint8: ``dsa`` in grey (in ``window``, default its own, see :func:`grey`),
    ``virtual`` (same shape) in red with opacity ``opacity · w``, where w in [0, 1] is the virtual
    DSA rescaled between its median (the MRA background) and its 99.5th percentile."""
    if dsa.shape != virtual.shape:
        msg = f"dsa and virtual DSA must have the same shape, got {dsa.shape} and {virtual.shape}"
        raise ValueError(msg)
    if not 0.0 <= opacity <= 1.0:
        msg = f"opacity must be in [0, 1], got {opacity}"
        raise ValueError(msg)
    base = np.repeat(grey(image=dsa, window=window)[..., None].astype(np.float64), 3, axis=2)
    low, high = float(np.median(virtual)), float(np.percentile(virtual, 99.5))
    weight = np.clip((np.asarray(virtual, dtype=np.float64) - low) / max(high - low, 1e-12), 0.0, 1.0)[..., None]
    red = np.array([255.0, 0.0, 0.0])
    return np.rint(base * (1.0 - opacity * weight) + red * opacity * weight).astype(np.uint8)


def contour_overlay(
    *, image: np.ndarray, masks: Sequence[np.ndarray], colours: Sequence[tuple[int, int, int]]
) -> np.ndarray:
    """RGB (H, W, 3) uint8: ``image`` in grey with the boundary of each of ``masks`` (bool, image
    shape) drawn in the matching colour of ``colours``, later masks on top."""
    if len(masks) != len(colours):
        msg = f"need one colour per mask, got {len(masks)} masks and {len(colours)} colours"
        raise ValueError(msg)
    rgb = np.repeat(grey(image=image)[..., None], 3, axis=2)
    for mask, colour in zip(masks, colours, strict=True):
        region = np.asarray(mask, dtype=bool)
        if region.shape != image.shape:
            msg = f"masks must have the image shape {image.shape}, got {region.shape}"
            raise ValueError(msg)
        rgb[region & ~ndimage.binary_erosion(region, structure=np.ones((3, 3), dtype=bool), border_value=0)] = colour
    return rgb


def annealing_plot(*, histories: Sequence[Sequence[tuple[float, float]]], path: Path) -> Path:
    """PNG at ``path`` of (energy, temperature) per HSA trajectory, the passes' ``histories`` end to end."""
    steps = [np.asarray(h, dtype=np.float64).reshape(-1, 2) for h in histories]
    history = np.concatenate(steps)
    if len(history) == 0:
        msg = "histories must hold at least one (energy, temperature) step, got none"
        raise ValueError(msg)
    figure, left = plt.subplots(figsize=(7, 4), dpi=100)
    left.plot(history[:, 0], color="tab:blue")
    left.set_xlabel("HSA trajectory")
    left.set_ylabel("smoothed energy", color="tab:blue")
    right = left.twinx()
    right.semilogy(history[:, 1], color="tab:red")
    right.set_ylabel("temperature", color="tab:red")
    for boundary in np.cumsum([len(h) for h in steps])[:-1]:
        left.axvline(boundary, color="grey", linestyle="--")
    # Fixed margins (fit the labels at this size) and zlib level 1: tight_layout measured every tick label
    # and level 6 packed harder, together ~0.2 s of the job's render stage.
    figure.subplots_adjust(left=0.12, right=0.88, bottom=0.13, top=0.96)
    figure.savefig(path, pil_kwargs={"compress_level": 1})
    plt.close(figure)
    return Path(path)
