"""Benchmark of the dsa-mra registration on two phantom sets, beside an intensity-based DRR baseline.

Usage: ``python benchmarks/dsa_mra.py [--set clean|realistic|both] [--trees 10] [--starts 20]
[--baseline-starts 2] [--levels 1 2 3 4] [--seed 100] [--segmentation pipeline|true]
[--two-view-cases 8] [--service-jobs 3] [--no-numba] [--json out.json] [--plot fig5.png]``; ``--report a.json
b.json [--json summary.json]`` merges and prints saved runs (e.g. two processes over different
``--seed`` ranges) and writes their summaries (``benchmarks/results/dsa_mra.json``).
One file of about 800 lines on purpose: every protocol (Table 1, two views, service jobs) and its
report share the case loop, the baseline and the JSON that ``--report`` merges.

Sets: ``clean`` is ``tests.phantoms.vessels.vessel_case`` (axis-aligned 0.8 mm MRA, fixed
geometry, exact markers); ``realistic`` is ``tests.phantoms.vessels_realistic.realistic_case``
(oblique anisotropic TOF-like MRA, 12-bit log-subtracted DSA, drawn C-arm geometry, patient
rotation, markers with 0.3 px error). Per set:

- Table 1, one 512² view: segmentation once per tree (``pipeline.segment`` from the true pose,
  or ``--segmentation true``: the phantom's true vessel voxels and DSA shadow), then
  ``pipeline.register_selections`` from ``--starts`` Table 1 starts per level (δZ, δθ, δφ, δψ
  uniform in ± the level's range about the MRA volume centre). Success: marker RMS re-projection
  distance (the given, noisy, marker pixels) < 4 mm. Baseline, same process, the first
  ``--baseline-starts`` starts: Powell on −NCC between a conic ray-cast MIP DRR of the MRA (every
  second pixel, 0.8 mm steps) and the polarity-corrected DSA (2×2 blocks).
- Whole jobs (``pipeline.run``), one view, a level-1 and a level-2 start per tree: time, RMS and,
  when the report has a ``depth_uncertainty_mm`` number, its coverage of the true depth error
  (the registered minus the true position of the MRA volume centre, along view 0's ray through
  its registered position).
- Two views (``pipeline.run``, ``--two-view-cases`` cases): started at the true poses, with each
  view's start off by its own level-1 perturbation and (realistic set) from the positioner
  readouts alone. Per job: RPD RMS (both views), the marker TRE (mean distance of the true
  markers mapped by the registered and by the true transforms, over both views) and the
  triangulation error (mean distance of the markers triangulated from the given pixels with the
  registered projection matrices to their true MRA positions).
- Service: jobs through the real service (``tests.integration.stack.Stack``, API + one Celery
  worker, embedded broker), ``created_at`` → ``finished_at``: the first job on an empty data
  folder (with the install's numba cache, which ``registrar warm-up`` fills first), warm one- and
  two-view jobs, the first job after a worker restart; each first job after ``/readyz`` says the
  worker is warm, and the wait for that reported apart (``service_jobs``).

Times are wall seconds (CPU seconds in brackets); on a shared machine read the ratios.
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

from tests.integration.data import write_nifti
from tests.integration.stack import Stack, wait_final
from tests.phantoms.pet_ct import as_input
from tests.phantoms.vessels import true_vessel_model, vessel_case
from tests.phantoms.vessels_realistic import realistic_case
from worker.imaging.carm import projection_matrix, rigid_matrix
from worker.kernels import default_cache_dir
from worker.pipelines.base import Progress
from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.energy import block_mean
from worker.pipelines.dsa_mra.evaluation import TABLE1_LEVELS, evaluation_plot, perturbation, perturbed_start
from worker.pipelines.dsa_mra.metrics import SUCCESS_RMS_MM, marker_report
from worker.pipelines.dsa_mra.navigation import triangulate
from worker.pipelines.dsa_mra.params import DsaMraParams
from worker.pipelines.dsa_mra.pipeline import register_selections, run, segment
from worker.pipelines.dsa_mra.projection import ray_cast
from worker.pipelines.dsa_mra.registration import View, register
from worker.pipelines.errors import PipelineError

SETS = ("clean", "realistic")
TWO_VIEW_SEED_OFFSET = 1000  # two-view cases use seeds seed + 1000 + i, apart from the Table 1 trees
TARGET_MIN_RUNS = 50  # below this many registrations per level one failure is more than the 2 % the target allows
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
inputs, params = job_inputs(case, [case.views[0].transform_true])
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
            out = subprocess.run(
                [sys.executable, "-c", _KERNEL_WARMUP], env=env, cwd=root, capture_output=True, text=True, check=True
            )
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
    """Intensity baseline: Powell on −NCC(MIP DRR of the MRA, vessel-positive DSA). Returns (transform, wall s, CPU s, DRRs)."""
    began, cpu = time.perf_counter(), time.process_time()
    sign = -1.0 if case.polarity == "dark" else 1.0
    target = sign * block_mean(image=view.dsa.astype(np.float64), factor=BASELINE_STRIDE)
    centre = (start @ np.r_[case.volume_centre_mm, 1.0])[:3]
    count = [0]

    def cost(y: np.ndarray) -> float:
        count[0] += 1
        transform = rigid_matrix(params=y * BASELINE_SCALES, center=centre) @ start
        _, mip = ray_cast(
            volume=case.mra,
            geometry=view.geometry,
            transform=transform,
            step_mm=BASELINE_STEP_MM,
            stride=BASELINE_STRIDE,
        )
        return -_ncc(mip[: target.shape[0], : target.shape[1]], target)

    result = optimize.minimize(cost, np.zeros(6), method="Powell", options={"xtol": 1e-2, "ftol": 1e-4})
    transform = rigid_matrix(params=result.x * BASELINE_SCALES, center=centre) @ start
    return transform, time.perf_counter() - began, time.process_time() - cpu, count[0]


def make_case(kind: str, seed: int, n_views: int):
    """(case, rng) of phantom set ``kind`` from ``seed``; the rng continues for the starts."""
    rng = np.random.default_rng(seed)
    case = vessel_case(rng=rng, n_views=n_views) if kind == "clean" else realistic_case(rng=rng, n_views=n_views)
    return case, rng


def level_start(case, view: int, level: int, rng: np.random.Generator) -> np.ndarray:
    """A Table 1 start of ``view`` at ``level`` about the MRA volume centre."""
    gold = case.views[view].transform_true
    return perturbed_start(
        gold_transform=gold, center_mm=case.volume_centre_mm, params=perturbation(level=level, rng=rng)
    )


def job_params(case, starts: list[np.ndarray], markers: bool = False) -> DsaMraParams:
    """Params of a job on the first ``len(starts)`` views: geometry, starts, the phantom's seeds and polarity."""
    views = case.views[: len(starts)]
    given = {
        "geometry": [
            {
                "source_detector_mm": v.geometry.source_detector_mm,
                "pixel_spacing_mm": list(v.geometry.pixel_spacing_mm),
                "principal_point_px": list(v.geometry.principal_point_px),
            }
            for v in views
        ],
        "initial_transform": [np.asarray(s).tolist() for s in starts],
        "mra_seed": case.mra_seed_mm.tolist(),
        "dsa_seed": [case.dsa_seed_px[k].tolist() for k in range(len(views))],
        "dsa_polarity": case.polarity,
    }
    if markers:
        given["markers"] = {"mra_mm": case.markers_mm.tolist(), "dsa_px": [v.markers_px.tolist() for v in views]}
    return DsaMraParams.model_validate(given)


