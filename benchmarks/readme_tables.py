"""Write the README's benchmark tables from the benchmarks' ``--json`` output — the one way figures get there.

``python benchmarks/readme_tables.py --pet-ct benchmarks/results/pet_ct.json --dsa-mra
benchmarks/results/dsa_mra.json [--readme README.md]`` replaces the text between ``<!-- bench:NAME -->``
and ``<!-- /bench:NAME -->`` in the README with tables rendered from that benchmark's JSON (``pet-ct``:
``benchmarks/pet_ct.py --json``, or several runs merged by its ``--report … --json``; ``dsa-mra``: the
summaries ``benchmarks/dsa_mra.py --report run.json … --json`` writes; ``uploads``: ``benchmarks/uploads.py
--json``, with ``--uploads``; ``viewer``: ``benchmarks/viewer.py --json``; ``faults``: ``benchmarks/faults.py
--json``; ``pacs``: ``benchmarks/pacs.py --orthanc --json``; ``dsa-mra-two-view``: a ``benchmarks/dsa_mra.py --json`` run
with two-view cases). Nothing is typed by hand: a
rerun of the benchmark and of this script updates the README.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _mark(met: bool) -> str:
    return "met" if met else "**missed**"


def _table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def _ranges(values: list[int]) -> str:
    """``[1, 2, 3, 7]`` -> ``"1–3, 7"``."""
    runs: list[list[int]] = []
    for value in values:
        if runs and value == runs[-1][-1] + 1:
            runs[-1].append(value)
        else:
            runs.append([value])
    return ", ".join(f"{r[0]}–{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def pet_ct(run: dict[str, Any]) -> str:
    """Targets and per-case rows of the realistic set; the clean set's summary; the real-anatomy pair."""
    parts: list[str] = []
    for size, block in run.get("realistic", {}).items():
        s, rows = block["summary"], block["rows"]
        seeds = _ranges(sorted(r["seed"] for r in rows))
        t = s["time_ratio"]
        parts.append(f"Realistic set, {size} size, {s['cases']} cases (seeds {seeds}), targets:\n")
        parts.append(
            _table(
                ["target", "ours", "elastix default", "verdict"],
                [
                    [
                        "every case ≤ baseline + 0.01 mm",
                        s["per_case"]["value"] + " cases",
                        "",
                        _mark(s["per_case"]["met"])
                        + (
                            f" (loses on seeds {', '.join(map(str, s['per_case']['losing_seeds']))})"
                            if s["per_case"]["losing_seeds"]
                            else ""
                        ),
                    ],
                    [
                        "mean TRE over cases ≤ 0.25 mm",
                        f"{s['mean_mm']['value']:.3f} mm",
                        f"{s['mean_mm']['baseline']:.3f} mm",
                        _mark(s["mean_mm"]["met"]),
                    ],
                    [
                        "worst point ≤ 0.5 mm",
                        f"{s['worst_point_mm']['value']:.3f} mm",
                        f"{s['worst_point_mm']['baseline']:.3f} mm",
                        _mark(s["worst_point_mm"]["met"]),
                    ],
                    [
                        "registration time ≤ 0.25× baseline",
                        f"{t['ours_mean_s']:.2f} s",
                        f"{t['baseline_mean_s']:.2f} s",
                        f"{t['value']:.3f}× — " + _mark(t["met"]),
                    ],
                    [
                        "`mi-slice` in-plane ≤ 0.3 mm",
                        f"{s['slice_in_plane_mm']['value']:.3f} mm (max {s['slice_in_plane_mm']['max']:.3f})",
                        "",
                        _mark(s["slice_in_plane_mm"]["met"]),
                    ],
                ],
            )
        )
        parts.append("\nPer case (mean / max TRE over the object points, mm; registration time over elastix's):\n")
        parts.append(
            _table(
                [
                    "seed",
                    "ours mean",
                    "ours max",
                    "baseline mean",
                    "baseline max",
                    "ours − baseline",
                    "time ratio",
                    "`mi-slice` in-plane",
                ],
                [
                    [
                        r["seed"],
                        f"{r['ours'].get('mean_mm', float('nan')):.3f}",
                        f"{r['ours'].get('max_mm', float('nan')):.3f}",
                        f"{r['baseline']['mean_mm']:.3f}",
                        f"{r['baseline']['max_mm']:.3f}",
                        f"{r['ours'].get('mean_mm', float('nan')) - r['baseline']['mean_mm']:+.3f}",
                        f"{r['time_ratio']:.3f}",
                        f"{r['slice']['in_plane_mm']:.3f}",
                    ]
                    for r in sorted(rows, key=lambda r: r["seed"])
                ],
            )
        )
    anatomy = run.get("anatomy")
    if anatomy:
        parts.append(
            "\nReal-anatomy pair (MNI152 brain, synthesised CT and FDG-like PET): ours "
            f"{anatomy['ours'].get('mean_mm', float('nan')):.3f} / {anatomy['ours'].get('max_mm', float('nan')):.3f} mm "
            f"(mean / max), elastix default {anatomy['baseline']['mean_mm']:.3f} / "
            f"{anatomy['baseline']['max_mm']:.3f} mm."
        )
    for size, block in run.get("clean", {}).items():
        s = block["summary"]
        base = s.get("baseline", {})
        parts.append(f"\nClean set (the thesis' phantom 2), {size} size, {len(block['rows'])} cases:\n")
        parts.append(
            _table(
                ["method", "mean TRE", "worst case mean", "worst point", "time", "time ratio"],
                [
                    [
                        name,
                        f"{s[key]['mean_mm']:.3f} mm",
                        f"{s[key]['worst_case_mean_mm']:.3f} mm",
                        f"{s[key]['worst_point_mm']:.3f} mm",
                        f"{s[key]['seconds']:.2f} s",
                        f"{s[key]['time_ratio']:.3f}×",
                    ]
                    for key, name in (
                        ("refine", "`mi-3d` default (intensity refine)"),
                        ("masks", "`mi-3d`, masks only (thesis)"),
                        ("baseline", "elastix default rigid"),
                    )
                    if key in s
                ],
            )
        )
        if base:
            parts.append(
                f"\n`mi-slice` in-plane: {s['slice']['in_plane_mm']:.3f} mm (max {s['slice']['in_plane_max_mm']:.3f})."
            )
    load = run.get("load_average_start")
    if load:
        parts.append(f"\nLoad average at the start of the run: {load[0]:.1f} (2 cores): compare ratios, not seconds.")
    return "\n".join(parts)


