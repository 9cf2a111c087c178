"""Benchmark of the pet-ct MI methods on phantom 2: accuracy vs truth and time beside elastix's default.

Usage: ``python benchmarks/pet_ct.py [--cases 20] [--size half full] [--seed 1000] [--thresholds fixed|auto]``

For each random case (rotation ≤ 5° per axis, translation ≤ 4 mm per axis, FOV z offset ≤ 10 mm
given as ``fov_offset_mm``; 8 validation points inside chamber C2):

- ``mi-3d``: the whole job (``pipeline.run``: register, resample, fuse, report; NIfTI-like inputs,
  so no DICOM outputs) — TRE mean/max (3D, mm, CT frame, via ``metrics.point_errors``), the
  ``register`` stage time and the whole job time;
- baseline: ``sitk.GetDefaultParameterMap("rigid")`` on the RAW intensities (CT vs PET at their
  native grids), in the same process and on the same case, started from the same FOV offset (the
  PET origin is shifted by −offset) — its TRE and time. Its result-image interpolator is set to
  nearest neighbour, as ours is, because elastix resamples a result image we discard;
- ``mi-slice``: in-plane error (mean √(dx²+dy²)) on points of the central CT slice and the mean |dz|
  it cannot correct (the case's residual z misalignment).

Prints one row per case, then a summary per size with the ratios ours / baseline. Settings used
are printed first (``MiSettings`` defaults of ``worker.pipelines.pet_ct.mutual_information``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import SimpleITK as sitk

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.phantoms.pet_ct import SIZES, as_input, thesis_phantom  # noqa: E402
from worker.imaging.elastix import run_elastix, transform_map_to_matrix  # noqa: E402
from worker.pipelines.base import Progress  # noqa: E402
from worker.pipelines.pet_ct.mutual_information import MiSettings, register  # noqa: E402
from worker.pipelines.pet_ct.metrics import point_errors  # noqa: E402
from worker.pipelines.pet_ct.params import PetCtParams  # noqa: E402
from worker.pipelines.pet_ct.pipeline import run  # noqa: E402


def _baseline(case, workdir: Path) -> tuple[np.ndarray, float]:
    """elastix's default rigid map on raw intensities; returns (matrix, seconds)."""
    offset = np.asarray(case.fov_offset_mm)
    moving = sitk.Image(case.pet)
    moving.SetOrigin(tuple(float(v) for v in np.asarray(case.pet.GetOrigin()) - offset))
    pmap = {k: tuple(v) for k, v in sitk.GetDefaultParameterMap("rigid").items()}
    pmap["ResampleInterpolator"] = ("FinalNearestNeighborInterpolator",)
    start = time.perf_counter()
    out = run_elastix(fixed=sitk.Cast(case.ct, sitk.sitkFloat32), moving=moving, parameter_maps=[pmap],
                      output_dir=workdir / "baseline")
    seconds = time.perf_counter() - start
    m = transform_map_to_matrix(out.transform_maps[0])
    m[:3, 3] += offset
    return m, seconds


