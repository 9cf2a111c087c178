"""Benchmark of the pet-ct MI methods on phantom 2: accuracy vs truth and time beside elastix's default.

Usage: ``python benchmarks/pet_ct.py [--cases 20] [--size half full] [--seed 1000] [--thresholds fixed|auto]``

For each random case (rotation ≤ 5° per axis, translation ≤ 4 mm per axis, FOV z offset ≤ 10 mm
given as ``fov_offset_mm``; 8 validation points inside chamber C2):

- ``mi-3d`` (the thesis method: masks only) and ``mi-3d`` with ``refine: "intensity"``: TRE
  mean/max (3D, mm, CT frame, via ``metrics.point_errors``) and the registration-stage time
  (``mutual_information.register``: pre-alignment to registration, artifacts included);
- baseline: ``sitk.GetDefaultParameterMap("rigid")`` on the RAW intensities (CT vs PET at their
  native grids), in the same process and on the same case, started from the same FOV offset (the
  PET origin is shifted by −offset) — its TRE and time. Its result-image interpolator is set to
  nearest neighbour, as ours is, because elastix resamples a result image we discard;
- ``mi-slice``: in-plane error (mean √(dx²+dy²)) on points of the central CT slice and the mean |dz|
  it cannot correct (the case's residual z misalignment);
- the whole job (``pipeline.run``: register, resample, fuse, dicom, report) on the first ``--jobs``
  cases, its inputs the case written as CT and PT DICOM series and read back as an upload is
  (``worker.imaging.ingest.ingest``), with its per-stage seconds.

Prints one row per case, then a summary per size with the ratios ours / baseline. Settings used
are printed first (``MiSettings`` defaults of ``worker.pipelines.pet_ct.mutual_information``).

Recorded run (``--cases 20``, quiet machine, thresholds 18/20, default ``MiSettings``: working
grid 0.5 mm; linear ``mi-3d`` passes on the box of both objects plus 5 mm; first a mask pre-pass
over the whole box, shrink (2,) × 100 iterations × 2000 samples (300 iterations on the slice for
mi-slice); then masks only: pyramid shrink (2, 1), 150 + 150 iterations, 5000 random coordinates
within the 1.5 mm band — or the refine: 100 iterations × 2000 samples within 1.5 mm of the CT
object; 32 bins, B-spline order 1, 10 000-sample exact gradient):

==========================  =====================  =========================  ==================
size, seeds / method        TRE mean of means (mm) worst case mean / max      time mean (s)
==========================  =====================  =========================  ==================
half 1000–  mi-3d (masks)   0.120                  0.198 / 0.312 (20/20 ok)   1.4 (0.47× base)
half 1000–  mi-3d + refine  0.036                  0.080 / 0.099 (20/20 ok)   0.7 (0.222× base)
half 1000–  elastix default 0.043                  0.065 / 0.091              3.1
half 2000–  mi-3d (masks)   0.131                  0.346 / 0.520 (19/20 ok)   1.5 (0.47× base)
half 2000–  mi-3d + refine  0.039                  0.084 / 0.101 (20/20 ok)   0.7 (0.213× base)
half 2000–  elastix default 0.048                  0.098 / 0.116              3.2
full 1000–  mi-3d (masks)   0.127                  0.244 / 0.355 (20/20 ok)   1.5 (0.080× base)
full 1000–  mi-3d + refine  0.039                  0.083 / 0.088 (20/20 ok)   0.7 (0.038× base)
full 1000–  elastix default 0.052                  0.103 / 0.120              18.7
==========================  =====================  =========================  ==================

The half-size ratio of the same code was 0.208× in an earlier run (before the whole-box
pre-pass, which did not change the default's time in a same-process comparison). mi-slice:
in-plane error on the central slice 0.219 mm (half, max 0.315) / 0.224 mm (full, max 0.404); the
z error it leaves is the case's own residual z shift (mean 2.0 mm, max 3.9 mm). Whole job (default
params, DICOM inputs): half 1.7 s (max 1.9, 2 cases), full 5.2 s (max 5.9, 3 cases) — at full size
register 0.6–0.7 s, resample 2.0–2.5 s (the numba B-spline kernel onto 108 M voxels and
``pet_on_ct.nii``), fuse 0.8–0.9 s, dicom 1.1–1.7 s, report < 0.1 s.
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

from pydicom.uid import generate_uid  # noqa: E402

from tests.phantoms.pet_ct import SIZES, as_input, thesis_phantom, write_dicom_series  # noqa: E402
from worker.imaging.elastix import run_elastix, transform_map_to_matrix  # noqa: E402
from worker.imaging.ingest import ingest  # noqa: E402
from worker.pipelines.base import PipelineInput, Progress  # noqa: E402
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


def _dicom_inputs(case, directory: Path) -> dict[str, PipelineInput]:
    """The case's CT and PET written as DICOM series and ingested as the service ingests an upload."""
    study = generate_uid()
    inputs = {}
    for role, image, modality in (("fixed", case.ct, "CT"), ("moving", case.pet, "PT")):
        files = write_dicom_series(image, directory / modality, modality=modality, study_uid=study,
                                   frame_uid=generate_uid())
        upload = ingest(files, workdir=directory / f"{modality}-ingest")
        inputs[role] = PipelineInput(image=upload.image, meta=upload.meta, dicom_files=upload.dicom_files)
    return inputs