def _rate(summary: dict[str, Any]) -> str:
    return f"{100 * summary['success_rate']:.1f} % of {summary['n']}" if summary["n"] else "—"


def _mm(value: float | None) -> str:
    return "—" if value is None else f"{value:.3f} mm"


def dsa_mra(run: dict[str, Any]) -> str:
    """Per set: Table 1 (one view) beside the DRR baseline, the failed registrations named, the whole
    jobs' depth coverage and the targets (``benchmarks/dsa_mra.py --report … --json``)."""
    parts: list[str] = []
    for kind, s in run["sets"].items():
        table = s.get("table1", {})
        if table:
            parts.append(f"{kind.capitalize()} set, one view, {s['trees']} trees (Table 1 starts per level):\n")
            rows = []
            for level, row in sorted(table.items(), key=lambda item: int(item[0])):
                ours, base = row["ours"], row["baseline"]
                # None or NaN: no row of ours shares a tree and a process with the baseline's at this level
                ratio = (
                    "—" if row["time_ratio"] is None or math.isnan(row["time_ratio"]) else f"{row['time_ratio']:.2f}×"
                )
                rows.append(
                    [
                        level,
                        f"±{row['range'][0]:.0f} mm, ±{row['range'][1]:.0f}°",
                        _rate(ours),
                        _mm(ours["mean_rms_success_mm"]),
                        f"{ours['mean_seconds']:.1f} s",
                        _rate(base),
                        _mm(base["mean_rms_success_mm"]),
                        "—" if not base["n"] else f"{base['mean_seconds']:.1f} s",
                        ratio,
                    ]
                )
            parts.append(
                _table(
                    [
                        "level",
                        "start range",
                        "success",
                        "mean RMS of successes",
                        "s / registration",
                        "DRR baseline success",
                        "baseline RMS",
                        "baseline s",
                        "baseline time / ours (same tree and process)",
                    ],
                    rows,
                )
            )
            failures = s.get("failures", [])
            if failures:
                named = "; ".join(
                    f"tree {f['tree']} level {f['level']}: {f['rms']:.2f} mm from {f['initial_rms']:.1f} mm"
                    + (f" (energy {f['energy'][-1]:.3f}, {sum(f['attempts'])} attempts)" if "energy" in f else "")
                    for f in failures
                )
                parts.append(f"\nFailed (RMS ≥ 4 mm): {named}.")
            else:
                parts.append("\nNo registration failed (RMS ≥ 4 mm).")
            if s.get("attempts_mean") is not None:
                parts.append(f"Attempts per registration (both passes, 1 + restarts): mean {s['attempts_mean']:.2f}.")
        jobs = s.get("jobs")
        if jobs and jobs["ran"]:
            coverage = (
                f"{jobs['depth_covered']}/{jobs['depth_known']}"
                if jobs["depth_known"]
                else "n/a (no depth_uncertainty_mm in the report)"
            )
            parts.append(
                f"\nWhole one-view jobs (`pipeline.run`, a level-1 and a level-2 start per tree): "
                f"{jobs['success']}/{jobs['n']} succeeded, mean RMS {jobs['mean_rms_mm']:.3f} mm, "
                f"mean {jobs['mean_seconds']:.1f} s; `depth_uncertainty_mm` covered the true depth error in "
                f"{coverage} (mean |error| {jobs['depth_error_mean_mm']:.2f} mm, mean uncertainty "
                + ("—" if jobs["depth_uncertainty_mean_mm"] is None else f"{jobs['depth_uncertainty_mean_mm']:.1f} mm")
                + ")."
            )
        if s.get("targets"):
            parts.append("\n" + "\n".join(f"- {line}" for line in s["targets"]))
    loads = [m["load_average"] for m in run.get("merged_from", []) if m.get("load_average")]
    if loads:
        low = min(min(v for v in load.values()) for load in loads)
        high = max(max(v for v in load.values()) for load in loads)
        parts.append(f"\nLoad average {low:.1f}–{high:.1f} during the run (2 cores): compare ratios, not seconds.")
    return "\n".join(parts)