def dsa_image(view) -> sitk.Image:
    return sitk.GetImageFromArray(view.dsa.astype(np.float32))


def job_inputs(case, starts: list[np.ndarray], markers: bool = False) -> tuple[dict, DsaMraParams]:
    """Pipeline inputs (the MRA and the first ``len(starts)`` DSA views) and :func:`job_params`."""
    dsa = [as_input(dsa_image(v), modality="XA", kind="projection") for v in case.views[: len(starts)]]
    return {"mra": as_input(case.mra, modality="MR"), "dsa": dsa}, job_params(case, starts, markers)


def _search(passes) -> dict:
    """Per registration pass: its attempts (1 + restarts) and final smooth energy."""
    return {"attempts": [p.attempts for p in passes], "energy": [round(p.smooth_energy, 5) for p in passes]}


class Segmented:
    """Registration after the job's own segmentation: ``pipeline.segment`` once (view 0, from its
    true pose), then per start ``pipeline.register_selections`` (both passes) as a job runs it."""

    def __init__(self, case) -> None:
        inputs, self.params = job_inputs(case, [case.views[0].transform_true])
        begin = time.perf_counter()
        self.segmentation = segment(mra=inputs["mra"], dsa=inputs["dsa"], params=self.params, progress=Progress())
        self.seconds = time.perf_counter() - begin
        self.points = len(self.segmentation.vessel.model.points_mm)

    def __call__(self, start: np.ndarray) -> tuple[np.ndarray, float, int, dict]:
        """(registered transform, wall s, energy evaluations, the attempts and final smooth energy of
        each pass) from ``start``."""
        begin = time.perf_counter()
        views = [replace(self.segmentation.views[0], initial_transform=start)]
        passes, _, _ = register_selections(
            vessel=self.segmentation.vessel,
            views=views,
            segments=self.segmentation.segments,
            params=self.params,
            progress=Progress(),
        )
        return passes[-1].transform, time.perf_counter() - begin, sum(p.n_evaluations for p in passes), _search(passes)


class TrueSegmentation:
    """Registration (``registration.register``) on the phantom's true vessel voxels and DSA shadow."""

    seconds = 0.0

    def __init__(self, case) -> None:
        self.vessel = true_vessel_model(case)
        self.points = len(self.vessel.points_mm)
        self.views = [
            View(mask=case.views[0].vessel_mask_true, geometry=case.views[0].geometry, relative_pose=np.eye(4))
        ]
        self.rng = np.random.default_rng(0)

    def __call__(self, start: np.ndarray) -> tuple[np.ndarray, float, int, dict]:
        result = register(
            vessel=self.vessel, views=self.views, initial_transform=start, settings=AnnealingSettings(), rng=self.rng
        )
        return result.transform, result.seconds, result.n_evaluations, _search([result])