def _register(case, inputs, params, workdir: Path) -> tuple[dict, float, object]:
    start = time.perf_counter()
    reg = register(fixed=inputs["fixed"], moving=inputs["moving"], params=params,
                   progress=lambda stage, fraction: None, workdir=workdir)
    seconds = time.perf_counter() - start
    errors = point_errors(fixed_mm=case.points_fixed_mm, moving_mm=case.points_moving_mm, matrix=reg.matrix)
    return errors, seconds, reg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--size", nargs="+", default=["half", "full"], choices=sorted(SIZES))
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--thresholds", choices=["fixed", "auto"], default="fixed")
    ap.add_argument("--jobs", type=int, default=3, help="run the whole job (pipeline.run) on the first N cases")
    args = ap.parse_args()
    thresholds = "auto" if args.thresholds == "auto" else {"ct": 18, "pet": 20}
    print("settings:", asdict(MiSettings()), "thresholds:", thresholds, flush=True)
    for size in args.size:
        rows, jobs = [], []
        print(f"\n== size {size}: CT {SIZES[size]['ct_size']} @ {SIZES[size]['ct_spacing']} mm, "
              f"PET {SIZES[size]['pet_size']} @ {SIZES[size]['pet_spacing']} mm")
        print(f"{'case':>4} | {'mi-3d mean':>10} {'max':>6} {'s':>5} | {'+refine mean':>12} {'max':>6} {'s':>5} | "
              f"{'base mean':>9} {'max':>6} {'s':>5} | {'slice xy':>8} {'|dz|':>6} | job s", flush=True)
        for i in range(args.cases):
            case = thesis_phantom(**SIZES[size], rng=np.random.default_rng(args.seed + i))
            params = PetCtParams(fov_offset_mm=case.fov_offset_mm, thresholds=thresholds, refine="none")
            inputs = {"fixed": as_input(case.ct, modality="CT"), "moving": as_input(case.pet, modality="PT")}
            with tempfile.TemporaryDirectory(prefix="bench-petct-") as tmp:
                tmp = Path(tmp)
                ours, ours_s, _ = _register(case, inputs, params, tmp / "mi3d")
                refined, refined_s, _ = _register(case, inputs, params.model_copy(update={"refine": "intensity"}),
                                                  tmp / "refine")
                _, _, sl = _register(case, inputs, params.model_copy(update={"method": "mi-slice"}), tmp / "slice")
                xy, dz = _slice_errors(case, sl.matrix)
                bm, base_s = _baseline(case, tmp)
                base = point_errors(fixed_mm=case.points_fixed_mm, moving_mm=case.points_moving_mm, matrix=bm)
                job = ""
                if i < args.jobs:
                    dicom_inputs = _dicom_inputs(case, tmp / "dicom")
                    progress = Progress()
                    start = time.perf_counter()
                    run(dicom_inputs, params.model_copy(update={"refine": "intensity"}), progress, tmp / "job")
                    jobs.append((time.perf_counter() - start, dict(progress.stage_seconds)))
                    job = f"{jobs[-1][0]:.1f} " + str({k: round(v, 1) for k, v in jobs[-1][1].items()})
            rows.append((ours["mean_3d_mm"], ours["max_3d_mm"], ours_s, refined["mean_3d_mm"], refined["max_3d_mm"],
                         refined_s, base["mean_3d_mm"], base["max_3d_mm"], base_s, xy, dz))
            print(f"{i:>4} | {ours['mean_3d_mm']:10.3f} {ours['max_3d_mm']:6.3f} {ours_s:5.1f} | "
                  f"{refined['mean_3d_mm']:12.3f} {refined['max_3d_mm']:6.3f} {refined_s:5.1f} | "
                  f"{base['mean_3d_mm']:9.3f} {base['max_3d_mm']:6.3f} {base_s:5.1f} | {xy:8.3f} {dz:6.3f} | {job}",
                  flush=True)
        a = np.array(rows)
        for name, col in (("mi-3d (thesis, masks only)", 0), ("mi-3d + refine: intensity", 3), ("baseline", 6)):
            ok = int(np.sum((a[:, col] <= 0.25) & (a[:, col + 1] <= 0.5)))
            print(f"-- {size} {name}: TRE mean of means {a[:, col].mean():.3f} mm, worst case mean "
                  f"{a[:, col].max():.3f}, worst max {a[:, col + 1].max():.3f}; cases meeting mean<=0.25 & "
                  f"max<=0.5: {ok}/{len(a)}; time mean {a[:, col + 2].mean():.1f} s (max {a[:, col + 2].max():.1f}); "
                  f"ratio to baseline: time {a[:, col + 2].mean() / a[:, 8].mean():.3f}, TRE {a[:, col].mean() / a[:, 6].mean():.3f}")
        print(f"-- {size} mi-slice: in-plane error on the central slice {a[:, 9].mean():.3f} mm (max {a[:, 9].max():.3f}), "
              f"uncorrected |dz| {a[:, 10].mean():.3f} mm (max {a[:, 10].max():.3f})")
        if jobs:
            print(f"-- {size} whole job (default params, {len(jobs)} cases): mean {np.mean([j[0] for j in jobs]):.1f} s, "
                  f"max {max(j[0] for j in jobs):.1f} s", flush=True)


if __name__ == "__main__":
    main()
