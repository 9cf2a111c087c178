"""Viewer endpoints' latency: ``POST /v1/jobs/{id}/navigate`` and ``GET /v1/jobs/{id}/slices/{plane}/{index}``.

Usage (from the repo root): ``.venv/bin/python benchmarks/viewer.py [--requests 300] [--warmup 20] [--json out.json]``
(``--json`` also writes the figures printed: load averages, cold times, percentiles and ratios to the baseline).

It starts the real service as the tests do (one API process ``registrar serve --no-worker`` and one
Celery worker, embedded broker, SQLite, a temporary data folder, all on 127.0.0.1) and runs the
viewer tests' jobs (tests/integration/viewer_jobs.py): a pet-ct mi-3d job on the small thesis
phantom (CT 96×96×64) and a two-view dsa-mra job on the small vessel phantom (MRA 64×64×48, DSA
256×256; the failed and three-view jobs of that module run too, unmeasured). Then, one request at a time from one ``httpx.Client`` (keep-alive):

- the first navigate and the first slice request of each job (cold: the API loads the MRA, or the
  CT and the resampled PET, into its per-job volume cache);
- ``--requests`` navigate requests at pixels spread over view 0, half of them with a match pixel
  in view 1 (triangulation), after ``--warmup`` uncounted ones;
- ``--requests`` slice requests cycling over the three planes, every slice index and the four layers;
- ``--requests`` ``GET /v1/jobs/{id}`` as the baseline of the same process and machine.

Latency is send → body read (ms), percentiles by numpy's linear interpolation. The load average at
start and end is printed: on a shared machine compare the endpoints with the baseline, not across runs.

Recorded runs on 2 cores shared with other developers' jobs, 300 requests after 20 warm-up ones:

- load average 12.8 → 18.0: cold navigate 79 ms, cold slice 83 ms; navigate p50 8.0 / p95 19.9 ms,
  slice p50 8.0 / p95 15.4 ms, baseline GET job p50 6.3 / p95 15.2 ms (navigate ×1.27 / ×1.31 the
  baseline, slice ×1.26 / ×1.01);
- load average 20.2 → 16.1 (after merging main's middleware): cold navigate 15 ms, cold slice 45 ms;
  navigate p50 4.6 / p95 38.0 ms, slice p50 7.6 / p95 31.7 ms, baseline p50 7.9 / p95 27.9 ms
  (navigate ×0.57 / ×1.36, slice ×0.96 / ×1.14);
- load average 15.7 → 19.5 (with view 0 a 3-frame cine and the three-view job): cold navigate 134 ms,
  cold slice 141 ms; navigate p50 40.5 / p95 72.0 ms, slice p50 48.3 / p95 69.9 ms, baseline p50 33.1 /
  p95 46.7 ms (navigate ×1.22 / ×1.54, slice ×1.46 / ×1.50): on that machine even the baseline's p95
  is near the 50 ms navigation target.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.integration.viewer_jobs import stop_shared, viewer_jobs


class _Temp:
    def __init__(self, root: Path) -> None:
        self.root = root

    def mktemp(self, name: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=name, dir=self.root))


def _timed(call) -> float:
    start = time.perf_counter()
    response = call()
    response.read()
    elapsed = (time.perf_counter() - start) * 1000.0
    if response.status_code != 200:
        raise RuntimeError(
            f"{response.request.method} {response.request.url}: {response.status_code} {response.text[:300]}"
        )
    return elapsed


def _percentiles(values: list[float]) -> dict[str, float]:
    p50, p95, p99 = np.percentile(values, [50, 95, 99])
    return {"n": len(values), "p50_ms": float(p50), "p95_ms": float(p95), "p99_ms": float(p99), "max_ms": max(values)}


def _summary(name: str, values: list[float]) -> str:
    row = _percentiles(values)
    return (
        f"{name:<24} n={row['n']:>4}  p50 {row['p50_ms']:7.2f} ms  p95 {row['p95_ms']:7.2f} ms  "
        f"p99 {row['p99_ms']:7.2f} ms  max {row['max_ms']:7.2f} ms"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=int, default=300)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures printed here")
    args = parser.parse_args()
    document: dict = {"requests": args.requests, "warmup": args.warmup, "load_average_start": os.getloadavg()}
    print(f"load average at start: {document['load_average_start']}")
    with tempfile.TemporaryDirectory(prefix="registrar-viewer-bench-") as root:
        started = time.perf_counter()
        jobs = viewer_jobs(_Temp(Path(root)))
        print(
            f"stack and jobs ready in {time.perf_counter() - started:.1f} s "
            f"(pet-ct {jobs.pet_job['status']}, dsa-mra {jobs.dsa_job['status']})"
        )
        try:
            with jobs.stack.client() as client:
                pet, dsa = jobs.pet_job["id"], jobs.dsa_job["id"]
                height, width = jobs.dsa_case.views[0].dsa.shape
                rng = np.random.default_rng(0)
                pixels = rng.uniform([8, 8], [width - 8, height - 8], size=(args.requests + args.warmup, 2))
                matches = rng.uniform([8, 8], [width - 8, height - 8], size=(args.requests + args.warmup, 2))

                def navigate(i: int):
                    body = {"view": 0, "point_px": pixels[i].tolist()}
                    if i % 2:
                        body.update(match_view=1, match_px=matches[i].tolist())
                    return client.post(f"/v1/jobs/{dsa}/navigate", json=body)

                info = client.get(f"/v1/jobs/{pet}/slices").json()
                requests = [
                    (plane, index, layer)
                    for plane, p in info["planes"].items()
                    for index in range(p["count"])
                    for layer in info["layers"]
                ]
                order = rng.permutation(len(requests))

                def one_slice(i: int):
                    plane, index, layer = requests[order[i % len(requests)]]
                    return client.get(f"/v1/jobs/{pet}/slices/{plane}/{index}", params={"layer": layer})

                document["cold_ms"] = {"navigate": _timed(lambda: navigate(0)), "slice": _timed(lambda: one_slice(0))}
                print(f"cold navigate (loads the MRA): {document['cold_ms']['navigate']:.1f} ms")
                print(f"cold slice (loads CT + PET):   {document['cold_ms']['slice']:.1f} ms")

                def measure(call) -> list[float]:
                    for i in range(args.warmup):
                        _timed(lambda i=i: call(i))
                    return [_timed(lambda i=i: call(i)) for i in range(args.warmup, args.warmup + args.requests)]

                results = {
                    "navigate": measure(navigate),
                    "slice": measure(one_slice),
                    "baseline GET job": measure(lambda i: client.get(f"/v1/jobs/{dsa}")),
                }
                for name, values in results.items():
                    print(_summary(name, values))
                document["latency"] = {name: _percentiles(values) for name, values in results.items()}
                base = np.percentile(results["baseline GET job"], [50, 95])
                document["ratio_to_baseline"] = {}
                for name in ("navigate", "slice"):
                    ratio = np.percentile(results[name], [50, 95]) / base
                    document["ratio_to_baseline"][name] = {"p50": float(ratio[0]), "p95": float(ratio[1])}
                    print(f"{name} / baseline: p50 ×{ratio[0]:.2f}, p95 ×{ratio[1]:.2f}")
        finally:
            stop_shared()
    document["load_average_end"] = os.getloadavg()
    print(f"load average at end: {document['load_average_end']}")
    if args.json is not None:
        args.json.write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()