def rms_mm(case, transforms: list[np.ndarray]) -> float:
    """RMS marker re-projection distance (mm) over the first ``len(transforms)`` views, given marker pixels."""
    views = case.views[: len(transforms)]
    return marker_report(
        markers_mm=case.markers_mm,
        markers_px=[v.markers_px for v in views],
        geometries=[v.geometry for v in views],
        transforms=transforms,
    )["rms_mm"]


def find_number(report, key: str) -> float | None:
    """The first number stored under ``key`` anywhere in the nested ``report`` (None if absent)."""
    if isinstance(report, dict):
        if isinstance(report.get(key), (int, float)):
            return float(report[key])
        values = report.values()
    elif isinstance(report, list):
        values = report
    else:
        return None
    for value in values:
        found = find_number(value, key)
        if found is not None:
            return found
    return None


def whole_job(case, starts: list[np.ndarray]) -> dict:
    """``pipeline.run`` on ``len(starts)`` views with markers: wall seconds, per stage, the registered
    transforms, RMS, marker TRE, triangulation error (two views), depth error and uncertainty (view 0)."""
    inputs, params = job_inputs(case, starts, markers=True)
    with tempfile.TemporaryDirectory() as workdir:
        begin = time.perf_counter()
        try:
            result = run(inputs, params, Progress(), Path(workdir))
        except PipelineError as error:  # a job that stops with a problem is a failed registration here
            return {
                "seconds": time.perf_counter() - begin,
                "error": f"{type(error).__name__}: {error}",
                "rms": float("inf"),
            }
        seconds = time.perf_counter() - begin
    report = result.summary["report"]
    transforms = [np.asarray(v["transform"]) for v in result.summary["views"]]
    views = case.views[: len(starts)]
    centre = np.r_[case.volume_centre_mm, 1.0]
    ray = (transforms[0] @ centre)[:3] / np.linalg.norm((transforms[0] @ centre)[:3])
    row = {
        "seconds": seconds,
        "stages": report["stage_seconds"],
        "rms": rms_mm(case, transforms),
        "initial_rms": rms_mm(case, starts),
        "depth_error_mm": float(ray @ ((transforms[0] - views[0].transform_true) @ centre)[:3]),
        "depth_uncertainty_mm": find_number(report, "depth_uncertainty_mm"),
        "pose_error_mm": float(
            np.mean(
                [
                    np.linalg.norm(
                        (np.c_[case.markers_mm, np.ones(len(case.markers_mm))] @ (t - v.transform_true).T)[:, :3],
                        axis=1,
                    ).mean()
                    for t, v in zip(transforms, views, strict=True)
                ]
            )
        ),
    }
    if len(views) >= 2:
        projections = [
            projection_matrix(geometry=v.geometry, transform=t) for v, t in zip(views, transforms, strict=True)
        ]
        points = [
            triangulate(projections=projections, pixels=np.array([v.markers_px[i] for v in views]))
            for i in range(len(case.markers_mm))
        ]
        row["marker_3d_error_mm"] = float(np.mean(np.linalg.norm(np.array(points) - case.markers_mm, axis=1)))
        mutual = report["registration"]["mutual_geometry"]
        # each view's own depth interval: of the per-view refinement after the joint stage, or of the
        # view's own registration when the per-view result is used
        own = mutual["per_view_depth"] if mutual["used"] == "per-view" else report["registration"]["view_corrections"]
        if own:
            row["view_depth_errors_mm"], row["view_depth_covered"] = view_depth_coverage(own, transforms, views)
        row["mutual_geometry"] = mutual["used"]
    return row


def view_depth_coverage(corrections: list[dict], transforms: list[np.ndarray], views) -> tuple[list[float], list[bool]]:
    """Per view: the true depth error (mm along the view's own ray through its registered vessel centre,
    from the registered to the true position of that MRA point) and whether the view's own
    ``depth_interval_mm`` (the report's ``view_corrections`` or ``mutual_geometry.per_view_depth``, each
    with the ``params`` that moved ``center_mm``) covers it."""
    errors, covered = [], []
    for correction, transform, view in zip(corrections, transforms, views, strict=True):
        moved = np.asarray(correction["center_mm"]) + np.asarray(correction["params"][:3])
        truth = (view.transform_true @ np.linalg.inv(transform) @ np.r_[moved, 1.0])[:3]
        errors.append(float(moved @ (truth - moved) / np.linalg.norm(moved)))
        behind, ahead = correction["depth_interval_mm"]
        covered.append(bool(behind <= errors[-1] <= ahead))
    return errors, covered


