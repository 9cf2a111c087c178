"""Benchmark of the dsa-mra registration (Table 1 protocol) beside an intensity-based DRR baseline.

Usage: ``python benchmarks/dsa_mra.py [--trees 10] [--starts 20] [--baseline-starts 2]
[--levels 1 2 3 4] [--seed 100] [--segmentation pipeline|true] [--service-jobs 4] [--json out.json]
[--plot fig5.png]``; runs over different seed ranges (e.g. two processes, ``--seed 100 --trees 5`` and ``--seed 105 --trees 5``) are merged
with ``--report a.json b.json``.

For each random vessel-tree phantom (``tests.phantoms.vessels.vessel_case``: 128×128×96 MRA at
0.8 mm, one 512×512 DSA at 0.3 mm, SID 1000 mm, source–isocentre 750 mm, 8 markers):

- segmentation (``--segmentation pipeline``, the default): the job's own chain once per tree
  (``pipeline.segment``: MIP, region growing on the MIP from the phantom's MRA seed and on the DSA
  from its DSA seed, 3D extraction, fuzzy reconstruction; the MIP axis and the pixel size at the
  object taken from the true pose), timed; ``--segmentation true`` uses
  the phantom's TRUE vessel voxels and TRUE DSA shadow instead (registration alone);
- ours: what a job does after segmentation, ``pipeline.register_selections`` (coarse-to-fine HSA
  on the soft-binary eq. (1) energy, BFGS polish, then the selection refinement pass; with true
  segmentation ``registration.register`` alone) from ``--starts`` Table 1 starts per level (δZ,
  δθ, δφ, δψ uniform in ± the level's range, about the MRA volume centre, no in-plane
  translation); success = RMS marker re-projection distance < 4 mm; time = its wall time;
- whole job: ``pipeline.run`` (segmentation, registration, rendering of every artifact and the
  report; markers given) once per tree from the tree's first level-2 start, in this process; and
  ``--service-jobs`` jobs through the real service (``tests.integration.stack.Stack``: API and one
  Celery worker, embedded broker, SQLite) on tree 0 — NIfTI uploads, ``POST /v1/jobs``, the
  job's ``created_at`` → ``finished_at`` (queueing, loading inputs, the pipeline, storing every
  artifact); the first job meets a fresh worker child (numba kernels loaded from the cache);
- baseline (intensity-based, same process, the first ``--baseline-starts`` of the same starts):
  a conic ray-cast MIP DRR of the whole MRA (numba kernel ``raycast``; rays through every
  second detector pixel, i.e. 256×256, sampled every 0.8 mm = the voxel size), negative NCC
  against the DSA (vessels dark, so NCC with −DSA, DSA 2×2 block-averaged), minimised by
  ``scipy.optimize.minimize(method="Powell")`` over the same six parameters (scaled units:
  1 mm, 1 mm, 10 mm, 1°, 1°, 1°; xtol 0.01, ftol 1e-4);
- numba: the cold compile time of every kernel a job uses (a small job in a fresh process with an
  empty cache) and their load time from the cache (a second fresh process) are measured apart.

Prints per level: success %, mean RMS of successes, mean wall and CPU time per registration,
for both methods, and the time ratios baseline / ours (the machine may be shared: CPU time is
the steadier figure; ours runs its energy kernels on all of numba's threads, the baseline on one).

Recorded run (2026-12-13, commit 612ed86, ``--trees 10 --starts 20 --baseline-starts 1``, quiet
2-core machine, load average below 1.9): success 100 / 100 / 100 / 99.5 %, mean RMS of successes
0.400 / 0.398 / 0.414 / 0.401 mm, 0.66–0.70 s wall (1.31–1.38 s CPU) per registration; baseline
60 / 50 / 20 / 0 %, 24.2–26.7 s; ratio 35.1–38.4× wall (17.8–19.5× CPU). Whole job in process
mean 1.37 s (max 1.77 s); through the service 1.65, 1.14, 1.55 s after a first job of 23.5 s that
compiled the kernels into an empty cache; numba 16.2 s cold, 0.63 s from the cache.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, replace
from datetime import datetime
from pathlib import Path

import numpy as np
import SimpleITK as sitk
from scipy import optimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.integration.stack import Stack, wait_final  # noqa: E402
from tests.integration.data import write_nifti  # noqa: E402
from tests.phantoms.pet_ct import as_input  # noqa: E402
from tests.phantoms.vessels import true_vessel_model, vessel_case  # noqa: E402
from worker.imaging.carm import rigid_matrix  # noqa: E402
from worker.pipelines.base import Progress  # noqa: E402
from worker.pipelines.dsa_mra.annealing import AnnealingSettings  # noqa: E402
from worker.pipelines.dsa_mra.energy import block_mean  # noqa: E402
from worker.pipelines.dsa_mra.evaluation import TABLE1_LEVELS, evaluation_plot, perturbation, perturbed_start  # noqa: E402
from worker.pipelines.dsa_mra.metrics import SUCCESS_RMS_MM, marker_report  # noqa: E402
from worker.pipelines.dsa_mra.params import DsaMraParams  # noqa: E402
from worker.pipelines.dsa_mra.pipeline import register_selections, run, segment  # noqa: E402
from worker.pipelines.dsa_mra.projection import ray_cast  # noqa: E402
from worker.pipelines.dsa_mra.registration import View, register  # noqa: E402

BASELINE_STRIDE = 2
BASELINE_STEP_MM = 0.8
BASELINE_SCALES = np.array([1.0, 1.0, 10.0, 1.0, 1.0, 1.0])

_KERNEL_WARMUP = """
import tempfile, time
from pathlib import Path
import numpy as np
from tests.phantoms.vessels import small_vessel_case
from benchmarks.dsa_mra import job_inputs
from worker.pipelines.base import Progress
from worker.pipelines.dsa_mra.pipeline import run
case = small_vessel_case(rng=np.random.default_rng(0))
inputs, params = job_inputs(case, case.views[0].transform_true)
seconds = []
for _ in range(2):
    with tempfile.TemporaryDirectory() as workdir:
        begin = time.perf_counter()
        run(inputs, params, Progress(), Path(workdir))
        seconds.append(time.perf_counter() - begin)
