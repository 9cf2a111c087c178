"""Benchmark of the pet-ct MI methods on both phantom sets, each case beside elastix's default rigid map.

Usage: ``python benchmarks/pet_ct.py [--set clean|realistic|both] [--cases 20] [--size half]
[--seed 1000] [--thresholds fixed|auto] [--jobs 3] [--no-anatomy] [--json out.json]``;
``--report a.json b.json`` merges saved runs (e.g. two seed ranges) into the realistic target summary.

- baseline, on every case, in this process: ``sitk.GetDefaultParameterMap("rigid")`` on the RAW
  intensities (CT vs PET at their native grids), started from the case's ``fov_offset_mm`` (the
  PET origin shifted by −offset), result-image interpolator nearest neighbour (the result image
  is discarded, as ours is); its TRE and elastix wall time;
- clean set (``tests.phantoms.pet_ct``, the thesis phantom, 3 % Gaussian PET noise): ``mi-3d``
  masks only and with ``refine: "intensity"`` (``mutual_information.register``), ``mi-slice``,
  and the whole job (``pipeline.run`` on DICOM series read back as an upload is) on the first
  ``--jobs`` cases;
- realistic set (``tests.phantoms.pet_ct_realistic``: Poisson PET, partial-volume CT with a
  table, bed offset 60–160 mm, stored orientations drawn per case): the job's default
  (``pipeline.register`` with only ``fov_offset_mm`` set — the call a job makes; time = that
  call, the registration stage) and ``mi-slice``; the summary marks the issue's targets met or
  missed and names the cases where ours loses to the baseline; plus the real-anatomy pair
  (``tests.phantoms.pet_ct_anatomy``, needs the ``bench`` extra) as an extra row.

TRE: 3D distance at the case's object points (``metrics.point_errors``, CT frame, mm); mi-slice:
mean in-plane error on the points moved to the central CT slice, and the |dz| it cannot correct.
Recorded figures: benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import SimpleITK as sitk

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pydicom.uid import generate_uid

from tests.phantoms.pet_ct import SIZES, as_input, thesis_phantom, write_dicom_series
from tests.phantoms.pet_ct_realistic import REALISTIC_SIZES, realistic_phantom
from worker.imaging.elastix import run_elastix, transform_map_to_matrix
from worker.imaging.ingest import ingest
from worker.pipelines.base import PipelineInput, Progress
from worker.pipelines.errors import PipelineError
from worker.pipelines.pet_ct import pipeline
from worker.pipelines.pet_ct.metrics import point_errors
from worker.pipelines.pet_ct.mutual_information import MiSettings, register
from worker.pipelines.pet_ct.params import PetCtParams

#: The issue's targets on the realistic set (mm; time as a ratio to the baseline's).
TARGETS = {
    "per_case_margin_mm": 0.01,
    "mean_mm": 0.25,
    "worst_point_mm": 0.5,
    "time_ratio": 0.25,
    "slice_in_plane_mm": 0.3,
}


def _baseline(case, workdir: Path) -> tuple[np.ndarray, float]:
    """elastix's default rigid map on raw intensities; returns (matrix, seconds)."""
    offset = np.asarray(case.fov_offset_mm)
    moving = sitk.Image(case.pet)
    moving.SetOrigin(tuple(float(v) for v in np.asarray(case.pet.GetOrigin()) - offset))
    pmap = {k: tuple(v) for k, v in sitk.GetDefaultParameterMap("rigid").items()}
    pmap["ResampleInterpolator"] = ("FinalNearestNeighborInterpolator",)
    start = time.perf_counter()
    out = run_elastix(
        fixed=sitk.Cast(case.ct, sitk.sitkFloat32),
        moving=moving,
        parameter_maps=[pmap],
        output_dir=workdir / "baseline",
    )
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
        files = write_dicom_series(
            image, directory / modality, modality=modality, study_uid=study, frame_uid=generate_uid()
        )
        upload = ingest(files, workdir=directory / f"{modality}-ingest")
        inputs[role] = PipelineInput(image=upload.image, meta=upload.meta, dicom_files=upload.dicom_files)
    return inputs


def _errors(case, matrix: np.ndarray) -> dict[str, float]:
    e = point_errors(fixed_mm=case.points_fixed_mm, moving_mm=case.points_moving_mm, matrix=matrix)
    return {"mean_mm": e["mean_3d_mm"], "max_mm": e["max_3d_mm"]}


