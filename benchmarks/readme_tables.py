"""Write the README's benchmark tables from the benchmarks' ``--json`` output — the one way figures get there.

``python benchmarks/readme_tables.py --pet-ct benchmarks/results/pet_ct.json [--readme README.md]``
replaces the text between ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->`` in the README with tables
rendered from that benchmark's JSON (``pet-ct``: ``benchmarks/pet_ct.py --json``, or several runs merged
by its ``--report … --json``). Nothing is typed by hand: a rerun of the benchmark and of this script
updates the README. (The dsa-mra benchmark's JSON has no renderer yet: its figures are quoted in prose.)
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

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


RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {"pet-ct": pet_ct}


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
