"""PACS benchmark: C-STORE receive rate, STOW-RS throughput, routed study → results in Orthanc.

Usage (from the repo root): ``.venv/bin/python benchmarks/pacs.py [--slices 300] [--size 512]
[--orthanc] [--json out.json]`` (``--json``: the receive figures and, with ``--orthanc``, the retrieval and
routed-study figures, as ``benchmarks/readme_tables.py --pacs`` reads them)

It starts the real API as the integration tests do (``tests.integration.stack.Stack``: ``registrar
serve --no-worker`` with the storage SCP on, embedded broker, SQLite, a temporary data folder) and
a CT series of ``--slices`` slices of ``--size``² int16 (uniform noise from a fixed seed, one file
per slice, explicit VR little endian), and measures, each against a baseline run in this process:

1. C-STORE receive: one association from a pynetdicom SCU (TCP_NODELAY) sending every slice;
   seconds from association request to the last C-STORE response, then to the image record being
   listed (stability wait ``REGISTRAR_DICOM_STABLE_S`` = 1 s included, and the series ingest).
   Baseline: the same association to a bare pynetdicom SCP in this process that keeps each data set
   in memory (what DIMSE costs with no validation and no disk).
2. STOW-RS: ``POST /v1/dicomweb/studies`` of the same files (one multipart/related body streamed
   from disk), request → answer (which includes each instance's check and the series ingest).
   Baseline: ``POST /v1/images`` of the same files (the multipart/form-data upload path).
   Throughputs are file bytes / seconds in MB/s (10^6 bytes per second).
3. With ``--orthanc`` (root, Debian ``orthanc`` + ``orthanc-dicomweb``): the benchmark re-runs
   itself inside a private network namespace with a real Orthanc and a worker, STOWs a small
   PET/CT phantom study into Orthanc and has Orthanc C-STORE it to Registrar, whose routing rule
   runs a landmark pet-ct job with ``export``; reported: seconds from Orthanc's last C-STORE
   response to the REG, PT and SC series all present in Orthanc's copy of the study.
   Before that, inputs by reference: the CT series stored in Orthanc is retrieved by WADO-RS
   (baseline) and by C-MOVE into the service's SCP (``worker.retrieve``): seconds, MB/s, the ratio,
   the upload ingest's seconds on each result, and whether both gave the same pixel data.

The client runs on the same machine and competes for the same cores: the load average is printed
at start and end.

Recorded run (2 cores shared by six developers, load average 19-23): 300 slices of 512² int16
(157.6 MB): C-STORE 5.53 s = 54.2 instances/s, 28.5 MB/s (bare pynetdicom SCP 4.26 s: ratio 1.30),
image record 18.2 s after the association started; STOW-RS 13.94 s = 11.3 MB/s (POST /v1/images
9.06 s: ratio 1.54); a routed 99-instance PET/CT phantom study (landmarks) from Orthanc's last
C-STORE to REG, PT and SC in Orthanc: 27.2 s (the job's resample stage 13.9 s of it). Inputs by reference
(same machine, load average 13-19, ``--orthanc``, the same 300 slices of 512², 157.6 MB, from Orthanc):
WADO-RS 2.75 s = 57.3 MB/s, C-MOVE into the SCP 14.22 s = 11.1 MB/s (ratio 5.17), the same pixel data
in all 300 instances; the upload ingest then took 4.04 s and 2.36 s. Before native
instances were checked in process (a sandboxed ingest per instance): 40 slices of 256², 4.4
instances/s, ratio 10.1 to the bare SCP.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from pydicom.uid import generate_uid
from pynetdicom import AE

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.integration.stack import free_port, wait_final
from tests.pacs import stow
from tests.pacs.fake_pacs import FakePacs
from tests.pacs.orthanc import pacs_stack
from tests.phantoms.dicom import write_dicom_series

INNER = "REGISTRAR_BENCH_NETNS"


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def c_store(port: int, files: list[Path], *, called: str) -> float:
    """Seconds for one association sending ``files`` (all must succeed)."""
    ae = AE(ae_title="BENCH")
    ae.add_requested_context("1.2.840.10008.5.1.4.1.1.2", "1.2.840.10008.1.2.1")
    start = time.perf_counter()
    assoc = ae.associate("127.0.0.1", port, ae_title=called)
    assoc.dul.socket.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    statuses = [int(assoc.send_c_store(f).Status) for f in files]
    assoc.release()
    seconds = time.perf_counter() - start
    assert set(statuses) == {0}, set(statuses)
    return seconds


def _listed(client: httpx.Client, series_uid: str, timeout_s: float = 900) -> None:
    deadline = time.monotonic() + timeout_s
    while not client.get("/v1/images", params={"series_instance_uid": series_uid}).json()["data"]:
        if time.monotonic() > deadline:
            raise TimeoutError(f"series {series_uid} not stored after {timeout_s} s")
        time.sleep(0.05)


def _series(directory: Path, slices: int, size: int) -> list[Path]:
    values = np.random.default_rng(0).integers(-1000, 2000, (slices, size, size)).astype(np.int16)
    return write_dicom_series(values, directory=directory, modality="CT", spacing=(0.7, 0.7, 1.0))


def receive_and_stow(slices: int, size: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="registrar-bench-") as tmp:
        root = Path(tmp)
        mb = lambda files: sum(f.stat().st_size for f in files) / 1e6  # noqa: E731
        results: dict = {"slices": slices, "size": size, "load_start": _load()}
        port = free_port()
        stack = pacs_stack(
            root / "data", scp_port=port, peers="BENCH:alpha", REGISTRAR_MAX_UPLOAD_BYTES=str(4 * 1024**3)
        )
        stack.start_api()
        try:
            with stack.client("alpha") as client:
                client.timeout = httpx.Timeout(900)
                files = _series(root / "dimse", slices, size)
                results["series_mb"] = round(mb(files), 1)
                fake = FakePacs()
                baseline = c_store(fake.port, files, called=fake.ae_title)
                fake.stop()
                start = time.perf_counter()
                sent = c_store(port, files, called="REGISTRAR")
                from pydicom import dcmread

                _listed(client, str(dcmread(files[0], stop_before_pixels=True).SeriesInstanceUID))
                stored = time.perf_counter() - start
                results["c_store"] = {
                    "seconds": round(sent, 2),
                    "instances_per_s": round(slices / sent, 1),
                    "mb_per_s": round(mb(files) / sent, 1),
                    "to_image_record_s": round(stored, 2),
                    "baseline_bare_scp_seconds": round(baseline, 2),
                    "ratio_to_baseline": round(sent / baseline, 2),
                }

                files = _series(root / "stow", slices, size)  # new UIDs: a new series
                content, content_type = stow.body(files)
                start = time.perf_counter()
                response = client.post("/v1/dicomweb/studies", content=content, headers={"Content-Type": content_type})
                stow_s = time.perf_counter() - start
                assert response.status_code == 200, response.text[:500]
                files = _series(root / "upload", slices, size)
                parts = [("files", (f.name, f.open("rb"), "application/dicom")) for f in files]
                start = time.perf_counter()
                response = client.post("/v1/images", files=parts)
                upload_s = time.perf_counter() - start
                assert response.status_code == 201, response.text[:500]
                results["stow_rs"] = {
                    "seconds": round(stow_s, 2),
                    "mb_per_s": round(mb(files) / stow_s, 1),
                    "baseline_upload_seconds": round(upload_s, 2),
                    "ratio_to_baseline": round(stow_s / upload_s, 2),
                }
        finally:
            stack.stop()
        results["load_end"] = _load()
        return results


def routed_to_orthanc() -> dict:
    """Inside the namespace: Orthanc C-STOREs a PET/CT study, the route's job exports back; seconds measured."""
    from pydicom import dcmread

    from tests.pacs.orthanc import Orthanc
    from tests.phantoms.pet_ct import SIZES, thesis_phantom
    from tests.phantoms.pet_ct import write_dicom_series as write_series

    with tempfile.TemporaryDirectory(prefix="registrar-bench-") as tmp:
        root = Path(tmp)
        case = thesis_phantom(**SIZES["small"], rng=np.random.default_rng(5))
        study = generate_uid()
        files = [
            f
            for modality, image in (("CT", case.ct), ("PT", case.pet))
            for f in write_series(image, root / modality, modality=modality, study_uid=study, frame_uid=generate_uid())
        ]
        inputs = {str(dcmread(f, stop_before_pixels=True).SeriesInstanceUID) for f in files}
        scp_port = free_port()
        orthanc = Orthanc(modalities={"registrar": ["REGISTRAR", "127.0.0.1", scp_port]})
        params = {
            "method": "landmarks",
            "landmark_transform": "rigid",
            "landmarks": {"fixed_mm": case.points_fixed_mm.tolist(), "moving_mm": case.points_moving_mm.tolist()},
        }
        routes = [
            {
                "name": "bench",
                "tenant": "alpha",
                "pipeline": "pet-ct",
                "params": params,
                "export": ["orthanc"],
                "match": {"modalities": ["CT", "PT"], "calling_ae": "ORTHANC"},
            }
        ]
        nodes = [{"name": "orthanc", "tenants": ["alpha"], "dicomweb_url": orthanc.dicomweb_url}]
        stack = pacs_stack(root / "data", scp_port=scp_port, peers="ORTHANC:alpha", nodes=nodes, routes=routes)
        try:
            stack.start_api()
            stack.start_worker()
            content, content_type = stow.body(files)
            assert (
                orthanc.http.post(
                    "/dicom-web/studies", content=content, headers={"Content-Type": content_type}
                ).status_code
                == 200
            )
            orthanc.send("registrar", [orthanc.study_id(study)])  # synchronous: returns after the last C-STORE
            last_instance = time.perf_counter()
            deadline = time.monotonic() + 600
            while len([s for s in orthanc.series(study) if s["series_instance_uid"] not in inputs]) < 3:
                if time.monotonic() > deadline:
                    raise TimeoutError("results did not reach Orthanc")
                time.sleep(0.1)
            seconds = time.perf_counter() - last_instance
            with stack.client("alpha") as client:
                job = wait_final(client, client.get("/v1/jobs").json()["data"][0]["id"])
            return {
                "routed_study_to_results_in_orthanc_s": round(seconds, 2),
                "job_status": job["status"],
                "stage_seconds": job["result"]["report"]["stage_seconds"],
                "instances": len(files),
            }
        finally:
            stack.stop()
            orthanc.stop()