print(*seconds)
"""


def numba_times() -> dict:
    """First-call time of a small job (``pipeline.run``) in a fresh process: cold (empty cache), then cached."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(root))
        runs = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", _KERNEL_WARMUP], env=env, cwd=root, capture_output=True, text=True, check=True)
            runs.append([float(x) for x in out.stdout.split()])
    return {
        "first_call_cold_cache_s": runs[0][0],
        "first_call_warm_cache_s": runs[1][0],
        "second_call_s": runs[1][1],
    }


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    return float(np.sum(a * b) / (np.sqrt(np.sum(a * a) * np.sum(b * b)) + 1e-12))


def baseline_register(*, case, view, start: np.ndarray) -> tuple[np.ndarray, float, float, int]:
    """Intensity baseline: Powell on −NCC(MIP DRR of the MRA, −DSA). Returns (transform, wall s, CPU s, DRRs)."""
    began, cpu = time.perf_counter(), time.process_time()
    target = -block_mean(image=view.dsa, factor=BASELINE_STRIDE)
    centre = (start @ np.r_[case.volume_centre_mm, 1.0])[:3]
    count = [0]

    def cost(y: np.ndarray) -> float:
        count[0] += 1
        transform = rigid_matrix(params=y * BASELINE_SCALES, center=centre) @ start
        _, mip = ray_cast(volume=case.mra, geometry=view.geometry, transform=transform, step_mm=BASELINE_STEP_MM, stride=BASELINE_STRIDE)
        return -_ncc(mip[: target.shape[0], : target.shape[1]], target)

    result = optimize.minimize(cost, np.zeros(6), method="Powell", options={"xtol": 1e-2, "ftol": 1e-4})
    transform = rigid_matrix(params=result.x * BASELINE_SCALES, center=centre) @ start
    return transform, time.perf_counter() - began, time.process_time() - cpu, count[0]


def job_inputs(case, start: np.ndarray, markers: bool = False) -> tuple[dict, DsaMraParams]:
    """Pipeline inputs (the phantom's MRA and view 0's DSA) and params (geometry, start, the phantom's seeds)."""
    view = case.views[0]
    dsa = sitk.GetImageFromArray(view.dsa.astype(np.float32))
    inputs = {"mra": as_input(case.mra, modality="MR"), "dsa": [as_input(dsa, modality="XA", kind="projection")]}
    given = {
        "geometry": [{"source_detector_mm": view.geometry.source_detector_mm, "pixel_spacing_mm": list(view.geometry.pixel_spacing_mm)}],
        "initial_transform": [np.asarray(start).tolist()],
        "mra_seed": case.mra_seed_mm.tolist(),
        "dsa_seed": [case.dsa_seed_px[0].tolist()],
    }
    if markers:
        given["markers"] = {"mra_mm": case.markers_mm.tolist(), "dsa_px": [view.markers_px.tolist()]}
    return inputs, DsaMraParams.model_validate(given)