def service_jobs(case, *, jobs: int, one_view_start: np.ndarray, two_view_starts: list[np.ndarray]) -> dict:
    """dsa-mra jobs through the real service (API + one worker, embedded broker), one after the other, as a
    deployment sees them: the first one-view job on an empty data folder, ``jobs`` warm one-view and ``jobs``
    two-view jobs, and the first one-view job after the worker is killed and started again. Like an
    orchestrator, every job after a worker start waits for ``/readyz`` (a warm worker: kernels loaded).

    Returns seconds per label: ``created_at`` → ``finished_at`` per job; ``install_warm_up`` (``registrar
    warm-up`` on the install's numba cache, what ``make`` runs; a compile only when the kernels changed);
    ``ready_wait_empty_data`` and ``ready_wait_after_restart`` (worker start → ``/readyz`` ok, polled every
    0.1 s against the API's 1 s answer cache); and per job ``queued`` (created → started), ``outside_stages``
    (started → finished minus the pipeline's stages: loading inputs, storing artifacts, the job's rows) and
    its ``stages`` (the report's ``stage_seconds``).
    """
    plan = [("first_job_empty_data", [one_view_start])] + [("one_view", [one_view_start])] * jobs
    plan += [("two_view", two_view_starts)] * jobs + [("restart", None), ("after_worker_restart", [one_view_start])]
    times: dict[str, list] = {label: [] for label, starts in plan if starts is not None}
    times |= {"ready_wait_empty_data": [], "ready_wait_after_restart": [], "detail": []}
    begin = time.perf_counter()
    subprocess.run([sys.executable, "-m", "service.cli", "warm-up"], check=True)
    times["install_warm_up"] = [time.perf_counter() - begin]
    with tempfile.TemporaryDirectory() as root:
        root = Path(root)
        stack = Stack(
            data_dir=root / "data",
            broker_url="embedded",
            numba_cache_dir=Path(os.environ.get("NUMBA_CACHE_DIR") or default_cache_dir()),  # the install's
            extra_env={"REGISTRAR_READY_NEEDS_WORKER": "1"},  # as `registrar serve` with its worker
        )
        stack.start_api()
        worker = stack.start_worker()
        times["ready_wait_empty_data"].append(stack.wait_ready())
        try:
            with stack.client() as client:
                ids = []
                for name, image in [("mra", case.mra)] + [
                    (f"dsa{k}", dsa_image(v)) for k, v in enumerate(case.views[:2])
                ]:
                    path = write_nifti(image, root / f"{name}.nii.gz")
                    answer = client.post(
                        "/v1/images", files=[("files", (path.name, path.read_bytes(), "application/gzip"))]
                    )
                    answer.raise_for_status()
                    ids.append(answer.json()["id"])
                for label, starts in plan:
                    if starts is None:
                        stack.kill_worker(worker)
                        worker = stack.start_worker()
                        times["ready_wait_after_restart"].append(stack.wait_ready())
                        continue
                    params = job_params(case, starts, markers=True).model_dump(mode="json", exclude_none=True)
                    inputs = {"mra": ids[0], "dsa": ids[1 : 1 + len(starts)]}
                    created = client.post("/v1/jobs", json={"pipeline": "dsa-mra", "inputs": inputs, "params": params})
                    created.raise_for_status()
                    job = wait_final(client, created.json()["id"], timeout_s=900)
                    if job["status"] != "succeeded":
                        msg = f"service job {job['id']} ended {job['status']}: {job.get('error')}"
                        raise RuntimeError(msg)
                    at = {k: datetime.fromisoformat(job[f"{k}_at"]) for k in ("created", "started", "finished")}
                    stages = job["result"]["report"]["stage_seconds"]
                    times[label].append((at["finished"] - at["created"]).total_seconds())
                    times["detail"].append(
                        {
                            "label": label,
                            "queued": (at["started"] - at["created"]).total_seconds(),
                            "outside_stages": (at["finished"] - at["started"]).total_seconds() - sum(stages.values()),
                            "stages": stages,
                        }
                    )
        finally:
            stack.stop()
    return times


def service_summary(times: dict) -> str:
    """Mean seconds per service label and the cold/warm ratios of the first jobs to the warm one-view mean."""
    mean = {k: float(np.mean(v)) for k, v in times.items() if k != "detail" and v}
    lines = [", ".join(f"{k} {v:.2f} s" for k, v in mean.items())]
    warm = mean.get("one_view")
    if warm:
        lines.append(
            "ratios to warm one-view: "
            + ", ".join(
                f"{k} {mean[k] / warm:.2f}×"
                for k in ("first_job_empty_data", "after_worker_restart", "two_view")
                if k in mean
            )
        )
    for row in times.get("detail", []):
        stages = ", ".join(f"{k} {v:.2f}" for k, v in row["stages"].items())
        lines.append(
            f"  {row['label']}: queued {row['queued']:.2f} s, outside stages {row['outside_stages']:.2f} s, {stages}"
        )
    return "\n".join(lines)


def summarise(rows: list[dict]) -> dict:
    """Success rate, mean RMS of successes, mean wall/CPU seconds and evaluations of result rows."""
    rms = np.array([r["rms"] for r in rows])
    ok = rms < SUCCESS_RMS_MM
    mean = lambda key: float(np.mean([r[key] for r in rows])) if rows and key in rows[0] else float("nan")  # noqa: E731
    return {
        "n": len(rows),
        "success_rate": float(ok.mean()) if len(rows) else float("nan"),
        "mean_rms_success_mm": float(rms[ok].mean()) if ok.any() else None,
        "median_rms_mm": float(np.median(rms)) if len(rows) else None,
        "mean_seconds": mean("seconds"),
        "mean_cpu_seconds": mean("cpu_seconds"),
        "mean_evaluations": mean("evaluations"),
    }