def _timed(call, **kwargs) -> tuple[Any, float]:
    start = time.perf_counter()
    out = call(**kwargs)
    return out, time.perf_counter() - start


def _inputs(case) -> dict[str, PipelineInput]:
    return {"fixed": as_input(case.ct, modality="CT"), "moving": as_input(case.pet, modality="PT")}


def _job_register(inputs, params: PetCtParams, workdir: Path) -> tuple[np.ndarray | None, float, str | None]:
    """``pipeline.register`` as a job calls it: (matrix or None, seconds, the PipelineError's detail or None)."""
    start = time.perf_counter()
    try:
        reg = pipeline.register(**inputs, params=params, progress=Progress(), workdir=workdir)
    except PipelineError as error:
        return None, time.perf_counter() - start, f"{error.code}: {error.detail}"[:300]
    return reg.matrix, time.perf_counter() - start, None


def _compare(case, tmp: Path) -> dict[str, Any]:
    """One case of the realistic protocol: the job's default mi-3d, mi-slice and the baseline.

    A registration that fails (PipelineError) has ``error`` and no TRE; it counts as a loss.
    """
    inputs, params = _inputs(case), PetCtParams(fov_offset_mm=case.fov_offset_mm)
    matrix, ours_s, error = _job_register(inputs, params, tmp / "mi3d")
    ours = {**(_errors(case, matrix) if error is None else {"error": error}), "seconds": ours_s}
    matrix, _, error = _job_register(inputs, params.model_copy(update={"method": "mi-slice"}), tmp / "slice")
    if error is None:
        xy, dz = _slice_errors(case, matrix)
        sl = {"in_plane_mm": xy, "abs_dz_mm": dz}
    else:
        sl = {"error": error}
    bm, base_s = _baseline(case, tmp)
    return {
        "ours": ours,
        "baseline": {**_errors(case, bm), "seconds": base_s},
        "slice": sl,
        "time_ratio": ours_s / base_s,
    }


def _lost(r: dict[str, Any]) -> bool:
    return "error" in r["ours"] or r["ours"]["mean_mm"] > r["baseline"]["mean_mm"] + TARGETS["per_case_margin_mm"]


def _row_text(label: str, r: dict[str, Any]) -> str:
    o, b, sl = r["ours"], r["baseline"], r["slice"]
    ours = (
        f"{o['mean_mm']:9.3f} {o['max_mm']:6.3f}" if "error" not in o else f"{'FAILED':>16}"
    ) + f" {o['seconds']:5.1f}"
    delta = f"{o['mean_mm'] - b['mean_mm']:+7.3f}" if "error" not in o else f"{'':7}"
    slice_ = f"{sl['in_plane_mm']:8.3f} {sl['abs_dz_mm']:6.2f}" if "error" not in sl else f"{'FAILED':>15}"
    failures = "".join(
        f"\n{'':>10}   {name} failed: {part['error']}"
        for name, part in (("mi-3d", o), ("mi-slice", sl))
        if "error" in part
    )
    return (
        f"{label:>10} | {ours} | {b['mean_mm']:9.3f} {b['max_mm']:6.3f} {b['seconds']:5.1f} | "
        f"{r['time_ratio']:5.2f} {delta}{' LOSES' if _lost(r) else '':6} | {slice_}{failures}"
    )