class Segmented:
    """Registration after the job's own segmentation: ``pipeline.segment`` once, then per start
    ``pipeline.register_selections`` (both passes) as a job runs it."""

    def __init__(self, case) -> None:
        inputs, self.params = job_inputs(case, case.views[0].transform_true)
        begin = time.perf_counter()
        self.segmentation = segment(mra=inputs["mra"], dsa=inputs["dsa"], params=self.params, progress=Progress())
        self.seconds = time.perf_counter() - begin
        self.points = len(self.segmentation.vessel.model.points_mm)

    def __call__(self, start: np.ndarray) -> tuple[np.ndarray, float, int]:
        """(registered transform, wall s, energy evaluations) from ``start``."""
        begin = time.perf_counter()
        views = [replace(self.segmentation.views[0], initial_transform=start)]
        passes, _, _ = register_selections(
            vessel=self.segmentation.vessel, views=views, segments=self.segmentation.segments, params=self.params, progress=Progress()
        )
        return passes[-1].transform, time.perf_counter() - begin, sum(p.n_evaluations for p in passes)


class TrueSegmentation:
    """Registration (``registration.register``) on the phantom's true vessel voxels and DSA shadow."""

    seconds = 0.0

    def __init__(self, case) -> None:
        self.vessel = true_vessel_model(case)
        self.points = len(self.vessel.points_mm)
        self.views = [View(mask=case.views[0].vessel_mask_true, geometry=case.views[0].geometry, relative_pose=np.eye(4))]
        self.rng = np.random.default_rng(0)

    def __call__(self, start: np.ndarray) -> tuple[np.ndarray, float, int]:
        result = register(vessel=self.vessel, views=self.views, initial_transform=start, settings=AnnealingSettings(), rng=self.rng)
        return result.transform, result.seconds, result.n_evaluations


def whole_job(case, start: np.ndarray) -> dict:
    """``pipeline.run`` from ``start`` with markers: total wall seconds, per stage, and the RMS."""
    inputs, params = job_inputs(case, start, markers=True)
    with tempfile.TemporaryDirectory() as workdir:
        begin = time.perf_counter()
        result = run(inputs, params, Progress(), Path(workdir))
        seconds = time.perf_counter() - begin
    report = result.summary["report"]
    return {"seconds": seconds, "stages": report["stage_seconds"], "rms": report["markers"]["rms_mm"]}


def service_jobs(case, starts: list[np.ndarray]) -> list[float]:
    """Seconds from ``created_at`` to ``finished_at`` of one dsa-mra job per start through the real
    service (API + one worker, embedded broker), run one after the other."""
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        stack = Stack(data_dir=root / "data", broker_url="embedded")
        stack.start_api()
        stack.start_worker()
        try:
            with stack.client() as client:
                dsa = sitk.GetImageFromArray(case.views[0].dsa.astype(np.float32))
                ids = []
                for name, image in (("mra", case.mra), ("dsa", dsa)):
                    path = write_nifti(image, root / f"{name}.nii.gz")
                    answer = client.post("/v1/images", files=[("files", (path.name, path.read_bytes(), "application/gzip"))])
                    answer.raise_for_status()
                    ids.append(answer.json()["id"])
                seconds = []
                for start in starts:
                    params = job_inputs(case, start, markers=True)[1].model_dump(mode="json", exclude_none=True)
                    created = client.post("/v1/jobs", json={"pipeline": "dsa-mra", "inputs": {"mra": ids[0], "dsa": [ids[1]]}, "params": params})
                    created.raise_for_status()
                    job = wait_final(client, created.json()["id"], timeout_s=600)
                    if job["status"] != "succeeded":
                        msg = f"service job {job['id']} ended {job['status']}: {job.get('error')}"
                        raise RuntimeError(msg)
                    span = datetime.fromisoformat(job["finished_at"]) - datetime.fromisoformat(job["created_at"])
                    seconds.append(span.total_seconds())
        finally:
            stack.stop()
    return seconds


