"""Benchmark of the dsa-mra registration (Table 1 protocol) beside an intensity-based DRR baseline.

Usage: ``python benchmarks/dsa_mra.py [--trees 10] [--starts 20] [--baseline-starts 2]
[--levels 1 2 3 4] [--seed 100] [--json out.json] [--plot fig5.png]``; runs over different seed
ranges (e.g. two processes, ``--seed 100 --trees 5`` and ``--seed 105 --trees 5``) are merged
with ``--report a.json b.json``.

For each random vessel-tree phantom (``tests.phantoms.vessels.vessel_case``: 128×128×96 MRA at
0.8 mm, one 512×512 DSA at 0.3 mm, SID 1000 mm, source–isocentre 750 mm, 8 markers):

- segmentation: the phantom's TRUE vessel voxels (the VesselModel) and the TRUE DSA vessel shadow
  (the DSA mask) — the benchmark measures registration, not segmentation;
- ours: ``registration.register`` (coarse-to-fine HSA on the soft-binary eq. (1) energy, BFGS
  polish) from ``--starts`` Table 1 starts per level (δZ, δθ, δφ, δψ uniform in ± the level's
  range, about the MRA volume centre, no in-plane translation); success = RMS marker
  re-projection distance < 4 mm; time = ``register`` wall time (after segmentation);
- baseline (intensity-based, same process, the first ``--baseline-starts`` of the same starts):
  a conic ray-cast MIP DRR of the whole MRA (numba kernel ``raycast``; rays through every
  second detector pixel, i.e. 256×256, sampled every 0.8 mm = the voxel size), negative NCC
  against the DSA (vessels dark, so NCC with −DSA, DSA 2×2 block-averaged), minimised by
  ``scipy.optimize.minimize(method="Powell")`` over the same six parameters (scaled units:
  1 mm, 1 mm, 10 mm, 1°, 1°, 1°; xtol 0.01, ftol 1e-4);
- numba: the cold compile time of the projection kernels (a fresh process with an empty cache)
  and their load time from the cache (a second fresh process) are measured apart.

Prints per level: success %, mean RMS of successes, mean wall and CPU time per registration,
for both methods, and the time ratios baseline / ours (the machine may be shared: CPU time is
the steadier figure).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from scipy import optimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.phantoms.vessels import true_vessel_model, vessel_case  # noqa: E402
from worker.imaging.carm import rigid_matrix  # noqa: E402
from worker.pipelines.dsa_mra.annealing import AnnealingSettings  # noqa: E402
from worker.pipelines.dsa_mra.energy import block_mean  # noqa: E402
from worker.pipelines.dsa_mra.evaluation import TABLE1_LEVELS, evaluation_plot, perturbation, perturbed_start  # noqa: E402
from worker.pipelines.dsa_mra.metrics import SUCCESS_RMS_MM, marker_report  # noqa: E402
from worker.pipelines.dsa_mra.projection import ray_cast  # noqa: E402
from worker.pipelines.dsa_mra.registration import View, register  # noqa: E402

BASELINE_STRIDE = 2
BASELINE_STEP_MM = 0.8
BASELINE_SCALES = np.array([1.0, 1.0, 10.0, 1.0, 1.0, 1.0])

_KERNEL_WARMUP = """
import time
start = time.perf_counter()
import numpy as np
from tests.phantoms.vessels import small_vessel_case, true_vessel_model
case = small_vessel_case(rng=np.random.default_rng(0))
built = time.perf_counter()
from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.registration import View, register
view = case.views[0]
begin = time.perf_counter()
register(vessel=true_vessel_model(case), views=[View(mask=view.vessel_mask_true, geometry=view.geometry,
         relative_pose=np.eye(4))], initial_transform=view.transform_true,
         settings=AnnealingSettings(trajectories_per_level=1, refine_iterations=1), rng=np.random.default_rng(0))
first = time.perf_counter() - begin
begin = time.perf_counter()
register(vessel=true_vessel_model(case), views=[View(mask=view.vessel_mask_true, geometry=view.geometry,
         relative_pose=np.eye(4))], initial_transform=view.transform_true,
         settings=AnnealingSettings(trajectories_per_level=1, refine_iterations=1), rng=np.random.default_rng(0))