def table1(kind: str, args, result: dict, save) -> None:
    """Table 1 rows of ``args.trees`` one-view cases of set ``kind`` (ours and baseline) and two whole
    jobs per tree, into ``result``; ``save()`` after every tree."""
    ours = {level: [] for level in args.levels}
    base = {level: [] for level in args.levels}
    points, jobs, segmentation_seconds = [], [], []
    result.update(
        {"ours": ours, "baseline": base, "points": points, "jobs": jobs, "segmentation_seconds": segmentation_seconds}
    )
    for tree in range(args.trees):
        case, rng = make_case(kind, args.seed + tree, 1)
        method = Segmented(case) if args.segmentation == "pipeline" else TrueSegmentation(case)
        points.append(method.points)
        segmentation_seconds.append(method.seconds)
        for level in args.levels:
            for start_index in range(args.starts):
                start = level_start(case, 0, level, rng)
                if level in (1, 2) and start_index == 0:
                    jobs.append({"tree": tree, "level": level, **whole_job(case, [start])})
                cpu = time.process_time()
                transform, seconds, evaluations, search = method(start)
                ours[level].append(
                    {
                        "tree": tree,
                        "rms": rms_mm(case, [transform]),
                        "initial_rms": rms_mm(case, [start]),
                        "seconds": seconds,
                        "cpu_seconds": time.process_time() - cpu,
                        "evaluations": evaluations,
                        **search,
                    }
                )
                if start_index < args.baseline_starts:
                    transform, seconds, cpu, drrs = baseline_register(case=case, view=case.views[0], start=start)
                    base[level].append(
                        {
                            "tree": tree,
                            "rms": rms_mm(case, [transform]),
                            "seconds": seconds,
                            "cpu_seconds": cpu,
                            "evaluations": drrs,
                        }
                    )
        done = {lv: summarise([r for r in ours[lv] if r["tree"] == tree]) for lv in args.levels}
        print(
            f"{kind} tree {tree}: {method.points} vessel voxels (segmentation {method.seconds:.2f} s), "
            + ", ".join(f"L{lv} {100 * s['success_rate']:.0f}% {s['mean_seconds']:.2f}s" for lv, s in done.items()),
            flush=True,
        )
        save()


def two_views(kind: str, args) -> list[dict]:
    """Two-view whole jobs: per case from the true poses, from independent level-1 starts and (realistic
    set) from the positioner readouts alone (isocentre at the MRA centre, patient rotation unknown)."""
    rows = []
    for index in range(args.two_view_cases):
        case, rng = make_case(kind, args.seed + TWO_VIEW_SEED_OFFSET + index, 2)
        plan = [
            ("truth", [v.transform_true for v in case.views]),
            ("level1_each", [level_start(case, k, 1, rng) for k in range(2)]),
        ]
        if kind == "realistic":
            plan.append(("positioner", [v.start_transform for v in case.views]))
        for label, chosen in plan:
            rows.append({"case": index, "start": label, **whole_job(case, chosen)})
            print(f"{kind} two-view case {index} from {label}: " + fmt_job(rows[-1]), flush=True)
    return rows


def fmt_job(row: dict) -> str:
    if "error" in row:
        return f"FAILED {row['error']}"
    extra = f", triangulation error {row['marker_3d_error_mm']:.2f} mm" if "marker_3d_error_mm" in row else ""
    if "view_depth_errors_mm" in row:
        extra += ", view depth errors " + " ".join(
            f"{e:+.1f}{'' if c else ' (not covered)'}"
            for e, c in zip(row["view_depth_errors_mm"], row["view_depth_covered"], strict=True)
        )
        extra += " mm"
    return f"RMS {row['initial_rms']:.2f} → {row['rms']:.3f} mm, marker TRE {row['pose_error_mm']:.2f} mm{extra}, {row['seconds']:.2f} s"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", choices=[*SETS, "both"], default="both")
    parser.add_argument("--trees", type=int, default=10)
    parser.add_argument("--starts", type=int, default=20, help="starts per level per tree (ours)")
    parser.add_argument(
        "--baseline-starts", type=int, default=2, help="starts per level per tree (baseline, a prefix of ours)"
    )
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--segmentation", choices=["pipeline", "true"], default="pipeline")
    parser.add_argument("--two-view-cases", type=int, default=8)
    parser.add_argument(
        "--service-jobs", type=int, default=3, help="warm jobs per kind through the real service (0: no service run)"
    )
    parser.add_argument(
        "--numba", action=argparse.BooleanOptionalAction, default=True, help="time the numba kernels' compile"
    )
    parser.add_argument(
        "--json", type=Path, default=None, help="the run's rows (with --report: the merged summaries) as JSON"
    )
    parser.add_argument("--plot", type=Path, default=None, help="Fig. 5 plot of the last set's Table 1")
    parser.add_argument("--report", type=Path, nargs="+", default=None, help="only merge and report saved --json files")
    args = parser.parse_args()
    if args.report is not None:
        report_saved(args.report, args.plot, args.json)
        return

    settings = AnnealingSettings()
    print("settings:", json.dumps(asdict(settings)))
    print(
        "segmentation:",
        "the job's own (pipeline.segment)"
        if args.segmentation == "pipeline"
        else "phantom TRUE vessel voxels (3D) and TRUE DSA vessel shadow (2D)",
    )
    kernels = numba_times() if args.numba else {}
    if kernels:
        print(
            "numba (a small job in a fresh process): first job with empty cache (compile) "
            f"{kernels['first_call_cold_cache_s']:.2f} s, first job from cache {kernels['first_call_warm_cache_s']:.2f} s, "
            f"second job {kernels['second_call_s']:.3f} s",
            flush=True,
        )
    saved = {
        "settings": asdict(settings),
        "numba": kernels,
        "args": {k: str(v) for k, v in vars(args).items()},
        "load_average": {"start": os.getloadavg()[0]},
        "sets": {},
    }
    kinds = SETS if args.set == "both" else (args.set,)

    def save() -> None:
        saved["load_average"]["end"] = os.getloadavg()[0]
        if args.json is not None:  # after every stage, so a long run can be stopped and still reported
            args.json.write_text(json.dumps(saved, indent=1))

    for kind in kinds:
        result = saved["sets"][kind] = {"service": {}}
        if args.service_jobs > 0:
            case, rng = make_case(kind, args.seed, 2)
            result["service"] = service_jobs(
                case,
                jobs=args.service_jobs,
                one_view_start=level_start(case, 0, 2, rng),
                two_view_starts=[level_start(case, k, 1, rng) for k in range(2)],
            )
            print(f"{kind} service jobs (created → finished, s), load {os.getloadavg()[0]:.1f}:", flush=True)
            print(service_summary(result["service"]), flush=True)
            save()
        table1(kind, args, result, save)
        result["two_view"] = two_views(kind, args)
        save()
    for kind in kinds:
        report(kind, saved["sets"][kind], plot=args.plot)