def summarise(rows: list[dict]) -> dict:
    """Success rate, mean RMS of successes, mean wall/CPU seconds and evaluations of result rows."""
    rms = np.array([r["rms"] for r in rows])
    ok = rms < SUCCESS_RMS_MM
    return {
        "n": len(rows),
        "success_rate": float(ok.mean()) if len(rows) else float("nan"),
        "mean_rms_success_mm": float(rms[ok].mean()) if ok.any() else None,
        "median_rms_mm": float(np.median(rms)) if len(rows) else None,
        "mean_seconds": float(np.mean([r["seconds"] for r in rows])) if rows else float("nan"),
        "mean_cpu_seconds": float(np.mean([r["cpu_seconds"] for r in rows])) if rows else float("nan"),
        "mean_evaluations": float(np.mean([r["evaluations"] for r in rows])) if rows else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trees", type=int, default=10)
    parser.add_argument("--starts", type=int, default=20, help="starts per level per tree (ours)")
    parser.add_argument("--baseline-starts", type=int, default=2, help="starts per level per tree (baseline, a prefix of ours)")
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--segmentation", choices=["pipeline", "true"], default="pipeline")
    parser.add_argument("--service-jobs", type=int, default=4, help="jobs through the real service on tree 0 (0: none)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--report", type=Path, nargs="+", default=None, help="only merge and report saved --json files")
    args = parser.parse_args()
    if args.report is not None:
        report_saved(args.report, args.plot)
        return

    settings = AnnealingSettings()
    print("settings:", json.dumps(asdict(settings)))
    print("segmentation:", "the job's own (pipeline.segment)" if args.segmentation == "pipeline"
          else "phantom TRUE vessel voxels (3D) and TRUE DSA vessel shadow (2D)")
    kernels = numba_times()
    print(
        "numba (a small job in a fresh process): first job with empty cache (compile) "
        f"{kernels['first_call_cold_cache_s']:.2f} s, first job from cache {kernels['first_call_warm_cache_s']:.2f} s, "
        f"second job {kernels['second_call_s']:.3f} s"
    )
    service = []
    if args.service_jobs > 0:
        rng = np.random.default_rng(args.seed)
        case = vessel_case(rng=rng)
        gold = case.views[0].transform_true
        starts = [perturbed_start(gold_transform=gold, center_mm=case.volume_centre_mm, params=perturbation(level=2, rng=rng))
                  for _ in range(args.service_jobs)]
        service = service_jobs(case, starts)
        print("service jobs (created → finished, s): " + ", ".join(f"{x:.2f}" for x in service), flush=True)
    ours = {level: [] for level in args.levels}
    base = {level: [] for level in args.levels}
    points, jobs, segmentation_seconds = [], [], []
    for tree in range(args.trees):
        rng = np.random.default_rng(args.seed + tree)
        case = vessel_case(rng=rng)
        method = Segmented(case) if args.segmentation == "pipeline" else TrueSegmentation(case)
        points.append(method.points)
        segmentation_seconds.append(method.seconds)
        view = case.views[0]
        gold = view.transform_true

        def rms(transform: np.ndarray, case=case, view=view) -> float:
            return marker_report(
                markers_mm=case.markers_mm, markers_px=[view.markers_px], geometries=[view.geometry], transforms=[transform]
            )["rms_mm"]

        for level in args.levels:
            for start_index in range(args.starts):
                start = perturbed_start(gold_transform=gold, center_mm=case.volume_centre_mm, params=perturbation(level=level, rng=rng))
                if level == 2 and start_index == 0:
                    jobs.append({"tree": tree, **whole_job(case, start)})
                cpu = time.process_time()
                transform, seconds, evaluations = method(start)
                ours[level].append(
                    {"tree": tree, "rms": rms(transform), "initial_rms": rms(start), "seconds": seconds,
                     "cpu_seconds": time.process_time() - cpu, "evaluations": evaluations}
                )
                if start_index < args.baseline_starts:
                    transform, seconds, cpu, drrs = baseline_register(case=case, view=view, start=start)
                    base[level].append(
                        {"tree": tree, "rms": rms(transform), "seconds": seconds, "cpu_seconds": cpu, "evaluations": drrs}
                    )
        done = {lv: summarise([r for r in ours[lv] if r["tree"] == tree]) for lv in args.levels}
        print(
            f"tree {tree}: {method.points} vessel voxels (segmentation {method.seconds:.2f} s), "
            + ", ".join(f"L{lv} {100 * s['success_rate']:.0f}% {s['mean_seconds']:.2f}s" for lv, s in done.items()),
            flush=True,
        )

        if args.json is not None:  # after every tree, so a long run can be stopped and still reported
            args.json.write_text(json.dumps({"settings": asdict(settings), "numba": kernels, "points": points, "jobs": jobs, "service": service,
                                             "segmentation_seconds": segmentation_seconds, "ours": ours, "baseline": base}, indent=1))
    report(ours=ours, base=base, points=points, jobs=jobs, segmentation_seconds=segmentation_seconds, plot=args.plot)


def report(*, ours: dict, base: dict, points: list[int], jobs: list[dict], segmentation_seconds: list[float], plot: Path | None) -> None:
    """Print the per-level table (and write the Fig. 5 plot) from result rows keyed by level."""
    levels = sorted(ours)
    trees = len({r["tree"] for rows in ours.values() for r in rows})
    print(f"\n{trees} trees; registrations per level: ours {len(ours[levels[0]])}, baseline {len(base[levels[0]])}")
    print("times: wall s (CPU s) per registration; the ratio is baseline / ours on wall time (CPU ratio in brackets)")
    print("level  range        | ours: success  RMS(succ) mm  s/reg        | baseline: success  RMS(succ) mm  s/reg          | time ratio")
    summary = {}
    for level in levels:
        mine, theirs = summarise(ours[level]), summarise(base[level])
        ratio = theirs["mean_seconds"] / mine["mean_seconds"] if base[level] else float("nan")
        cpu_ratio = theirs["mean_cpu_seconds"] / mine["mean_cpu_seconds"] if base[level] else float("nan")
        summary[level] = {"ours": mine, "baseline": theirs, "time_ratio": ratio, "cpu_time_ratio": cpu_ratio}
        depth, angle = TABLE1_LEVELS[level]

        def fmt(s: dict) -> str:
            mean = "   -  " if s["mean_rms_success_mm"] is None else f"{s['mean_rms_success_mm']:.3f}"
            return f"{100 * s['success_rate']:6.1f}%   {mean:>8}    {s['mean_seconds']:6.2f} ({s['mean_cpu_seconds']:5.2f})"

        print(f"  {level}    ±{depth:3.0f}mm ±{angle:2.0f}° | {fmt(mine)}  | {fmt(theirs)}  | {ratio:6.1f}× ({cpu_ratio:.1f}×)")
    every = [r for level in levels for r in ours[level]]
    print(f"ours overall: {summarise(every)}; vessel voxels per tree: min {min(points)}, max {max(points)}")
    print(f"ours worst RMS: {sorted(r['rms'] for r in every)[-5:]}")
    print(f"segmentation (once per tree): mean {np.mean(segmentation_seconds):.2f} s, max {np.max(segmentation_seconds):.2f} s")
    if jobs:
        seconds = [j["seconds"] for j in jobs]
        stages = {name: np.mean([j["stages"].get(name, 0.0) for j in jobs]) for name in jobs[0]["stages"]}
        print(f"whole job (pipeline.run, one per tree): mean {np.mean(seconds):.2f} s, max {np.max(seconds):.2f} s, "
              f"RMS {np.mean([j['rms'] for j in jobs]):.3f} mm; mean per stage: "
              + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
    if plot is not None:
        evaluation_plot(
            {"levels": [{"level": lv, "success_rate": summary[lv]["ours"]["success_rate"],
                         "mean_rms_success_mm": summary[lv]["ours"]["mean_rms_success_mm"]} for lv in levels]},
            path=plot,
        )


def report_saved(paths: list[Path], plot: Path | None) -> None:
    """Merge the JSON files of several runs (different ``--seed`` ranges) and print their joint table."""
    ours, base, points, jobs, segmentation_seconds = {}, {}, [], [], []
    for offset, path in enumerate(paths):
        saved = json.loads(path.read_text())
        points += saved["points"]
        jobs += saved["jobs"]
        segmentation_seconds += saved["segmentation_seconds"]
        for key, store in (("ours", ours), ("baseline", base)):
            for level, rows in saved[key].items():
                store.setdefault(int(level), []).extend({**r, "tree": (offset, r["tree"])} for r in rows)
    report(ours=ours, base=base, points=points, jobs=jobs, segmentation_seconds=segmentation_seconds, plot=plot)


if __name__ == "__main__":
    main()