def _median_round(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    """The round of a closed-loop measurement with the median requests/s (what the benchmark's target reads)."""
    return sorted(rounds, key=lambda r: r["requests_per_s"])[len(rounds) // 2]


def uploads(run: dict[str, Any]) -> str:
    """The service-path targets of ``benchmarks/uploads.py``: reads under load beside ``/healthz``, the 1 GiB upload."""
    reads, upload = run["reads"], run["upload"]
    job, health = (_median_round(reads[key]) for key in ("closed_loop_job", "closed_loop_healthz"))
    rows = [[t["target"], f"{t['measured']:g}", t["goal"], _mark(t["met"])] for t in run["targets"]]
    ratios = run["ratios"]
    start, end = run["load_average_start_end"]
    return "\n".join(
        [
            _table(["target", "measured", "goal", "verdict"], rows),
            "",
            f"Beside them in the same run: `/healthz` (no database work) closed loop "
            f"{health['requests_per_s']:g} requests/s, so a job read ran at "
            f"{ratios['closed_loop_job_over_healthz']:.2f}× the HTTP stack's own rate; paced idle p99 of a job read "
            f"{ratios['paced_idle_phased_p99_job_over_healthz']:.2f}× `/healthz`'s with the pollers in spread phases, "
            f"{ratios['paced_idle_p99_job_over_healthz']:.2f}× with all in phase; during the upload "
            f"{ratios['paced_p99_during_upload_over_idle']:.2f}× idle. Job read p50 {job['p50_ms']:g} ms closed loop. "
            f"Upload: streaming {upload['streaming_mb_per_s']:g} MB/s, then {upload['after_last_byte_s']:g} s of "
            f"validation after the last byte; API peak RSS {upload['api_vmhwm_mib']:g} MiB.",
            "",
            f"Load average at start / end: {start} / {end} (2 cores, {run['settings']['api_workers']} API process(es)).",
        ]
    )


def viewer(run: dict[str, Any]) -> str:
    """``benchmarks/viewer.py``: navigation and slice latencies beside a plain job read in the same run."""
    rows = [
        [
            name,
            f"{figures['p50_ms']:.1f} ms",
            f"{figures['p95_ms']:.1f} ms",
            f"{run['ratio_to_baseline'][name]['p95']:.2f}×" if name in run["ratio_to_baseline"] else "1.00×",
            f"{run['cold_ms'][name]:.0f} ms" if name in run["cold_ms"] else "",
        ]
        for name, figures in run["latency"].items()
    ]
    start, end = (" ".join(f"{v:.1f}" for v in run[k]) for k in ("load_average_start", "load_average_end"))
    return "\n".join(
        [
            _table(["request", "p50", "p95", "p95 / baseline", "first request"], rows),
            "",
            f"{run['requests']} requests each after {run['warmup']} warm-up requests; load average {start} → {end}.",
        ]
    )


def faults(run: dict[str, Any]) -> str:
    """``benchmarks/faults.py``: jobs lost, duplicated and re-run under each fault, beside the no-fault row, with
    each fault's own counts (503 answers, staging left, 507 answers, half-written leftovers)."""
    rows = [
        [
            r["fault"],
            r["jobs"],
            r["lost"],
            r["duplicated"],
            r["callbacks_lost"],
            r["max_attempts"],
            "–" if r["recovery_s"] is None else f"{r['recovery_s']:.1f} s",
            f"{r['time_s']:.1f} s" + ("" if r.get("vs_baseline") is None else f" ({r['vs_baseline']:.2f}×)"),
            r.get("fault_specific") or "–",
        ]
        for r in run["rows"]
    ]
    header = [
        "fault",
        "jobs",
        "lost",
        "duplicated",
        "callbacks lost",
        "max attempts",
        "recovery",
        "time (vs none)",
        "fault-specific",
    ]
    load = f"{run['load']} → {run['load_end']}" if "load_end" in run else run["load"]
    return "\n".join([_table(header, rows), "", f"Load average at the start → end: {load} (a shared machine)."])


def pacs(run: dict[str, Any]) -> str:
    """``benchmarks/pacs.py --orthanc``: receiving a series by C-STORE and STOW-RS, retrieving it, a routed study."""
    receive = run["receive"]
    store, stow = receive["c_store"], receive["stow_rs"]
    rows = [
        [
            "C-STORE into the service's SCP",
            f"{store['seconds']:.2f} s ({store['instances_per_s']:g} instances/s, {store['mb_per_s']:g} MB/s)",
            f"a bare pynetdicom SCP {store['baseline_bare_scp_seconds']:.2f} s",
            f"{store['ratio_to_baseline']:.2f}×",
        ],
        [
            "STOW-RS into the service",
            f"{stow['seconds']:.2f} s ({stow['mb_per_s']:g} MB/s)",
            f"`POST /v1/images` {stow['baseline_upload_seconds']:.2f} s",
            f"{stow['ratio_to_baseline']:.2f}×",
        ],
    ]
    orthanc = run.get("orthanc")
    if orthanc:
        got = orthanc["retrieval"]
        for name, label in (("wado_rs", "retrieval by WADO-RS (the baseline)"), ("c_move", "retrieval by C-MOVE")):
            rows.append(
                [
                    label,
                    f"{got[name]['seconds']:.2f} s ({got[name]['mb_per_s']:g} MB/s; ingest {got[name]['ingest_seconds']:.2f} s)",
                    "" if name == "wado_rs" else f"WADO-RS {got['wado_rs']['seconds']:.2f} s",
                    "1.00×" if name == "wado_rs" else f"{got['c_move_ratio_to_wado_rs']:.2f}×",
                ]
            )
        routed = orthanc["routed"]
        rows.append(
            [
                f"routed PET/CT study ({routed['instances']} instances) to its results in Orthanc",
                f"{routed['routed_study_to_results_in_orthanc_s']:.1f} s (job {routed['job_status']})",
                "",
                "",
            ]
        )
    lines = [
        f"A CT series of {receive['slices']} slices of {receive['size']}² ({receive['series_mb']:g} MB):",
        "",
        _table(["path", "time", "baseline in the same run", "ratio"], rows),
    ]
    if orthanc:
        same = "identical" if orthanc["retrieval"]["same_pixels"] else "NOT identical"
        lines += ["", f"WADO-RS and C-MOVE gave {same} pixel data."]
    lines += ["", f"Load average {receive['load_start']} → {receive['load_end']} (2 cores)."]
    return "\n".join(lines)


def dsa_mra_two_view(run: dict[str, Any]) -> str:
    """Two-view whole jobs of a ``benchmarks/dsa_mra.py --json`` run per start: which result ``mutual_geometry``
    used, re-projection RMS, marker TRE, triangulation error, whether each view's own depth interval covers its
    depth error, and the job's wall time."""
    labels = {
        "truth": "the true poses",
        "positioner": "the positioner readouts",
        "level1_each": "each view off by its own level-1 amount",
    }
    parts = []
    for set_name, block in run["sets"].items():
        rows = block.get("two_view", [])
        if not rows:
            continue
        table = []
        for start, label in labels.items():
            chosen = [r for r in rows if r["start"] == start]
            if not chosen:
                continue
            rms = np.array([r["rms"] for r in chosen])
            tre = np.array([r.get("pose_error_mm", np.inf) for r in chosen])
            covered = [c for r in chosen for c in r.get("view_depth_covered", [])]
            used = [r.get("mutual_geometry", "joint") for r in chosen]
            table.append(
                [
                    label,
                    f"{used.count('joint')} / {used.count('per-view')}",
                    f"{int((rms <= 0.5).sum())}/{len(chosen)}",
                    f"{rms.mean():.3f} / {rms.max():.3f} mm",
                    f"{tre.mean():.2f} / {tre.max():.2f} mm",
                    f"{np.mean([r.get('marker_3d_error_mm', np.inf) for r in chosen]):.2f} mm",
                    f"{sum(covered)}/{len(covered)}",
                    f"{np.mean([r['seconds'] for r in chosen]):.1f} s",
                ]
            )
        cases = sorted({r["case"] for r in rows})
        parts.append(
            f"{set_name.capitalize()} set, two views, {len(cases)} cases (whole jobs, `pipeline.run`):\n\n"
            + _table(
                [
                    "start",
                    "result joint / per-view",
                    "RPD RMS ≤ 0.5 mm",
                    "RPD RMS mean / max",
                    "marker TRE mean / max",
                    "triangulation error mean",
                    "own depth interval covers",
                    "job time mean",
                ],
                table,
            )
        )
    load = run["load_average"]
    parts.append(f"Load average {load['start']:.1f} → {load['end']:.1f} (2 cores).")
    return "\n\n".join(parts)


RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {
    "dsa-mra-two-view": dsa_mra_two_view,
    "pacs": pacs,
    "pet-ct": pet_ct,
    "dsa-mra": dsa_mra,
    "uploads": uploads,
    "viewer": viewer,
    "faults": faults,
}


def splice(readme: str, name: str, body: str) -> str:
    """``readme`` with the block between the ``bench:name`` markers replaced by ``body``."""
    pattern = re.compile(rf"(<!-- bench:{re.escape(name)} -->\n)(?:.*?\n)?(<!-- /bench:{re.escape(name)} -->)", re.S)
    if not pattern.search(readme):
        msg = f"the README has no <!-- bench:{name} --> … <!-- /bench:{name} --> block"
        raise SystemExit(msg)
    return pattern.sub(lambda m: m.group(1) + body.rstrip("\n") + "\n" + m.group(2), readme)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in RENDERERS:
        parser.add_argument(f"--{name}", type=Path, help=f"the {name} benchmark's --json output")
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    args = parser.parse_args()
    text = args.readme.read_text()
    for name, render in RENDERERS.items():
        path = getattr(args, name.replace("-", "_"))
        if path is not None:
            text = splice(text, name, render(json.loads(path.read_text())))
    args.readme.write_text(text)


if __name__ == "__main__":
    main()