print(first, time.perf_counter() - begin)
"""


def numba_times() -> dict:
    """First-call time of a tiny registration in a fresh process: cold (empty cache), then cached."""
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
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plot", type=Path, default=None)
    parser.add_argument("--report", type=Path, nargs="+", default=None, help="only merge and report saved --json files")
    args = parser.parse_args()
    if args.report is not None:
        report_saved(args.report, args.plot)
        return

    settings = AnnealingSettings()
    print("settings:", json.dumps(asdict(settings)))
    print("segmentation: phantom TRUE vessel voxels (3D) and TRUE DSA vessel shadow (2D); engineer B's segmentation not used")
    kernels = numba_times()
    print(
        "numba (tiny registration in a fresh process): first call with empty cache (compile) "
        f"{kernels['first_call_cold_cache_s']:.2f} s, first call from cache {kernels['first_call_warm_cache_s']:.2f} s, "
        f"second call {kernels['second_call_s']:.3f} s"
    )
    ours = {level: [] for level in args.levels}
    base = {level: [] for level in args.levels}
    points = []
    for tree in range(args.trees):
        rng = np.random.default_rng(args.seed + tree)
        case = vessel_case(rng=rng)
        vessel = true_vessel_model(case)
        points.append(len(vessel.points_mm))
        view = case.views[0]
        views = [View(mask=view.vessel_mask_true, geometry=view.geometry, relative_pose=np.eye(4))]
        gold = view.transform_true

        def rms(transform: np.ndarray, case=case, view=view) -> float:
            return marker_report(
                markers_mm=case.markers_mm, markers_px=[view.markers_px], geometries=[view.geometry], transforms=[transform]
            )["rms_mm"]

        for level in args.levels:
            for start_index in range(args.starts):
                start = perturbed_start(gold_transform=gold, center_mm=case.volume_centre_mm, params=perturbation(level=level, rng=rng))
                cpu = time.process_time()
                result = register(vessel=vessel, views=views, initial_transform=start, settings=settings, rng=rng)
                ours[level].append(
                    {"tree": tree, "rms": rms(result.transform), "initial_rms": rms(start), "seconds": result.seconds,
                     "cpu_seconds": time.process_time() - cpu, "evaluations": result.n_evaluations}
                )
                if start_index < args.baseline_starts:
                    transform, seconds, cpu, drrs = baseline_register(case=case, view=view, start=start)
                    base[level].append(
                        {"tree": tree, "rms": rms(transform), "seconds": seconds, "cpu_seconds": cpu, "evaluations": drrs}
                    )
        done = {lv: summarise([r for r in ours[lv] if r["tree"] == tree]) for lv in args.levels}
        print(
            f"tree {tree}: {len(vessel.points_mm)} vessel voxels, "
            + ", ".join(f"L{lv} {100 * s['success_rate']:.0f}% {s['mean_seconds']:.2f}s" for lv, s in done.items()),
            flush=True,
        )

        if args.json is not None:  # after every tree, so a long run can be stopped and still reported
            args.json.write_text(json.dumps({"settings": asdict(settings), "numba": kernels, "points": points,
                                             "ours": ours, "baseline": base}, indent=1))
    report(ours=ours, base=base, points=points, plot=args.plot)


def report(*, ours: dict, base: dict, points: list[int], plot: Path | None) -> None:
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
    if plot is not None:
        evaluation_plot(
            {"levels": [{"level": lv, "success_rate": summary[lv]["ours"]["success_rate"],
                         "mean_rms_success_mm": summary[lv]["ours"]["mean_rms_success_mm"]} for lv in levels]},
            path=plot,
        )


def report_saved(paths: list[Path], plot: Path | None) -> None:
    """Merge the JSON files of several runs (different ``--seed`` ranges) and print their joint table."""
    ours, base, points = {}, {}, []
    for offset, path in enumerate(paths):
        saved = json.loads(path.read_text())
        points += saved["points"]
        for key, store in (("ours", ours), ("baseline", base)):
            for level, rows in saved[key].items():
                store.setdefault(int(level), []).extend({**r, "tree": (offset, r["tree"])} for r in rows)
    report(ours=ours, base=base, points=points, plot=plot)


if __name__ == "__main__":
    main()