def retrieval_from_orthanc(slices: int, size: int) -> dict:
    """Inside the namespace: the same CT series retrieved from Orthanc by WADO-RS (baseline) and by C-MOVE into the
    service's SCP, with the worker's own functions (``worker.retrieve``); seconds from request to every file on
    disk, then the series through the upload's ingest. Accuracy: both ways give the same pixel data, instance
    for instance."""
    from pydicom import dcmread

    from service.config import PacsNode, Settings
    from service.store.artifacts import ArtifactStore
    from tests.pacs.orthanc import Orthanc
    from worker.imaging.sandbox import ingest_isolated, ingest_timeout_s
    from worker.retrieve import c_move_series, wado_rs_series

    with tempfile.TemporaryDirectory(prefix="registrar-bench-") as tmp:
        root = Path(tmp)
        files = _series(root / "ct", slices, size)
        header = dcmread(files[0], stop_before_pixels=True)
        ref = {"study_instance_uid": str(header.StudyInstanceUID), "series_instance_uid": str(header.SeriesInstanceUID)}
        scp_port = free_port()
        orthanc = Orthanc(modalities={"registrar": ["REGISTRAR", "127.0.0.1", scp_port]})
        web = PacsNode(name="web", tenants=["alpha"], dicomweb_url=orthanc.dicomweb_url)
        dimse = PacsNode(name="dimse", tenants=["alpha"], ae_title="ORTHANC", host="127.0.0.1", port=orthanc.dicom_port)
        big = str(4 * 1024**3)
        stack = pacs_stack(
            root / "data",
            scp_port=scp_port,
            peers="ORTHANC:alpha",
            nodes=[dimse.model_dump()],
            REGISTRAR_MAX_UPLOAD_BYTES=big,
        )
        settings = Settings(data_dir=root / "data", dev=True, max_upload_bytes=int(big), pacs_timeout_s=600)
        try:
            stack.start_api()
            for path in files:  # one at a time: Orthanc holds a whole STOW-RS body in memory
                assert orthanc.http.post("/instances", content=path.read_bytes()).status_code == 200
            out: dict = {
                "slices": slices,
                "size": size,
                "series_mb": round(sum(f.stat().st_size for f in files) / 1e6, 1),
            }
            pixels = {}
            for name, fetch in (
                ("wado_rs", lambda folder: wado_rs_series(web, ref, folder, settings=settings)),
                (
                    "c_move",
                    lambda folder: c_move_series(
                        dimse, ref, folder, settings=settings, store=ArtifactStore(root / "data")
                    ),
                ),
            ):
                folder = root / name
                folder.mkdir()
                start = time.perf_counter()
                got = fetch(folder)
                seconds = time.perf_counter() - start
                total = sum(f.stat().st_size for f in got)
                pixels[name] = {
                    str(d.SOPInstanceUID): hashlib.sha256(d.PixelData).hexdigest() for d in map(dcmread, got)
                }
                start = time.perf_counter()
                ingest_isolated(
                    got,
                    dest=root / f"{name}-prepared",
                    workdir=root / f"{name}-work",
                    limits=settings.upload_limits,
                    timeout_s=ingest_timeout_s(total),
                )
                validated = time.perf_counter() - start
                out[name] = {
                    "seconds": round(seconds, 2),
                    "instances": len(got),
                    "mb_per_s": round(total / 1e6 / seconds, 1),
                    "ingest_seconds": round(validated, 2),
                }
            out["same_pixels"] = pixels["wado_rs"] == pixels["c_move"] and len(pixels["c_move"]) == slices
            out["c_move_ratio_to_wado_rs"] = round(out["c_move"]["seconds"] / out["wado_rs"]["seconds"], 2)
            return out
        finally:
            stack.stop()
            orthanc.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--slices", type=int, default=300)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--orthanc", action="store_true", help="also the routed-study benchmark with a real Orthanc")
    parser.add_argument("--json", type=Path, default=None, help="also write every figure printed here to this file")
    args = parser.parse_args()
    if os.environ.get(INNER):
        print(json.dumps({"retrieval": retrieval_from_orthanc(args.slices, args.size), "routed": routed_to_orthanc()}))
        return
    figures: dict = {"receive": receive_and_stow(args.slices, args.size)}
    print(json.dumps(figures["receive"], indent=2), flush=True)
    if args.orthanc:
        from tests.pacs.orthanc import available

        reason = available()
        if reason:
            sys.exit(f"--orthanc: {reason}")
        name = f"regbench-{os.getpid()}"
        subprocess.run(["ip", "netns", "add", name], check=True)
        try:
            subprocess.run(["ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"], check=True)
            run = subprocess.run(
                ["ip", "netns", "exec", name, sys.executable, __file__, *sys.argv[1:]],
                env={**os.environ, INNER: "1"},
                capture_output=True,
                text=True,
                check=False,
            )
            print(run.stdout.strip() or run.stderr[-3000:])
            if run.returncode == 0:
                figures["orthanc"] = json.loads(run.stdout.strip().splitlines()[-1])
        finally:
            subprocess.run(["ip", "netns", "delete", name], check=False)
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