def fmt_rate(rows: list[dict]) -> str:
    s = summarise(rows)
    mean = "   -  " if s["mean_rms_success_mm"] is None else f"{s['mean_rms_success_mm']:.3f}"
    return f"{100 * s['success_rate']:6.1f}%   {mean:>8}    {s['mean_seconds']:6.2f} ({s['mean_cpu_seconds']:5.2f})"


def one_view_summary(result: dict) -> dict:
    """One set's one-view figures: Table 1 per level (ours, baseline, their time ratio), per tree the
    successes per level, the failed registrations, and the whole jobs with their depth coverage."""
    ours, base = ({int(k): v for k, v in result[key].items()} for key in ("ours", "baseline"))
    levels = sorted(ours) if result["points"] else []
    table = {}
    for level in levels:
        mine, theirs = summarise(ours[level]), summarise(base[level])
        # the time ratio pairs the baseline's rows with ours on the same trees of the same run (process)
        baseline_trees = {(r.get("run"), r["tree"]) for r in base[level]}
        paired = summarise([r for r in ours[level] if (r.get("run"), r["tree"]) in baseline_trees])
        table[level] = {
            "range": list(TABLE1_LEVELS[level]),
            "ours": mine,
            "baseline": theirs,
            "ours_paired": paired,
            "time_ratio": theirs["mean_seconds"] / paired["mean_seconds"] if base[level] else None,
            "cpu_ratio": theirs["mean_cpu_seconds"] / paired["mean_cpu_seconds"] if base[level] else None,
        }
    every = [{**r, "level": level} for level in levels for r in ours[level]]
    trees = sorted({str(r["tree"]) for r in every})
    summary = {
        "table1": table,
        "trees": len(trees),
        "per_tree": {
            tree: {
                level: [sum(r["rms"] < SUCCESS_RMS_MM for r in rows), len(rows)]
                for level in levels
                for rows in [[r for r in ours[level] if str(r["tree"]) == tree]]
            }
            for tree in trees
        },
        "failures": [
            {k: r[k] for k in ("tree", "level", "rms", "initial_rms", "attempts", "energy") if k in r}
            for r in every
            if r["rms"] >= SUCCESS_RMS_MM
        ],
        "attempts_mean": float(np.mean([sum(r["attempts"]) for r in every]))
        if every and "attempts" in every[0]
        else None,
        "vessel_voxels": [min(result["points"]), max(result["points"])] if result["points"] else [],
        "segmentation_mean_s": float(np.mean(result["segmentation_seconds"])) if result["points"] else None,
    }
    jobs = [j for j in result["jobs"] if "error" not in j]
    if result["jobs"]:
        known = [j for j in jobs if j["depth_uncertainty_mm"] is not None]
        summary["jobs"] = {
            "n": len(result["jobs"]),
            "ran": len(jobs),
            "success": sum(j["rms"] < SUCCESS_RMS_MM for j in result["jobs"]),
            "mean_rms_mm": float(np.mean([j["rms"] for j in jobs])) if jobs else None,
            "mean_seconds": float(np.mean([j["seconds"] for j in jobs])) if jobs else None,
            "max_seconds": float(np.max([j["seconds"] for j in jobs])) if jobs else None,
            "stages_s": {k: float(np.mean([j["stages"].get(k, 0.0) for j in jobs])) for k in jobs[0]["stages"]}
            if jobs
            else {},
            "depth_known": len(known),
            "depth_covered": sum(abs(j["depth_error_mm"]) <= j["depth_uncertainty_mm"] for j in known),
            "depth_error_mean_mm": float(np.mean([abs(j["depth_error_mm"]) for j in jobs])) if jobs else None,
            "depth_uncertainty_mean_mm": float(np.mean([j["depth_uncertainty_mm"] for j in known])) if known else None,
        }
    return summary