def _slice_errors(case, matrix: np.ndarray) -> tuple[float, float]:
    """(mean in-plane error, mean |z| error) in mm on the validation points moved to the central CT slice."""
    z = case.ct.TransformIndexToPhysicalPoint((0, 0, case.ct.GetSize()[2] // 2))[2]
    pts = case.points_fixed_mm.copy()
    pts[:, 2] = z
    truth = pts @ case.matrix_true[:3, :3].T + case.matrix_true[:3, 3]  # the true PET points
    found = (truth - matrix[:3, 3]) @ np.linalg.inv(matrix[:3, :3]).T  # where mi-slice puts them on the CT
    diff = found - pts
    return float(np.mean(np.hypot(diff[:, 0], diff[:, 1]))), float(np.mean(np.abs(diff[:, 2])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--size", nargs="+", default=["half", "full"], choices=sorted(SIZES))
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--thresholds", choices=["fixed", "auto"], default="fixed")
    ap.add_argument("--no-baseline", action="store_true")
    args = ap.parse_args()
    thresholds = "auto" if args.thresholds == "auto" else {"ct": 18, "pet": 20}
    print("settings:", asdict(MiSettings()), "thresholds:", thresholds, flush=True)
    for size in args.size:
        rows = []
        print(f"\n== size {size}: CT {SIZES[size]['ct_size']} @ {SIZES[size]['ct_spacing']} mm, "
              f"PET {SIZES[size]['pet_size']} @ {SIZES[size]['pet_spacing']} mm")
        print(f"{'case':>4} {'TRE mean':>8} {'TRE max':>8} {'reg s':>6} {'job s':>6} | {'base mean':>9} "
              f"{'base max':>8} {'base s':>6} | {'slice xy':>8} {'slice |dz|':>10} {'true dz':>8}", flush=True)
        for i in range(args.cases):
            case = thesis_phantom(**SIZES[size], rng=np.random.default_rng(args.seed + i))
            params = PetCtParams(fov_offset_mm=case.fov_offset_mm, thresholds=thresholds)
            inputs = {"fixed": as_input(case.ct, modality="CT"), "moving": as_input(case.pet, modality="PT")}
            with tempfile.TemporaryDirectory(prefix="bench-petct-") as tmp:
                tmp = Path(tmp)
                progress = Progress()
                start = time.perf_counter()
                result = run(inputs, params, progress, tmp / "job")
                job_s = time.perf_counter() - start
                reg_s = progress.stage_seconds["register"]
                ours = point_errors(fixed_mm=case.points_fixed_mm, moving_mm=case.points_moving_mm,
                                    matrix=np.array(result.summary["transform"]["matrix"]))
                if args.no_baseline:
                    base, base_s = {"mean_3d_mm": float("nan"), "max_3d_mm": float("nan")}, float("nan")
                else:
                    bm, base_s = _baseline(case, tmp)
                    base = point_errors(fixed_mm=case.points_fixed_mm, moving_mm=case.points_moving_mm, matrix=bm)
                sl = register(fixed=inputs["fixed"], moving=inputs["moving"],
                              params=params.model_copy(update={"method": "mi-slice"}),
                              progress=lambda stage, fraction: None, workdir=tmp / "slice")
                xy, dz = _slice_errors(case, sl.matrix)
            true_dz = float(np.mean(np.abs((case.points_moving_mm - case.points_fixed_mm)[:, 2]
                                           - case.fov_offset_mm[2])))
            rows.append((ours["mean_3d_mm"], ours["max_3d_mm"], reg_s, job_s, base["mean_3d_mm"],
                         base["max_3d_mm"], base_s, xy, dz))
            print(f"{i:>4} {ours['mean_3d_mm']:8.3f} {ours['max_3d_mm']:8.3f} {reg_s:6.1f} {job_s:6.1f} | "
                  f"{base['mean_3d_mm']:9.3f} {base['max_3d_mm']:8.3f} {base_s:6.1f} | {xy:8.3f} {dz:10.3f} "
                  f"{true_dz:8.3f}", flush=True)
        a = np.array(rows)
        print(f"-- {size}: mi-3d TRE mean of means {a[:, 0].mean():.3f} mm, worst case mean {a[:, 0].max():.3f}, "
              f"worst max {a[:, 1].max():.3f}; cases with mean<=0.25 and max<=0.5: "
              f"{int(np.sum((a[:, 0] <= 0.25) & (a[:, 1] <= 0.5)))}/{len(a)}")
        print(f"-- {size}: register stage {a[:, 2].mean():.1f} s (max {a[:, 2].max():.1f}), whole job "
              f"{a[:, 3].mean():.1f} s (max {a[:, 3].max():.1f})")
        if not args.no_baseline:
            print(f"-- {size}: baseline TRE mean of means {a[:, 4].mean():.3f} mm, worst max {a[:, 5].max():.3f}; "
                  f"time {a[:, 6].mean():.1f} s; ratio ours/baseline: register time {a[:, 2].mean() / a[:, 6].mean():.3f}, "
                  f"TRE mean {a[:, 0].mean() / a[:, 4].mean():.3f}")
        print(f"-- {size}: mi-slice in-plane error on the central slice {a[:, 7].mean():.3f} mm (max {a[:, 7].max():.3f}), "
              f"uncorrected |dz| {a[:, 8].mean():.3f} mm (max {a[:, 8].max():.3f})", flush=True)


if __name__ == "__main__":
    main()
