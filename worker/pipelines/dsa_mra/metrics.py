"""Registration accuracy from markers: re-projection distances (seed paper Fig. 4), their RMS, success.

A marker's re-projection distance is the distance (mm) between its 3D MRA position mapped into
a view's C-arm frame and the ray from the source through its 2D DSA position. A registration is
successful when the RMS over all markers (and all views) is below 4 mm, as in the seed paper.
"""

from __future__ import annotations

import numpy as np

from worker.imaging.carm import CArmGeometry, reprojection_distances

SUCCESS_RMS_MM = 4.0


def marker_report(
    *,
    markers_mm: np.ndarray,
    markers_px: list[np.ndarray],
    geometries: list[CArmGeometry],
    transforms: list[np.ndarray],
) -> dict:
    """Per-view re-projection distances (mm), the RMS over every marker of every view, and ``success``.

    ``markers_mm`` (n, 3) MRA LPS mm; ``markers_px[k]`` (n, 2) their pixels ``[u, v]`` in view k;
    ``transforms[k]`` MRA LPS → view-k C-arm. Returns ``{"distances_mm": [[…] per view],
    "rms_mm": float, "success": bool, "success_threshold_mm": 4.0}``.
    """
    if not (len(markers_px) == len(geometries) == len(transforms)) or not markers_px:
        msg = (
            "markers_px, geometries and transforms need one entry per view, got "
            f"{len(markers_px)}, {len(geometries)} and {len(transforms)}"
        )
        raise ValueError(msg)
    points = np.asarray(markers_mm, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        msg = f"markers_mm must have shape (n, 3) with n >= 1, got {points.shape}"
        raise ValueError(msg)
    distances = [
        reprojection_distances(
            points_mm=points, pixels=np.asarray(pixels, dtype=np.float64), geometry=geometry, transform=transform
        )
        for pixels, geometry, transform in zip(markers_px, geometries, transforms, strict=True)
    ]
    rms = float(np.sqrt(np.mean(np.concatenate(distances) ** 2)))
    return {
        "distances_mm": [d.tolist() for d in distances],
        "rms_mm": rms,
        "success": bool(rms < SUCCESS_RMS_MM),
        "success_threshold_mm": SUCCESS_RMS_MM,
    }