def report(kind: str, result: dict, plot: Path | None) -> dict:
    """Print one set's tables: Table 1 with the baseline, whole jobs and depth coverage, two views,
    service; returns :func:`one_view_summary` with the targets."""
    print(f"\n=== {kind} set")
    ours, base = ({int(k): v for k, v in result[key].items()} for key in ("ours", "baseline"))
    summary = one_view_summary(result)
    levels = sorted(summary["table1"])
    if levels:
        print(
            f"{summary['trees']} trees, one view; registrations per level: ours {len(ours[levels[0]])}, baseline {len(base[levels[0]])}"
        )
        print(
            "level  range        | ours: success  RMS(succ) mm  s/reg        | baseline: success  RMS(succ) mm  s/reg          | time ratio"
        )
        for level in levels:
            row = summary["table1"][level]
            depth, angle = row["range"]
            ratios = "   n/a" if row["time_ratio"] is None else f"{row['time_ratio']:6.1f}× ({row['cpu_ratio']:.1f}×)"
            print(
                f"  {level}    ±{depth:3.0f}mm ±{angle:2.0f}° | {fmt_rate(ours[level])}  | {fmt_rate(base[level])}  | {ratios}"
            )
        every = [r for level in levels for r in ours[level]]
        print(
            f"ours worst RMS (mm): {[round(x, 2) for x in sorted(r['rms'] for r in every)[-5:]]}; "
            f"vessel voxels per tree {summary['vessel_voxels'][0]}–{summary['vessel_voxels'][1]}; "
            f"segmentation mean {summary['segmentation_mean_s']:.2f} s; attempts per registration (both passes) "
            f"mean {summary['attempts_mean']}"
        )
        for failure in summary["failures"]:
            print(f"   failed: {failure}")
    jobs = summary.get("jobs")
    if jobs and jobs["ran"]:
        print(
            f"whole job, one view (pipeline.run, level 1 and 2 starts): {jobs['ran']}/{jobs['n']} ran, "
            f"mean {jobs['mean_seconds']:.2f} s, max {jobs['max_seconds']:.2f} s, "
            f"success {100 * jobs['success'] / jobs['n']:.0f} %, mean RMS {jobs['mean_rms_mm']:.3f} mm; per stage "
            + ", ".join(f"{k} {v:.2f}" for k, v in jobs["stages_s"].items())
        )
        if jobs["depth_known"]:
            print(
                f"depth uncertainty coverage (view 0 ray): {100 * jobs['depth_covered'] / jobs['depth_known']:.0f} % "
                f"of {jobs['depth_known']} jobs; |depth error| mean {jobs['depth_error_mean_mm']:.2f} mm, "
                f"uncertainty mean {jobs['depth_uncertainty_mean_mm']:.2f} mm"
            )
        else:
            print(
                "depth uncertainty coverage: n/a (the report has no depth_uncertainty_mm); "
                f"|depth error| mean {jobs['depth_error_mean_mm']:.2f} mm"
            )
    for label in ("truth", "level1_each", "positioner"):
        rows = [r for r in result.get("two_view", []) if r["start"] == label]
        if not rows:
            continue
        ran = [r for r in rows if "error" not in r]
        ok = [r for r in rows if r["rms"] < SUCCESS_RMS_MM]
        print(
            f"two views from {label}: success {len(ok)}/{len(rows)}, RPD RMS ≤ 0.5 mm {sum(r['rms'] <= 0.5 for r in rows)}/{len(rows)}"
            + (
                f", RMS mean {np.mean([r['rms'] for r in ran]):.3f} max {np.max([r['rms'] for r in ran]):.3f} mm, "
                f"marker TRE mean {np.mean([r['pose_error_mm'] for r in ran]):.2f} max "
                f"{np.max([r['pose_error_mm'] for r in ran]):.2f} mm, triangulation error mean "
                f"{np.mean([r['marker_3d_error_mm'] for r in ran]):.2f} mm, {np.mean([r['seconds'] for r in ran]):.2f} s/job, "
                f"each view's own depth interval covers its depth error {sum(sum(r.get('view_depth_covered', [])) for r in ran)}/"
                f"{sum(len(r.get('view_depth_covered', [])) for r in ran)}"
                if ran
                else ""
            )
        )
        for r in rows:
            if r["rms"] >= SUCCESS_RMS_MM or "error" in r:
                print(f"   case {r['case']}: " + fmt_job(r))
    service = result.get("service") or {}
    if any(service.values()):
        print("service (created → finished, s):", service_summary(service))
    if kind == "realistic":
        summary["targets"] = targets(result)
        for line in summary["targets"]:
            print(line)
    if plot is not None and levels:
        evaluation_plot(
            {
                "levels": [
                    {
                        "level": lv,
                        "success_rate": summary["table1"][lv]["ours"]["success_rate"],
                        "mean_rms_success_mm": summary["table1"][lv]["ours"]["mean_rms_success_mm"],
                    }
                    for lv in levels
                ]
            },
            path=plot,
        )
    return summary


