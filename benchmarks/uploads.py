"""Service-level benchmark: a streamed 1 GiB NIfTI upload (throughput, API memory) and GET /v1/jobs/{id} under load.

Usage (from the repo root): ``.venv/bin/python benchmarks/uploads.py [--size-mb 1024] [--clients 100]
[--requests 5000] [--warmup 200]``
(About 540 lines: the upload measurement and the read-load measurement share one service stack and
its RSS sampling.)

It starts the real service as the integration tests do (``tests.integration.stack.Stack``: one API
process ``registrar serve --no-worker`` plus one Celery worker, embedded broker, SQLite, a temporary
data folder), all on 127.0.0.1, and measures:

1. Upload. A float32 NIfTI-1 volume of 512×512×``size-mb`` voxels (one slice = 1 MiB, 1 mm spacing,
   uniform noise in [0, 1) from a fixed seed, so zlib cannot squeeze it) is written to disk in 16 MiB
   slabs behind a hand-written 352-byte header, then sent as ``POST /v1/images`` with a generator body
   that builds the multipart envelope around the file read in 1 MiB chunks, with an explicit
   Content-Length. Neither the benchmark nor its HTTP client ever holds the file in memory.
   "Last byte sent" is the moment httpx asks the generator for the chunk after the last one, i.e.
   when ``sendall`` of the last chunk returned: up to a socket buffer (a few MiB on loopback) may
   still be in flight to the server then. Throughputs are body bytes / seconds from the start of the
   request, in MB/s (10^6 bytes per second). The API's VmRSS (/proc/<pid>/status) is sampled every
   20 ms in a thread; the peak over the streaming phase (request start → last byte sent) and over the
   whole request (→ 201 received: validation reads the volume into memory and writes the
   zlib-compressed canonical .mha) are reported in MiB, absolute and above the RSS just before the
   request, plus the RSS 5 s after the 201 (is the memory given back?). Page cache is not part of
   RSS. VmHWM (the kernel's exact high-water mark since the API started) is printed beside them,
   since 20 ms sampling can miss a short spike. The small job of step 2 runs first, so the API has
   imported SimpleITK and numpy (about 150 MiB of RSS) before the big upload's base is taken.
2. GET load. A landmark pet-ct job on the small ``tests.integration.data.pet_ct_pair`` phantom is run
   to completion, then ``GET /v1/jobs/{id}`` is requested ``--requests`` times by ``--clients``
   asyncio tasks sharing one ``httpx.AsyncClient`` limited to ``--clients`` connections, after
   ``--warmup`` requests that are not counted. Latency is per request (send → response body read),
   percentiles by linear interpolation (numpy's default); throughput is answers / wall time.
   Any non-200 answer or transport error is counted and printed.

The client runs on the same machine and competes for the same cores, so each phase prints the API's
and the benchmark's CPU time beside how busy the whole machine was (/proc/stat, all processes), and
the load average at start and end: on a shared machine the figures are only as good as these.

Everything started is stopped and the temporary folder (the big file with it) deleted at the end,
also on an error or Ctrl-C.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import hashlib
import os
import platform
import shutil
import struct
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import uvicorn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.stack import KEYS, Stack, wait_final

SLICE_XY = 512  # a float32 slice of 512×512 voxels is exactly 1 MiB
SLAB_SLICES = 16  # slices generated and written at a time (16 MiB)
CHUNK = 1 << 20  # the client's read size for the upload body
NIFTI_VOX_OFFSET = 352  # 348-byte NIfTI-1 header + 4-byte (empty) extension flag
SAMPLE_INTERVAL_S = 0.02
RSS_SETTLE_S = 5.0
MIB = 1 << 20
SEED = 20261213


# ------------------------------------------------------------------------------------------- /proc


def rss_kib(pid: int, *, field_name: str = "VmRSS") -> int:
    """``VmRSS`` (or another ``Vm*`` field) of ``pid`` from /proc/<pid>/status, in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field_name}:"):
            return int(line.split()[1])
    msg = f"/proc/{pid}/status has no {field_name} line"
    raise RuntimeError(msg)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` (all its threads) in seconds, from /proc/<pid>/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Snapshot:
    """One moment: perf_counter seconds, the API's and this process's CPU seconds, the machine's jiffies."""

    t: float
    api_rss_kib: int
    api_cpu_s: float
    own_cpu_s: float
    machine_busy: int  # all cores, all processes: every /proc/stat column but idle and iowait
    machine_total: int


def snapshot(api_pid: int) -> Snapshot:
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = values[3] + values[4]
    return Snapshot(
        t=time.perf_counter(),
        api_rss_kib=rss_kib(api_pid),
        api_cpu_s=cpu_seconds(api_pid),
        own_cpu_s=time.process_time(),
        machine_busy=sum(values) - idle,
        machine_total=sum(values),
    )


@dataclass(frozen=True)
class Interval:
    """What happened between two snapshots: seconds, CPU seconds, and how busy the whole machine was."""

    seconds: float
    api_cpu_s: float
    own_cpu_s: float
    machine_busy: float  # fraction of all cores
    end_rss_kib: int  # the API's RSS at the last snapshot

    @classmethod
    def between(cls, first: Snapshot, last: Snapshot) -> Interval:
        jiffies = last.machine_total - first.machine_total
        return cls(
            seconds=last.t - first.t,
            api_cpu_s=last.api_cpu_s - first.api_cpu_s,
            own_cpu_s=last.own_cpu_s - first.own_cpu_s,
            machine_busy=(last.machine_busy - first.machine_busy) / jiffies if jiffies else 0.0,
            end_rss_kib=last.api_rss_kib,
        )

    def cpu_rows(self, label: str) -> list[tuple[str, str, str]]:
        """Table rows: API and benchmark CPU as % of one core, the machine as % of all its cores."""

        def share(cpu_s: float) -> str:
            return f"s ({100 * cpu_s / self.seconds:.0f}% of one core)" if self.seconds > 0 else "s"

        return [
            (f"API CPU, {label}", f"{self.api_cpu_s:.2f}", share(self.api_cpu_s)),
            (f"benchmark CPU, {label}", f"{self.own_cpu_s:.2f}", share(self.own_cpu_s)),
            (
                f"machine busy, {label} (all processes)",
                f"{100 * self.machine_busy:.0f}",
                f"% of {os.cpu_count()} cores",
            ),
        ]


class RssSampler:
    """Samples a process's VmRSS every ``interval_s`` in a daemon thread while used as a context manager."""

    def __init__(self, *, pid: int, interval_s: float = SAMPLE_INTERVAL_S) -> None:
        self.pid = pid
        self.interval_s = interval_s
        self.samples: list[tuple[float, int]] = []  # (time.perf_counter() s, KiB)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.samples.append((time.perf_counter(), rss_kib(self.pid)))
            self._stop.wait(self.interval_s)

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        self._thread.join()

    def peak_mib(self, *, start: Snapshot, end: Snapshot) -> float:
        """Largest RSS (MiB) sampled between two snapshots, the snapshots' own readings included."""
        inside = [kib for t, kib in self.samples if start.t <= t <= end.t]
        return max(start.api_rss_kib, end.api_rss_kib, *inside) / 1024


# ------------------------------------------------------------------------------------------- NIfTI


def nifti1_header(*, size_xyz: tuple[int, int, int], spacing_mm: float) -> bytes:
    """A single-file NIfTI-1 header (little endian, float32) for ``size_xyz`` voxels, plus the extension flag.

    qform and sform both say: axes along RAS x/y/z, ``spacing_mm`` per voxel, voxel (0, 0, 0) at the
    RAS origin (so at LPS (0, 0, 0) too).
    """
    raw = bytearray(NIFTI_VOX_OFFSET)
    struct.pack_into("<i", raw, 0, 348)
    struct.pack_into("<c", raw, 38, b"r")
    struct.pack_into("<8h", raw, 40, 3, *size_xyz, 1, 1, 1, 1)
    struct.pack_into("<2h", raw, 70, 16, 32)  # datatype FLOAT32, bitpix
    struct.pack_into("<8f", raw, 76, 1.0, spacing_mm, spacing_mm, spacing_mm, 0, 0, 0, 0)  # pixdim[0] = qfac
    struct.pack_into("<3f", raw, 108, NIFTI_VOX_OFFSET, 1.0, 0.0)  # vox_offset, scl_slope, scl_inter
    struct.pack_into("<B", raw, 123, 2)  # xyzt_units: mm
    struct.pack_into("<2h", raw, 252, 1, 1)  # qform_code, sform_code: scanner
    for row in range(3):  # srow_x/y/z: diagonal spacing, zero offset
        values = [0.0, 0.0, 0.0, 0.0]
        values[row] = spacing_mm
        struct.pack_into("<4f", raw, 280 + 16 * row, *values)
    raw[344:348] = b"n+1\0"
    return bytes(raw)


def write_noise_nifti(*, path: Path, slices: int, seed: int) -> str:
    """Write a 512×512×``slices`` float32 NIfTI of uniform noise in [0, 1) slab by slab; returns its SHA-256."""
    if slices < 1:
        msg = f"slices must be at least 1, got {slices}"
        raise ValueError(msg)
    rng = np.random.default_rng(seed)
    digest = hashlib.sha256()
    with path.open("wb") as fh:
        header = nifti1_header(size_xyz=(SLICE_XY, SLICE_XY, slices), spacing_mm=1.0)
        fh.write(header)
        digest.update(header)
        for first in range(0, slices, SLAB_SLICES):
            count = min(SLAB_SLICES, slices - first)
            slab = rng.random((count, SLICE_XY, SLICE_XY), dtype=np.float32).astype("<f4", copy=False)
            fh.write(slab.data)
            digest.update(slab.data)
    return digest.hexdigest()


# ------------------------------------------------------------------------------------------ upload


@dataclass
class StreamMarks:
    """What the upload generator saw: bytes handed to httpx, and the moment the last one was sent."""

    sent: int = 0
    last_byte: Snapshot | None = None


def multipart_body(*, path: Path, head: bytes, tail: bytes, marks: StreamMarks, api_pid: int) -> Iterator[bytes]:
    """Yield ``head``, the file in 1 MiB chunks, then ``tail``; stamp ``marks`` once the tail was sent."""
    yield head
    marks.sent += len(head)
    with path.open("rb") as fh:
        while chunk := fh.read(CHUNK):
            yield chunk
            marks.sent += len(chunk)
    yield tail
    # httpx asks for the next chunk only after sendall() of the previous one returned.
    marks.last_byte = snapshot(api_pid)
    marks.sent += len(tail)


@dataclass
class UploadFigures:
    """Everything measured about the big upload (RSS in MiB)."""

    status: int
    detail: str
    body_bytes: int
    stream: Interval  # request start -> last byte sent
    after: Interval  # last byte sent -> 201 received
    rss_base_mib: float
    rss_peak_stream_mib: float
    rss_peak_total_mib: float
    rss_after_mib: float
    rss_later_mib: float
    api_hwm_mib: float
    samples: int


def upload_streamed(*, stack: Stack, path: Path, expected_sha256: str, expected_size: list[int]) -> UploadFigures:
    """POST ``path`` to /v1/images as a streamed multipart body while sampling the API's RSS."""
    boundary = uuid.uuid4().hex
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="files"; filename="{path.name}"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    tail = f"\r\n--{boundary}--\r\n".encode()
    length = len(head) + path.stat().st_size + len(tail)
    headers = {
        "Authorization": f"Bearer {KEYS['alpha']}",
        "Content-Type": f"multipart/form-data; boundary={boundary}",
        "Content-Length": str(length),
    }
    pid = stack.api.pid
    marks = StreamMarks()
    with httpx.Client(timeout=httpx.Timeout(1800.0)) as client, RssSampler(pid=pid) as sampler:
        start = snapshot(pid)
        response = client.post(
            f"{stack.base_url}/v1/images",
            headers=headers,
            content=multipart_body(path=path, head=head, tail=tail, marks=marks, api_pid=pid),
        )
        end = snapshot(pid)
    time.sleep(RSS_SETTLE_S)  # is the memory given back once the request is over?
    rss_later = rss_kib(pid) / 1024
    if marks.last_byte is None or marks.sent != length:
        msg = f"the upload body was not sent in full: {marks.sent} of {length} bytes"
        raise RuntimeError(msg)
    detail = "created, sha256 and size match"
    if response.status_code != 201:
        detail = response.text[:300]
    elif response.json()["sha256"] != expected_sha256:
        detail = f"sha256 mismatch: the service stored {response.json()['sha256']}, the file is {expected_sha256}"
    elif response.json()["size"] != expected_size:
        detail = f"size mismatch: the service read {response.json()['size']}, the file holds {expected_size}"
    return UploadFigures(
        status=response.status_code,
        detail=detail,
        body_bytes=length,
        stream=Interval.between(start, marks.last_byte),
        after=Interval.between(marks.last_byte, end),
        rss_base_mib=start.api_rss_kib / 1024,
        rss_peak_stream_mib=sampler.peak_mib(start=start, end=marks.last_byte),
        rss_peak_total_mib=sampler.peak_mib(start=start, end=end),
        rss_after_mib=end.api_rss_kib / 1024,
        rss_later_mib=rss_later,
        api_hwm_mib=rss_kib(pid, field_name="VmHWM") / 1024,
        samples=len(sampler.samples),
    )


# -------------------------------------------------------------------------------------------- jobs


def finished_landmark_job(*, stack: Stack, workdir: Path) -> dict:
    """Upload a small CT/PET phantom pair, run a landmark pet-ct job to its end and return the job record."""
    pair = pet_ct_pair(np.random.default_rng(7))
    with stack.client() as client:
        ids = {}
        for role, image in (("fixed", pair.ct), ("moving", pair.pet)):
            path = write_nifti(image, workdir / f"{role}.nii.gz")
            part = (path.name, path.read_bytes(), "application/octet-stream")
            answer = client.post("/v1/images", files=[("files", part)])
            if answer.status_code != 201:
                msg = f"uploading the {role} phantom failed: {answer.status_code} {answer.text[:300]}"
                raise RuntimeError(msg)
            ids[role] = answer.json()["id"]
        params = {
            "method": "landmarks",
            "landmarks": {"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()},
        }
        created = client.post("/v1/jobs", json={"pipeline": "pet-ct", "inputs": ids, "params": params})
        if created.status_code != 202:
            msg = f"creating the job failed: {created.status_code} {created.text[:300]}"
            raise RuntimeError(msg)
        try:
            return wait_final(client, created.json()["id"], timeout_s=300)
        except TimeoutError as exc:
            alive = [proc.poll() is None for proc in stack.workers]
            msg = f"{exc}\nworker alive: {alive}\n--- worker log (tail) ---\n{stack.log('worker')[-3000:]}"
            raise RuntimeError(msg) from exc


@dataclass
class LoadPhase:
    """One batch of GETs: per-request latencies (s), answers by status, transport errors by type."""

    latencies_s: list[float] = field(default_factory=list)
    statuses: collections.Counter = field(default_factory=collections.Counter)
    errors: collections.Counter = field(default_factory=collections.Counter)
    wall_s: float = 0.0


async def _phase(client: httpx.AsyncClient, *, url: str, clients: int, total: int) -> LoadPhase:
    """``total`` GETs of ``url`` spread over ``clients`` concurrent tasks."""
    phase = LoadPhase()
    remaining = total

    async def one_client() -> None:
        nonlocal remaining
        while remaining > 0:
            remaining -= 1  # no await between the test and the decrement: tasks never overdraw
            start = time.perf_counter()
            try:
                response = await client.get(url)
            except httpx.HTTPError as exc:
                phase.errors[type(exc).__name__] += 1
                continue
            phase.latencies_s.append(time.perf_counter() - start)
            phase.statuses[response.status_code] += 1

    start = time.perf_counter()
    await asyncio.gather(*(one_client() for _ in range(clients)))
    phase.wall_s = time.perf_counter() - start
    return phase


async def _load(
    *, base_url: str, job_id: str, clients: int, requests: int, warmup: int, api_pid: int
) -> tuple[LoadPhase, Interval]:
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    headers = {"Authorization": f"Bearer {KEYS['alpha']}"}
    async with httpx.AsyncClient(base_url=base_url, headers=headers, limits=limits, timeout=60) as client:
        url = f"/v1/jobs/{job_id}"
        await _phase(client, url=url, clients=clients, total=warmup)
        first = snapshot(api_pid)
        measured = await _phase(client, url=url, clients=clients, total=requests)
        return measured, Interval.between(first, snapshot(api_pid))


def get_under_load(
    *, stack: Stack, job_id: str, clients: int, requests: int, warmup: int
) -> tuple[LoadPhase, Interval]:
    """The measured phase of GET /v1/jobs/{id} under ``clients`` concurrent clients, and its CPU figures."""
    return asyncio.run(
        _load(
            base_url=stack.base_url,
            job_id=job_id,
            clients=clients,
            requests=requests,
            warmup=warmup,
            api_pid=stack.api.pid,
        )
    )


# ------------------------------------------------------------------------------------------ report


def machine_facts() -> list[tuple[str, str]]:
    cpu_model = next(
        (
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        ),
        "unknown",
    )
    mem_kib = int(
        next(line.split()[1] for line in Path("/proc/meminfo").read_text().splitlines() if line.startswith("MemTotal:"))
    )
    return [
        ("nproc (usable cores)", f"{len(os.sched_getaffinity(0))} (os.cpu_count {os.cpu_count()})"),
        ("cpu", cpu_model),
        ("memory", f"{mem_kib / MIB:.1f} GiB"),
        ("python / kernel", f"{platform.python_version()} ({platform.python_implementation()}) / {platform.release()}"),
        ("uvicorn / httpx", f"{uvicorn.__version__} / {httpx.__version__}"),
    ]


def print_table(title: str, rows: list[tuple[str, str, str]]) -> None:
    print(f"\n{title}")
    width = max(len(name) for name, _, _ in rows)
    vwidth = max(len(value) for _, value, _ in rows)
    for name, value, unit in rows:
        print(f"  {name:<{width}}  {value:>{vwidth}}  {unit}")


def upload_rows(up: UploadFigures, *, file_bytes: int, write_s: float) -> list[tuple[str, str, str]]:
    mb = up.body_bytes / 1e6
    total_s = up.stream.seconds + up.after.seconds
    return [
        ("file (float32 noise, 512x512xN, 1 MiB slices)", f"{file_bytes}", "bytes"),
        ("file written in", f"{write_s:.1f}", "s"),
        ("answer", f"{up.status} {up.detail}", ""),
        ("request body", f"{up.body_bytes}", "bytes"),
        ("streaming phase (start -> last byte sent)", f"{up.stream.seconds:.2f}", "s"),
        ("throughput, streaming phase", f"{mb / up.stream.seconds:.1f}", "MB/s"),
        ("after last byte (validation + canonical copy)", f"{up.after.seconds:.2f}", "s"),
        ("whole request (start -> 201)", f"{total_s:.2f}", "s"),
        ("throughput, whole request", f"{mb / total_s:.1f}", "MB/s"),
        ("API RSS at request start (base)", f"{up.rss_base_mib:.1f}", "MiB"),
        (
            "API peak RSS, streaming phase",
            f"{up.rss_peak_stream_mib:.1f}",
            f"MiB (+{up.rss_peak_stream_mib - up.rss_base_mib:.1f} over base)",
        ),
        (
            "API peak RSS, whole request",
            f"{up.rss_peak_total_mib:.1f}",
            f"MiB (+{up.rss_peak_total_mib - up.rss_base_mib:.1f} over base)",
        ),
        ("API RSS right after the 201", f"{up.rss_after_mib:.1f}", "MiB"),
        (f"API RSS {RSS_SETTLE_S:.0f} s after the 201", f"{up.rss_later_mib:.1f}", "MiB"),
        ("API VmHWM (exact peak since start)", f"{up.api_hwm_mib:.1f}", "MiB"),
        ("RSS samples (every 20 ms)", f"{up.samples}", ""),
        *up.stream.cpu_rows("streaming"),
        *up.after.cpu_rows("after last byte"),
    ]


def load_rows(phase: LoadPhase, interval: Interval, *, clients: int, warmup: int) -> list[tuple[str, str, str]]:
    answered = sum(phase.statuses.values())
    bad = {code: n for code, n in phase.statuses.items() if code != 200}
    rows = [
        ("concurrent clients / connection limit", f"{clients}", ""),
        ("warm-up requests (not counted)", f"{warmup}", ""),
        ("requests counted", f"{answered + sum(phase.errors.values())}", ""),
        ("200 answers", f"{phase.statuses.get(200, 0)}", ""),
        ("other answers", f"{dict(sorted(bad.items())) or 0}", "status: count"),
        ("transport errors", f"{dict(phase.errors) or 0}", "type: count"),
        ("wall time", f"{phase.wall_s:.2f}", "s"),
        ("throughput (answers / wall time)", f"{answered / phase.wall_s:.0f}", "requests/s"),
    ]
    if phase.latencies_s:
        lat = np.asarray(phase.latencies_s) * 1000
        rows += [
            (f"latency {name}", f"{np.percentile(lat, q):.1f}", "ms")
            for name, q in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))
        ]
    if answered:
        rows.append(("API CPU per answer", f"{1000 * interval.api_cpu_s / answered:.2f}", "ms"))
    return rows + interval.cpu_rows("GET load") + [("API RSS at the end", f"{interval.end_rss_kib / 1024:.1f}", "MiB")]


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


# -------------------------------------------------------------------------------------------- main


def run_benchmark(*, size_mb: int, clients: int, requests: int, warmup: int) -> None:
    """Start the stack in a temporary folder, run both measurements, print the tables, clean everything up."""
    load_at_start = loadavg()
    root = Path(tempfile.mkdtemp(prefix="registrar-bench-uploads-"))
    stack = None
    try:
        big = root / "noise.nii"
        print(f"writing {size_mb} MiB of float32 noise to {big} ...", flush=True)
        start = time.perf_counter()
        sha = write_noise_nifti(path=big, slices=size_mb, seed=SEED)
        write_s = time.perf_counter() - start
        file_bytes = big.stat().st_size
        stack = Stack(
            data_dir=root / "data",
            broker_url="embedded",
            extra_env={
                "REGISTRAR_MAX_UPLOAD_BYTES": str(file_bytes + 16 * MIB),
                "REGISTRAR_MAX_VOXELS": str(max(SLICE_XY * SLICE_XY * size_mb, 1024**3)),
            },
        )
        print("starting the API and one worker ...", flush=True)
        stack.start_api()
        stack.start_worker()
        # First, so the big upload meets a warm API (the first upload imports SimpleITK and numpy).
        print("running a landmark pet-ct job on a small phantom ...", flush=True)
        job = finished_landmark_job(stack=stack, workdir=root)
        print(f"uploading {file_bytes} bytes to {stack.base_url}/v1/images ...", flush=True)
        up = upload_streamed(stack=stack, path=big, expected_sha256=sha, expected_size=[SLICE_XY, SLICE_XY, size_mb])
        big.unlink()
        print(
            f"GET /v1/jobs/{job['id']} ({job['status']}): {warmup} + {requests} requests, {clients} clients ...",
            flush=True,
        )
        phase, interval = get_under_load(
            stack=stack, job_id=job["id"], clients=clients, requests=requests, warmup=warmup
        )
        own_hwm = rss_kib(os.getpid(), field_name="VmHWM") / 1024
        print_table(
            "machine",
            [(name, value, "") for name, value in machine_facts()]
            + [("load average at start / end (1, 5, 15 min)", f"{load_at_start} / {loadavg()}", "")],
        )
        print_table(
            f"upload of a {size_mb} MiB NIfTI (POST /v1/images, streamed multipart, one client)",
            upload_rows(up, file_bytes=file_bytes, write_s=write_s)
            + [("benchmark process VmHWM (whole run)", f"{own_hwm:.1f}", "MiB")],
        )
        print_table(
            f"GET /v1/jobs/{{id}} under load (job {job['status']}, SQLite, embedded broker)",
            load_rows(phase, interval, clients=clients, warmup=warmup),
        )
    finally:
        if stack is not None:
            stack.stop()
        shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size-mb", type=int, default=1024, help="voxel data in MiB (512x512 float32 slices of 1 MiB)")
    ap.add_argument("--clients", type=int, default=100, help="concurrent GET clients and connection limit")
    ap.add_argument("--requests", type=int, default=5000, help="GET requests counted")
    ap.add_argument("--warmup", type=int, default=200, help="GET requests sent first and not counted")
    args = ap.parse_args()
    for name in ("size_mb", "clients", "requests"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.warmup < 0:
        ap.error(f"--warmup must be at least 0, got {args.warmup}")
    run_benchmark(size_mb=args.size_mb, clients=args.clients, requests=args.requests, warmup=args.warmup)


if __name__ == "__main__":
    main()