def realistic_set(size: str, cases: int, seed: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Rows and the target summary of ``cases`` realistic cases (seeds ``seed``, ``seed + 1``, …)."""
    g = REALISTIC_SIZES[size]
    print(
        f"\n== realistic set, size {size}: CT {g['ct_size']} @ {g['ct_spacing']} mm, "
        f"PET {g['pet_size']} @ {g['pet_spacing']} mm"
    )
    print(
        f"{'case':>10} | {'ours mean':>9} {'max':>6} {'s':>5} | {'base mean':>9} {'max':>6} {'s':>5} | "
        f"{'t/base':>5} {'Δmean':>7}{'':6} | {'slice xy':>8} {'|dz|':>6} | orientation CT/PET",
        flush=True,
    )
    rows = []
    for i in range(cases):
        case = realistic_phantom(**g, rng=np.random.default_rng(seed + i))
        with tempfile.TemporaryDirectory(prefix="bench-petct-") as tmp:
            r = _compare(case, Path(tmp))
        d = case.drawn
        r.update(seed=seed + i, drawn=d)
        rows.append(r)
        flips = "/".join("RAS" if d[k] else "LPS" for k in ("ct_flipped", "pet_flipped"))
        print(
            f"{_row_text(str(seed + i), r)} | {flips} bg {d['background_counts']:.0f} counts, hot "
            f"{d['activity']['A2']:.1f}/{d['activity']['B2']:.1f}x, CT noise {d['ct_noise_hu']:.0f} HU",
            flush=True,
        )
    return rows, summarise(rows) if rows else {}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's targets over the realistic rows, each with its value and whether it is met (a failure misses)."""
    nan = float("nan")
    failed = [r["seed"] for r in rows if "error" in r["ours"]]
    ours = np.array([r["ours"].get("mean_mm", nan) for r in rows])
    base = np.array([r["baseline"]["mean_mm"] for r in rows])
    losing = [r["seed"] for r in rows if _lost(r)]
    worst = max(r["ours"].get("max_mm", nan) for r in rows) if not failed else nan
    ratio = sum(r["ours"]["seconds"] for r in rows) / sum(r["baseline"]["seconds"] for r in rows)
    in_plane = np.array([r["slice"].get("in_plane_mm", nan) for r in rows])
    return {
        "cases": len(rows),
        "failed_seeds": failed,
        "per_case": {"value": f"{len(rows) - len(losing)}/{len(rows)}", "losing_seeds": losing, "met": not losing},
        "mean_mm": {
            "value": float(ours.mean()),
            "baseline": float(base.mean()),
            "met": bool(ours.mean() <= TARGETS["mean_mm"]),
        },
        "worst_point_mm": {
            "value": worst,
            "baseline": max(r["baseline"]["max_mm"] for r in rows),
            "met": bool(worst <= TARGETS["worst_point_mm"]),
        },
        "time_ratio": {
            "value": ratio,
            "ours_mean_s": float(np.mean([r["ours"]["seconds"] for r in rows])),
            "baseline_mean_s": float(np.mean([r["baseline"]["seconds"] for r in rows])),
            "met": bool(ratio <= TARGETS["time_ratio"]),
        },
        "slice_in_plane_mm": {
            "value": float(in_plane.mean()),
            "max": float(in_plane.max()),
            "met": bool(in_plane.mean() <= TARGETS["slice_in_plane_mm"]),
        },
    }


def print_summary(size: str, s: dict[str, Any]) -> None:
    mark = {True: "met", False: "MISSED"}
    print(
        f"-- realistic {size}, {s['cases']} cases; targets:"
        + (f" (ours FAILED on seeds {s['failed_seeds']})" if s["failed_seeds"] else "")
    )
    p = s["per_case"]
    print(
        f"   per case ours <= baseline + {TARGETS['per_case_margin_mm']} mm: {p['value']} [{mark[p['met']]}]"
        + (f"; loses on seeds {p['losing_seeds']}" if p["losing_seeds"] else "")
    )
    m, w, t, sl = s["mean_mm"], s["worst_point_mm"], s["time_ratio"], s["slice_in_plane_mm"]
    print(
        f"   mean TRE over cases {m['value']:.3f} mm (baseline {m['baseline']:.3f}) <= {TARGETS['mean_mm']}: "
        f"[{mark[m['met']]}]"
    )
    print(
        f"   worst point {w['value']:.3f} mm (baseline {w['baseline']:.3f}) <= {TARGETS['worst_point_mm']}: "
        f"[{mark[w['met']]}]"
    )
    print(
        f"   registration time {t['ours_mean_s']:.2f} s vs baseline {t['baseline_mean_s']:.2f} s, ratio "
        f"{t['value']:.3f} <= {TARGETS['time_ratio']}: [{mark[t['met']]}]"
    )
    print(
        f"   mi-slice in-plane {sl['value']:.3f} mm (max {sl['max']:.3f}) <= {TARGETS['slice_in_plane_mm']}: "
        f"[{mark[sl['met']]}]",
        flush=True,
    )


def anatomy_row() -> dict[str, Any] | None:
    """The real-anatomy pair's row, or None (with a note) when its template is not installed."""
    try:
        from tests.phantoms.pet_ct_anatomy import anatomy_case
    except ImportError as error:
        print(f"-- real-anatomy pair skipped: {error}")
        return None
    case = anatomy_case(rng=np.random.default_rng(0))
    with tempfile.TemporaryDirectory(prefix="bench-petct-") as tmp:
        r = _compare(case, Path(tmp))
    r.update(seed=0, drawn=case.drawn)
    print(
        f"\n== real-anatomy pair: CT {case.ct.GetSize()} @ {np.round(case.ct.GetSpacing(), 3)} mm, "
        f"PET {case.pet.GetSize()} @ {np.round(case.pet.GetSpacing(), 3)} mm ({case.drawn['source']})"
    )
    print(_row_text("anatomy", r), flush=True)
    return r


def clean_set(size: str, args: argparse.Namespace, thresholds: Any) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The clean protocol on ``args.cases`` thesis phantoms: masks only, + refine, mi-slice, baseline, whole job."""
    print(
        f"\n== clean set, size {size}: CT {SIZES[size]['ct_size']} @ {SIZES[size]['ct_spacing']} mm, "
        f"PET {SIZES[size]['pet_size']} @ {SIZES[size]['pet_spacing']} mm"
    )
    print(
        f"{'case':>4} | {'mi-3d mean':>10} {'max':>6} {'s':>5} | {'+refine mean':>12} {'max':>6} {'s':>5} | "
        f"{'base mean':>9} {'max':>6} {'s':>5} | {'slice xy':>8} {'|dz|':>6} | job s",
        flush=True,
    )
    rows = []
    for i in range(args.cases):
        case = thesis_phantom(**SIZES[size], rng=np.random.default_rng(args.seed + i))
        params = PetCtParams(fov_offset_mm=case.fov_offset_mm, thresholds=thresholds, refine="none")
        inputs, silent = _inputs(case), (lambda stage, fraction: None)
        with tempfile.TemporaryDirectory(prefix="bench-petct-") as tmp:
            tmp = Path(tmp)
            row: dict[str, Any] = {"seed": args.seed + i}
            matrices = {}
            for name, update in (("masks", {}), ("refine", {"refine": "intensity"}), ("slice", {"method": "mi-slice"})):
                reg, seconds = _timed(
                    register, **inputs, params=params.model_copy(update=update), progress=silent, workdir=tmp / name
                )
                row[name] = {**_errors(case, reg.matrix), "seconds": seconds}
                matrices[name] = reg.matrix
            xy, dz = _slice_errors(case, matrices["slice"])
            row["slice"].update(in_plane_mm=xy, abs_dz_mm=dz)
            bm, base_s = _baseline(case, tmp)
            row["baseline"] = {**_errors(case, bm), "seconds": base_s}
            job = ""
            if i < args.jobs:
                progress = Progress()
                _, job_s = _timed(
                    pipeline.run,
                    inputs=_dicom_inputs(case, tmp / "dicom"),
                    params=params.model_copy(update={"refine": "intensity"}),
                    progress=progress,
                    workdir=tmp / "job",
                )
                row["job"] = {"seconds": job_s, "stages": dict(progress.stage_seconds)}
                job = f"{job_s:.1f} " + str({k: round(v, 1) for k, v in progress.stage_seconds.items()})
        rows.append(row)
        cols = " | ".join(
            f"{row[k]['mean_mm']:{w}.3f} {row[k]['max_mm']:6.3f} {row[k]['seconds']:5.1f}"
            for k, w in (("masks", 10), ("refine", 12), ("baseline", 9))
        )
        print(f"{i:>4} | {cols} | {xy:8.3f} {dz:6.3f} | {job}", flush=True)
    summary: dict[str, Any] = {}
    base_s = np.mean([r["baseline"]["seconds"] for r in rows])
    base_mean = np.mean([r["baseline"]["mean_mm"] for r in rows])
    for key, name in (
        ("masks", "mi-3d (thesis, masks only)"),
        ("refine", "mi-3d + refine: intensity"),
        ("baseline", "baseline"),
    ):
        means = np.array([r[key]["mean_mm"] for r in rows])
        maxes = np.array([r[key]["max_mm"] for r in rows])
        secs = np.array([r[key]["seconds"] for r in rows])
        ok = int(np.sum((means <= 0.25) & (maxes <= 0.5)))
        summary[key] = {
            "mean_mm": float(means.mean()),
            "worst_case_mean_mm": float(means.max()),
            "worst_point_mm": float(maxes.max()),
            "cases_ok": ok,
            "seconds": float(secs.mean()),
            "time_ratio": float(secs.mean() / base_s),
            "tre_ratio": float(means.mean() / base_mean),
        }
        print(
            f"-- clean {size} {name}: TRE mean of means {means.mean():.3f} mm, worst case mean {means.max():.3f}, "
            f"worst max {maxes.max():.3f}; cases meeting mean<=0.25 & max<=0.5: {ok}/{len(rows)}; time mean "
            f"{secs.mean():.1f} s (max {secs.max():.1f}); ratio to baseline: time {secs.mean() / base_s:.3f}, "
            f"TRE {means.mean() / base_mean:.3f}"
        )
    xy = np.array([r["slice"]["in_plane_mm"] for r in rows])
    dz = np.array([r["slice"]["abs_dz_mm"] for r in rows])
    summary["slice"] = {
        "in_plane_mm": float(xy.mean()),
        "in_plane_max_mm": float(xy.max()),
        "abs_dz_mm": float(dz.mean()),
    }
    print(
        f"-- clean {size} mi-slice: in-plane error on the central slice {xy.mean():.3f} mm (max {xy.max():.3f}), "
        f"uncorrected |dz| {dz.mean():.3f} mm (max {dz.max():.3f})"
    )
    jobs = [r["job"]["seconds"] for r in rows if "job" in r]
    if jobs:
        summary["job_seconds"] = {"mean": float(np.mean(jobs)), "max": float(max(jobs)), "cases": len(jobs)}
        print(
            f"-- clean {size} whole job (default params, {len(jobs)} cases): mean {np.mean(jobs):.1f} s, "
            f"max {max(jobs):.1f} s",
            flush=True,
        )
    return rows, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", choices=["clean", "realistic", "both"], default="both")
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--size", nargs="+", default=["half"], choices=sorted(SIZES))
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--thresholds", choices=["fixed", "auto"], default="fixed", help="clean set's mask thresholds")
    ap.add_argument(
        "--jobs", type=int, default=3, help="clean set: run the whole job (pipeline.run) on the first N cases"
    )
    ap.add_argument("--no-anatomy", action="store_true", help="skip the real-anatomy pair")
    ap.add_argument("--json", type=Path, default=None, help="write per-case rows and summaries here")
    ap.add_argument(
        "--report",
        type=Path,
        nargs="+",
        default=None,
        help="only merge saved --json files (e.g. two seed ranges) and print the realistic summaries",
    )
    args = ap.parse_args()
    if args.report:
        runs = [json.loads(path.read_text()) for path in args.report]
        merged: dict[str, list[dict[str, Any]]] = {}
        for run in runs:
            for size, part in run["realistic"].items():
                merged.setdefault(size, []).extend(part["rows"])
        report = {**runs[0], "realistic": {}, "merged_from": [str(path) for path in args.report]}
        for run in runs[1:]:  # the clean set and the anatomy pair: from the first run that has them
            report["clean"] = report.get("clean") or run.get("clean", {})
            report["anatomy"] = report.get("anatomy") or run.get("anatomy")
        for size, rows in merged.items():
            rows = sorted(rows, key=lambda r: r["seed"])
            report["realistic"][size] = {"rows": rows, "summary": summarise(rows)}
            print_summary(size, report["realistic"][size]["summary"])
        if args.json:
            args.json.write_text(json.dumps(report, indent=1, default=float))
        return
    thresholds = "auto" if args.thresholds == "auto" else {"ct": 18, "pet": 20}
    out: dict[str, Any] = {
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "settings": asdict(MiSettings()),
        "targets": TARGETS,
        "load_average_start": os.getloadavg(),
        "clean": {},
        "realistic": {},
    }
    print(
        "settings:",
        asdict(MiSettings()),
        "clean-set thresholds:",
        thresholds,
        "load average:",
        os.getloadavg(),
        flush=True,
    )
    for size in args.size:
        if args.set in ("clean", "both"):
            rows, summary = clean_set(size, args, thresholds)
            out["clean"][size] = {"rows": rows, "summary": summary}
        if args.set in ("realistic", "both"):
            rows, summary = realistic_set(size, args.cases, args.seed)
            out["realistic"][size] = {"rows": rows, "summary": summary}
    if args.set in ("realistic", "both") and not args.no_anatomy:
        out["anatomy"] = anatomy_row()
    for size in out["realistic"]:  # the target summaries last, after every table
        if out["realistic"][size]["rows"]:
            print_summary(size, out["realistic"][size]["summary"])
    out["load_average_end"] = os.getloadavg()
    print("load average at the end:", out["load_average_end"])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