def targets(result: dict) -> list[str]:
    """The issue's targets on the realistic set, each ``met`` or ``MISSED`` with the measured value."""
    checks = []
    for level, rows in sorted((int(k), v) for k, v in result["ours"].items() if v):
        s = summarise(rows)
        mean = s["mean_rms_success_mm"]
        checks.append(
            (
                f"one view L{level}: success ≥ 98 %, mean RMS of successes ≤ 0.5 mm",
                f"{100 * s['success_rate']:.1f} % of {s['n']}, {mean if mean is None else round(mean, 3)} mm"
                + ("" if s["n"] >= TARGET_MIN_RUNS else f" (not shown: fewer than {TARGET_MIN_RUNS} runs)"),
                s["success_rate"] >= 0.98 and mean is not None and mean <= 0.5 and s["n"] >= TARGET_MIN_RUNS,
            )
        )
    rows = [r for r in result.get("two_view", []) if r["start"] == "level1_each"]
    if rows:
        worst = max(r["rms"] for r in rows)
        tre = [r.get("pose_error_mm", float("inf")) for r in rows]
        checks.append(
            (
                "two views, level-1 starts per view: every RPD RMS ≤ 0.5 mm, mean marker TRE ≤ 1.5 mm",
                f"worst RMS {worst:.3f} mm, mean marker TRE {np.mean(tre):.2f} mm",
                worst <= 0.5 and np.mean(tre) <= 1.5,
            )
        )
        error = np.mean([r.get("marker_3d_error_mm", float("inf")) for r in rows])
        checks.append(
            ("the same with the triangulation error for the TRE", f"{error:.2f} mm", worst <= 0.5 and error <= 1.5)
        )
    known = [j for j in result["jobs"] if j.get("depth_uncertainty_mm") is not None]
    covered = np.mean([abs(j["depth_error_mm"]) <= j["depth_uncertainty_mm"] for j in known]) if known else None
    if result["jobs"]:
        checks.append(
            (
                "one view: depth uncertainty covers the depth error in ≥ 90 % of jobs",
                "n/a" if covered is None else f"{100 * covered:.0f} %",
                covered is not None and covered >= 0.9,
            )
        )
    service = result.get("service") or {}
    for label, limit in (("one_view", 3.0), ("two_view", 5.0)):
        if service.get(label):
            warm = float(np.median(service[label]))
            checks.append(
                (f"service warm {label.replace('_', '-')} job ≤ {limit:.0f} s", f"{warm:.2f} s", warm <= limit)
            )
    if service.get("one_view"):
        cold = max(service[k][0] for k in ("first_job_empty_data", "after_worker_restart") if service.get(k))
        warm = float(np.median(service["one_view"]))
        checks.append(("service cold job ≤ 2× warm", f"{cold / warm:.1f}×", cold <= 2.0 * warm))
    return [f"target {'met   ' if ok else 'MISSED'} {name}: {value}" for name, value, ok in checks]


def report_saved(paths: list[Path], plot: Path | None, out: Path | None) -> None:
    """Merge the JSON files of several runs (different ``--seed`` ranges), print their joint tables and,
    with ``out``, write the summaries there (a few KB: ``benchmarks/results/dsa_mra.json``, what
    ``readme_tables.py --dsa-mra`` renders)."""
    merged: dict[str, dict] = {}
    runs = [json.loads(path.read_text()) for path in paths]
    for number, saved_run in enumerate(runs):
        seed = int(saved_run["args"]["seed"])  # trees and cases are named by the rng seed of their phantom
        for kind, result in saved_run["sets"].items():
            into = merged.setdefault(
                kind,
                {
                    "ours": {},
                    "baseline": {},
                    "points": [],
                    "jobs": [],
                    "segmentation_seconds": [],
                    "two_view": [],
                    "service": {},
                },
            )
            for key in ("ours", "baseline"):
                for level, rows in result.get(key, {}).items():
                    kept = into[key].setdefault(int(level), [])
                    # a start of a tree that an earlier file ran already (the same first draw) counts once
                    seen = {(r["tree"], round(r["initial_rms"], 9)) for r in kept if "initial_rms" in r}
                    kept += [
                        {**r, "tree": seed + r["tree"], "run": number}
                        for r in rows
                        if (seed + r["tree"], round(r.get("initial_rms", float("nan")), 9)) not in seen
                    ]
            for key in ("points", "segmentation_seconds"):
                into[key] += result.get(key, [])
            ran = {(r["tree"], round(r.get("initial_rms", float("nan")), 9)) for r in into["jobs"]}
            into["jobs"] += [
                {**r, "tree": seed + r["tree"]}
                for r in result.get("jobs", [])
                if (seed + r["tree"], round(r.get("initial_rms", float("nan")), 9)) not in ran
            ]
            into["two_view"] += [
                {**r, "case": seed + TWO_VIEW_SEED_OFFSET + r["case"]} for r in result.get("two_view", [])
            ]
            for label, seconds in (result.get("service") or {}).items():
                into["service"].setdefault(label, []).extend(seconds)
    summaries = {kind: report(kind, result, plot) for kind, result in merged.items()}
    if out is not None:
        saved = {
            "merged_from": [{"args": r["args"], "load_average": r.get("load_average")} for r in runs],
            "settings": runs[0]["settings"],
            "sets": summaries,
        }
        out.write_text(json.dumps(saved, indent=1, default=float))
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
