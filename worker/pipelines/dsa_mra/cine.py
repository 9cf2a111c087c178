"""The cine overlay of a multi-frame DSA (seed paper §4.1: the virtual DSA over the DSA "with or without cine").

The registered pose is one for the whole run, so the virtual DSA is computed once and laid over
every frame (:func:`~.virtual_dsa.transparency_overlay`). All frames share the grey window of the
registered frame, so the registered frame of the cine is pixel for pixel the still overlay
``virtual_dsa_overlay_{i}.png`` and the grey levels do not flicker from frame to frame. The cine
is an APNG (:mod:`worker.imaging.apng`) with one file frame per DSA frame, each shown
:data:`FRAME_MS` ms (the stored image carries no frame time).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from worker.imaging.apng import write_apng
from worker.imaging.fusion import percentile_window
from worker.pipelines.dsa_mra.virtual_dsa import DISPLAY_PERCENTILES, transparency_overlay

#: How long each frame shows, ms (4 frames per second).
FRAME_MS = 250


def cine_overlays(*, frames: np.ndarray, virtual: np.ndarray, registered_frame: int) -> list[np.ndarray]:
    """RGB (H, W, 3) uint8 overlays of ``virtual`` (H, W) on each of ``frames`` (n, H, W), in the
    grey window of ``frames[registered_frame]``."""
    stack = np.asarray(frames, dtype=np.float64)
    if stack.ndim != 3 or not 0 <= registered_frame < len(stack):
        msg = f"frames must be (n, H, W) with registered_frame in [0, n), got {stack.shape} and {registered_frame}"
        raise ValueError(msg)
    window = percentile_window(stack[registered_frame], percentiles=DISPLAY_PERCENTILES)
    return [transparency_overlay(dsa=frame, virtual=virtual, window=window) for frame in stack]


def write_cine(
    *, workdir: Path, view: int, frames: np.ndarray, virtual: np.ndarray, registered_frame: int
) -> tuple[Path, dict[str, Any]]:
    """Write ``cine_overlay_{view}.png`` into ``workdir``; returns its path and its ``report.cine[]`` entry."""
    path = write_apng(
        Path(workdir) / f"cine_overlay_{view}.png",
        cine_overlays(frames=frames, virtual=virtual, registered_frame=registered_frame),
        delay_ms=FRAME_MS,
    )
    entry = {
        "view": view,
        "artifact": path.name,
        "frames": len(frames),
        "registered_frame": registered_frame,
        "frame_ms": FRAME_MS,
        "grey_window": "the registered frame's 1-99.5 % percentile window, for every frame",
    }
    return path, entry
