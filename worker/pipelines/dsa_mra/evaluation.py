"""The seed paper's robustness/accuracy protocol (Table 1, Fig. 5) as a feature.

From the gold-standard pose, starting poses are perturbed in the C-arm frame of view 0 by δZ (a
translation along +z) and δθ, δφ, δψ (rotations about the C-arm x, y, z axes through the MRA
volume's centre), each drawn uniformly in ± the level's range; there is no in-plane translation
(δX = δY = 0), as in the paper. Levels: 1: ±25 mm/±4°, 2: ±50 mm/±8°, 3: ±75 mm/±12°,
4: ±100 mm/±16°. Each start is registered; a registration succeeds when the RMS marker
re-projection distance is below 4 mm. Per level: the success rate and the mean RMS of the
successes.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from worker.imaging.carm import rigid_matrix
from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.metrics import SUCCESS_RMS_MM, marker_report
from worker.pipelines.dsa_mra.multiview import view_transforms
from worker.pipelines.dsa_mra.registration import View, register
from worker.pipelines.dsa_mra.vessel_model import VesselModel

TABLE1_LEVELS: dict[int, tuple[float, float]] = {1: (25.0, 4.0), 2: (50.0, 8.0), 3: (75.0, 12.0), 4: (100.0, 16.0)}


def perturbation(*, level: int, rng: np.random.Generator) -> np.ndarray:
    """(6,) params (0, 0, δZ mm, δθ, δφ, δψ deg) drawn uniformly within Table 1 ``level``."""
    if level not in TABLE1_LEVELS:
        msg = f"level must be one of {sorted(TABLE1_LEVELS)}, got {level}"
        raise ValueError(msg)
    depth, angle = TABLE1_LEVELS[level]
    return np.r_[0.0, 0.0, rng.uniform(-depth, depth), rng.uniform(-angle, angle, 3)]


def perturbed_start(*, gold_transform: np.ndarray, center_mm: np.ndarray, params: np.ndarray) -> np.ndarray:
    """The start ``rigid_matrix(params, c) @ gold`` with c the MRA point ``center_mm`` (LPS) in the gold C-arm frame."""
    gold = np.asarray(gold_transform, dtype=np.float64)
    centre = gold[:3, :3] @ np.asarray(center_mm, dtype=np.float64) + gold[:3, 3]
    return rigid_matrix(params=params, center=centre) @ gold


def evaluate(
    *,
    vessel: VesselModel,
    views: list[View],
    gold_transform: np.ndarray,
    markers_mm: np.ndarray,
    markers_px: list[np.ndarray],
    center_mm: np.ndarray,
    levels: Sequence[int] = (1, 2, 3, 4),
    starts: int = 10,
    settings: AnnealingSettings,
    rng: np.random.Generator,
    progress: Callable[[float], None] | None = None,
) -> dict:
    """Run Table 1: ``starts`` perturbed registrations per level from ``gold_transform`` (MRA → view-0 C-arm).

    ``markers_mm`` (n, 3) MRA LPS; ``markers_px[k]`` (n, 2) their pixels in view k; ``center_mm``
    the MRA volume centre (LPS mm) the rotations turn about. Returns ``{"levels": [{level,
    dz_mm, angle_deg, starts, successes, success_rate, mean_rms_success_mm (None without
    successes), rms_mm: [...], seconds: [...]}], "gold_rms_mm", "success_threshold_mm"}``.
    """
    if int(starts) < 1:
        msg = f"starts must be a positive integer, got {starts}"
        raise ValueError(msg)
    unknown = [level for level in levels if level not in TABLE1_LEVELS]
    if unknown or not levels:
        msg = f"levels must be a non-empty subset of {sorted(TABLE1_LEVELS)}, got {list(levels)}"
        raise ValueError(msg)
    relative = [view.relative_pose for view in views]
    geometries = [view.geometry for view in views]

    def rms(transforms: list[np.ndarray]) -> float:
        return marker_report(
            markers_mm=markers_mm, markers_px=markers_px, geometries=geometries, transforms=transforms
        )["rms_mm"]

    results = []
    total, done = len(levels) * int(starts), 0
    for level in levels:
        depth, angle = TABLE1_LEVELS[level]
        errors, seconds = [], []
        for _ in range(int(starts)):
            start = perturbed_start(
                gold_transform=gold_transform, center_mm=center_mm, params=perturbation(level=level, rng=rng)
            )
            began = time.perf_counter()
            registration = register(vessel=vessel, views=views, initial_transform=start, settings=settings, rng=rng)
            seconds.append(time.perf_counter() - began)
            errors.append(rms(registration.view_transforms))
            done += 1
            if progress is not None:
                progress(done / total)
        ok = [e for e in errors if e < SUCCESS_RMS_MM]
        results.append(
            {
                "level": int(level),
                "dz_mm": depth,
                "angle_deg": angle,
                "starts": int(starts),
                "successes": len(ok),
                "success_rate": len(ok) / len(errors),
                "mean_rms_success_mm": float(np.mean(ok)) if ok else None,
                "rms_mm": errors,
                "seconds": seconds,
            }
        )
    return {
        "levels": results,
        "gold_rms_mm": rms(view_transforms(transform=gold_transform, relative=relative)),
        "success_threshold_mm": SUCCESS_RMS_MM,
    }


def evaluation_plot(evaluation: dict, *, path: Path | None = None, label: str = "HSA") -> bytes:
    """Fig. 5 style PNG: success rate (%, bars) and mean RMS of the successes (mm, line) per level.

    ``evaluation`` is what :func:`evaluate` returns; ``path``, when given, receives the PNG too.
    """
    rows = evaluation["levels"]
    levels = [r["level"] for r in rows]
    rates = [100.0 * r["success_rate"] for r in rows]
    means = [np.nan if r["mean_rms_success_mm"] is None else r["mean_rms_success_mm"] for r in rows]
    figure, left = plt.subplots(figsize=(5.5, 3.6), dpi=100)
    left.bar(levels, rates, color="#7aa6c2", label=f"{label} success rate")
    left.set_ylim(0, 105)
    left.set_xlabel("experiment (Table 1 level)")
    left.set_ylabel("successful registrations (%)")
    left.set_xticks(levels)
    right = left.twinx()
    right.plot(levels, means, "o-", color="#b03a2e", label="mean RMS of successes")
    right.set_ylabel("mean RMS re-projection distance (mm)")
    right.set_ylim(0, max(1.0, np.nanmax(means) * 1.3) if np.isfinite(means).any() else 1.0)
    figure.legend(loc="lower left", bbox_to_anchor=(0.12, 0.15), fontsize=8)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    plt.close(figure)
    data = buffer.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data
