"""Service-level benchmark: GET /v1/jobs/{id} under external load (hey) beside /healthz, and a streamed 1 GiB upload.

Usage (from the repo root): ``.venv/bin/python benchmarks/uploads.py [--size-mb 1024] [--connections 100]
[--requests 5000] [--rounds 3] [--rate 200] [--paced-s 10] [--phases 10] [--api-workers 1]
[--postgres [ADMIN_DSN]] [--json out.json]``
(About 860 lines: the upload measurement and the read measurements share one service stack, its
RSS and CPU sampling and the report.)

It starts the real service as the integration tests do (``tests.integration.stack.Stack``: the API
``registrar serve --no-worker`` plus one Celery worker, embedded broker, SQLite — or, with
``--postgres``, a temporary database on that PostgreSQL server, dropped at the end — and a temporary
data folder), all on 127.0.0.1, runs a landmark pet-ct job on a small phantom to its end, and measures
with Debian's ``hey`` (a Go load generator: the load does not come from a Python process competing
for the API's GIL):

1. Closed loop. ``--rounds`` alternating runs of ``--requests`` GETs of ``/healthz`` (the baseline:
   the HTTP stack and middleware, no database) and of the job over ``--connections`` keep-alive
   connections, after one warm-up run of each. Requests/s = answers / (first request start → last
   answer); the median round is compared with the median ``/healthz`` round as a ratio.
2. Paced, idle. ``--rate`` requests/s in total (hey's per-connection ``-q`` = rate / connections) for
   ``--paced-s`` seconds, ``/healthz`` then the job: latency p50/p99 per request (hey's response
   time: connect, write, wait and read), percentiles by linear interpolation (numpy's default).
   Twice: once by one hey, whose connections all tick at the same instant (every 0.5 s the 100
   requests arrive together: pollers all in phase, the worst case), and once by ``--phases`` hey
   processes of connections / phases connections each, started a period / phases apart (pollers in
   spread phases, as independent clients polling a job are). Issue 13's p99 targets are checked
   against both.
3. Upload, with the paced job reads beside it. A float32 NIfTI-1 volume of 512×512×``size-mb`` voxels
   (one slice = 1 MiB, uniform noise from a fixed seed, so zlib cannot squeeze it) is written in
   16 MiB slabs into the temporary folder, then sent as ``POST /v1/images`` with a generator body that
   builds the multipart envelope around the file read in 1 MiB chunks (neither side holds the file in
   memory). While that request runs, paced job reads (in spread phases) go on in 2 s hey runs; the last may end up to 2 s
   after the 201. Throughput = body bytes / seconds from the request start (MB/s = 10^6 bytes/s),
   for the streaming phase (→ last byte sent) and the whole request (→ 201). The API's VmRSS is
   sampled every 20 ms; growth = peak over the whole request − RSS just before it.

Errors are requests hey sent without a 200 answer (transport errors and other statuses). Every figure
is printed with the load average before and after it and the API's CPU per answer: on a shared
machine the figures are only as good as those. ``--api-workers N`` runs N API processes
(``REGISTRAR_API_WORKERS``); CPU is then summed over them and, since RSS would be the supervisor's,
the upload is left out (give ``--size-mb 0``). Issue 13's targets are printed as met or MISSED;
``--json`` writes every figure.

Everything started is stopped and the temporary folder (the big file with it) deleted at the end,
also on an error or Ctrl-C.
"""

from __future__ import annotations

import argparse
import collections
import hashlib
import json
import os
import platform
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import httpx
import numpy as np
import psycopg
import uvicorn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.stack import KEYS, Stack, descendants, wait_final

SLICE_XY = 512  # a float32 slice of 512×512 voxels is exactly 1 MiB
SLAB_SLICES = 16  # slices generated and written at a time (16 MiB)
CHUNK = 1 << 20  # the client's read size for the upload body
NIFTI_VOX_OFFSET = 352  # 348-byte NIfTI-1 header + 4-byte (empty) extension flag
SAMPLE_INTERVAL_S = 0.02
RSS_SETTLE_S = 5.0
MIB = 1 << 20
NUMBA_CACHE = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "registrar" / "numba-bench"
SEED = 20261213
PG_ADMIN = "host=127.0.0.1 port=5432 user=postgres dbname=postgres"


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


def tree_cpu_seconds(pid: int) -> float:
    """:func:`cpu_seconds` of ``pid`` and every live descendant (the API processes of ``--api-workers``)."""
    total = 0.0
    for each in (pid, *descendants(pid)):
        try:
            total += cpu_seconds(each)
        except (FileNotFoundError, ProcessLookupError):
            pass  # exited between the listing and the read
    return total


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


# ---------------------------------------------------------------------------------------- hey load

#: Debian's ``hey`` (HTTP load generator, Go): the load comes from outside the Python process measured.
HEY = "hey"


@dataclass
class HeyRun:
    """One ``hey`` run against one path: per-request latencies (ms), answers by status, lost requests.

    ``hey -o csv`` writes one row per answered request (transport errors are left out, so ``sent -
    answered`` are errors); latency is hey's ``response-time`` (connect + write + wait + read).
    """

    path: str
    connections: int
    rate_per_s: float | None  # None: closed loop (each connection sends its next request at once)
    phases: int  # paced: the connections' tickers in this many evenly spread phases (1: all together)
    sent: int
    latencies_ms: np.ndarray
    offsets_s: np.ndarray  # request start, seconds after hey started
    statuses: collections.Counter
    wall_s: float
    api_cpu_s: float
    load_before: str
    load_after: str

    @property
    def answered(self) -> int:
        return len(self.latencies_ms)

    @property
    def errors(self) -> int:
        """Transport errors and answers other than 200."""
        return self.sent - self.statuses.get(200, 0)

    @property
    def requests_per_s(self) -> float:
        return self.answered / self.wall_s if self.wall_s > 0 else 0.0

    def percentile_ms(self, q: float) -> float:
        return float(np.percentile(self.latencies_ms, q)) if self.answered else float("nan")

    def summary(self) -> dict:
        return {
            "path": self.path,
            "connections": self.connections,
            "rate_per_s": self.rate_per_s,
            "phases": self.phases,
            "sent": self.sent,
            "answered": self.answered,
            "errors": self.errors,
            "statuses": {str(code): n for code, n in sorted(self.statuses.items())},
            "wall_s": round(self.wall_s, 3),
            "requests_per_s": round(self.requests_per_s, 1),
            "p50_ms": round(self.percentile_ms(50), 2),
            "p99_ms": round(self.percentile_ms(99), 2),
            "max_ms": round(self.percentile_ms(100), 2),
            "api_cpu_ms_per_answer": round(1000 * self.api_cpu_s / self.answered, 3) if self.answered else None,
            "load_average_before": self.load_before,
            "load_average_after": self.load_after,
        }


def hey(
    *,
    base_url: str,
    path: str,
    api_pid: int,
    requests: int,
    connections: int,
    rate_per_s: float | None = None,
    phases: int = 1,
) -> HeyRun:
    """Run ``hey`` for ``requests`` GETs of ``path`` over ``connections`` keep-alive connections.

    ``rate_per_s`` paces the whole run (hey's ``-q`` is per connection: rate / connections each);
    without it the run is closed-loop. hey sends ``requests // connections`` per connection.

    One paced hey starts every connection's ticker at the same instant, so its ``connections``
    requests arrive together, once per period (connections / rate seconds): pollers all in phase,
    the worst case. ``phases`` > 1 splits the connections over that many hey processes started
    ``period / phases`` apart — pollers in ``phases`` evenly spread phases, as independent clients
    polling a job are — and merges their rows (offsets measured from the first one's start).
    """
    if connections % phases or requests % phases:
        msg = f"{connections} connections and {requests} requests do not split into {phases} phases"
        raise ValueError(msg)
    command = [HEY, "-n", str(requests // phases), "-c", str(connections // phases), "-t", "30", "-o", "csv"]
    command += ["-H", f"Authorization: Bearer {KEYS['alpha']}"]
    if rate_per_s is not None:
        command += ["-q", f"{rate_per_s / connections:g}"]
    period_s = connections / rate_per_s if rate_per_s else 0.0
    load_before, cpu_before = loadavg(), tree_cpu_seconds(api_pid)
    start = time.perf_counter()
    launched = []
    for phase in range(phases):
        time.sleep(max(0.0, start + phase * period_s / phases - time.perf_counter()))
        launched.append(
            (
                time.perf_counter() - start,
                subprocess.Popen([*command, base_url + path], stdout=subprocess.PIPE, text=True),
            )
        )
    rows = []
    for offset_s, proc in launched:
        out, _ = proc.communicate()
        if proc.returncode:
            raise subprocess.CalledProcessError(proc.returncode, command)
        for line in out.splitlines()[1:]:
            if line.strip():
                row = line.split(",")
                rows.append((float(row[0]) * 1000, float(row[7]) + offset_s, int(row[6])))
    wall = time.perf_counter() - start
    latencies = np.array([row[0] for row in rows])
    offsets = np.array([row[1] for row in rows])
    if rows:  # hey's own span: first request start to last answer (its start-up is not load)
        wall = float(np.max(offsets + latencies / 1000) - np.min(offsets))
    return HeyRun(
        path=path,
        connections=connections,
        rate_per_s=rate_per_s,
        phases=phases,
        sent=(requests // connections) * connections,
        latencies_ms=latencies,
        offsets_s=offsets,
        statuses=collections.Counter(row[2] for row in rows),
        wall_s=wall,
        api_cpu_s=tree_cpu_seconds(api_pid) - cpu_before,
        load_before=load_before,
        load_after=loadavg(),
    )


def merged(runs: list[HeyRun]) -> HeyRun:
    """Several paced runs of one path as one (the chunks of the during-upload measurement)."""
    first = runs[0]
    return HeyRun(
        path=first.path,
        connections=first.connections,
        rate_per_s=first.rate_per_s,
        phases=first.phases,
        sent=sum(r.sent for r in runs),
        latencies_ms=np.concatenate([r.latencies_ms for r in runs]),
        offsets_s=np.concatenate([r.offsets_s for r in runs]),
        statuses=sum((r.statuses for r in runs), collections.Counter()),
        wall_s=sum(r.wall_s for r in runs),
        api_cpu_s=sum(r.api_cpu_s for r in runs),
        load_before=first.load_before,
        load_after=runs[-1].load_after,
    )


@dataclass
class ReadFigures:
    """The read measurements: closed loop and paced, each beside ``/healthz`` measured the same way."""

    closed_job: list[HeyRun]
    closed_healthz: list[HeyRun]
    paced_job: HeyRun  # one hey: the pollers all in phase
    paced_healthz: HeyRun
    paced_job_phased: HeyRun  # ``phases`` hey processes: the pollers in spread phases
    paced_healthz_phased: HeyRun
    paced_during_upload: HeyRun | None = None  # in spread phases


def measure_reads(
    *,
    stack: Stack,
    job_id: str,
    connections: int,
    requests: int,
    rounds: int,
    rate: float,
    paced_s: float,
    phases: int,
) -> ReadFigures:
    """Closed-loop rounds (``/healthz`` then the job, alternating, after one warm-up each) and paced runs,
    the pollers all in phase and in ``phases`` spread phases."""
    pid = stack.api.pid
    job_path = f"/v1/jobs/{job_id}"
    run = partial(hey, base_url=stack.base_url, api_pid=pid, connections=connections)
    for path in ("/healthz", job_path):
        run(path=path, requests=max(connections, requests // 5))  # warm-up, not counted
    closed_job, closed_healthz = [], []
    for _ in range(rounds):
        closed_healthz.append(run(path="/healthz", requests=requests))
        closed_job.append(run(path=job_path, requests=requests))
    paced_n = int(rate * paced_s)
    paced_healthz = run(path="/healthz", requests=paced_n, rate_per_s=rate)
    paced_job = run(path=job_path, requests=paced_n, rate_per_s=rate)
    paced_healthz_phased = run(path="/healthz", requests=paced_n, rate_per_s=rate, phases=phases)
    paced_job_phased = run(path=job_path, requests=paced_n, rate_per_s=rate, phases=phases)
    return ReadFigures(closed_job, closed_healthz, paced_job, paced_healthz, paced_job_phased, paced_healthz_phased)


def paced_while(
    *, stack: Stack, job_id: str, connections: int, rate: float, phases: int, busy: threading.Thread, chunk_s: float
) -> HeyRun:
    """Paced GETs of the job (pollers in ``phases`` phases) in ``chunk_s`` runs for as long as ``busy`` is alive."""
    runs = []
    while busy.is_alive():
        runs.append(
            hey(
                base_url=stack.base_url,
                path=f"/v1/jobs/{job_id}",
                api_pid=stack.api.pid,
                requests=int(rate * chunk_s),
                connections=connections,
                rate_per_s=rate,
                phases=phases,
            )
        )
    if not runs:
        msg = "the upload ended before the paced reads began; use a larger --size-mb"
        raise RuntimeError(msg)
    return merged(runs)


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


def median_run(runs: list[HeyRun]) -> HeyRun:
    """The round with the median closed-loop rate (the rounds' spread is printed beside it)."""
    return sorted(runs, key=lambda r: r.requests_per_s)[len(runs) // 2]


def ratio(value: float, baseline: float) -> str:
    return f"{value / baseline:.2f}x" if baseline else "n/a"


def hey_row(label: str, run: HeyRun, baseline: HeyRun | None, *, closed: bool) -> tuple[str, str, str]:
    """One table row: rate (closed loop) or p50/p99 (paced), errors, ratio to the baseline, load average."""
    if closed:
        value, unit = f"{run.requests_per_s:.0f}", "requests/s"
        if baseline is not None:
            unit += f" ({ratio(run.requests_per_s, baseline.requests_per_s)} of /healthz)"
    else:
        value, unit = f"{run.percentile_ms(50):.1f} / {run.percentile_ms(99):.1f}", "ms p50 / p99"
        if baseline is not None:
            unit += f" (p99 {ratio(run.percentile_ms(99), baseline.percentile_ms(99))} of the baseline's)"
    cpu = f"{1000 * run.api_cpu_s / run.answered:.2f}" if run.answered else "n/a"
    return (
        label,
        value,
        f"{unit}; {run.errors} errors of {run.sent}; API CPU {cpu} ms/answer; load {run.load_before} -> {run.load_after}",
    )


def read_rows(reads: ReadFigures) -> list[tuple[str, str, str]]:
    phases = reads.paced_job_phased.phases
    job, health = median_run(reads.closed_job), median_run(reads.closed_healthz)
    spread = lambda runs: "/".join(f"{r.requests_per_s:.0f}" for r in runs)  # noqa: E731
    rows = [
        hey_row("closed loop, GET /v1/jobs/{id}", job, health, closed=True),
        hey_row("closed loop, GET /healthz (baseline)", health, None, closed=True),
        (
            "closed loop, every round (job / healthz)",
            f"{spread(reads.closed_job)} / {spread(reads.closed_healthz)}",
            "requests/s",
        ),
        hey_row(
            f"paced, idle, pollers in {phases} phases, GET /v1/jobs/{{id}}",
            reads.paced_job_phased,
            reads.paced_healthz_phased,
            closed=False,
        ),
        hey_row(
            f"paced, idle, in {phases} phases, GET /healthz (baseline)", reads.paced_healthz_phased, None, closed=False
        ),
        hey_row("paced, idle, all in phase, GET /v1/jobs/{id}", reads.paced_job, reads.paced_healthz, closed=False),
        hey_row("paced, idle, all in phase, GET /healthz (baseline)", reads.paced_healthz, None, closed=False),
    ]
    if reads.paced_during_upload is not None:
        rows.append(
            hey_row(
                f"paced, during the upload, in {phases} phases, GET /v1/jobs/{{id}}",
                reads.paced_during_upload,
                reads.paced_job_phased,
                closed=False,
            )
        )
    return rows


#: Issue 13's targets: (name, measured value getter, comparison, target).
def targets(reads: ReadFigures, up: UploadFigures | None) -> list[dict]:
    job = median_run(reads.closed_job)
    checks = [
        ("closed loop, 100 connections (requests/s)", job.requests_per_s, ">=", 1000.0),
        ("paced 200/s p99, idle, pollers in spread phases (ms)", reads.paced_job_phased.percentile_ms(99), "<=", 20.0),
        ("paced 200/s p99, idle, pollers all in phase (ms)", reads.paced_job.percentile_ms(99), "<=", 20.0),
    ]
    if reads.paced_during_upload is not None:
        checks.append(
            (
                "paced 200/s p99, during the upload, spread phases (ms)",
                reads.paced_during_upload.percentile_ms(99),
                "<=",
                80.0,
            )
        )
    runs = [*reads.closed_job, reads.paced_job, reads.paced_job_phased]
    runs += [reads.paced_during_upload] if reads.paced_during_upload else []
    checks.append(("errors (all job reads)", float(sum(r.errors for r in runs)), "<=", 0.0))
    if up is not None:
        total_s = up.stream.seconds + up.after.seconds
        checks.append(("upload, whole request (MB/s)", up.body_bytes / 1e6 / total_s, ">=", 200.0))
        checks.append(("API RSS growth during the upload (MiB)", up.rss_peak_total_mib - up.rss_base_mib, "<=", 256.0))
    return [
        {
            "target": name,
            "measured": round(value, 2),
            "goal": f"{op} {goal:g}",
            "met": value >= goal if op == ">=" else value <= goal,
        }
        for name, value, op, goal in checks
    ]


def postgres_url(admin_dsn: str, database: str) -> str:
    """The SQLAlchemy URL of ``database`` on the server of the libpq DSN ``admin_dsn``."""
    info = psycopg.conninfo.conninfo_to_dict(admin_dsn)
    user = info.get("user", "postgres")
    password = f":{info['password']}" if info.get("password") else ""
    return f"postgresql+psycopg://{user}{password}@{info.get('host', '127.0.0.1')}:{info.get('port', 5432)}/{database}"


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


# -------------------------------------------------------------------------------------------- main


def upload_summary(up: UploadFigures) -> dict:
    total_s = up.stream.seconds + up.after.seconds
    return {
        "status": up.status,
        "detail": up.detail,
        "body_bytes": up.body_bytes,
        "streaming_s": round(up.stream.seconds, 2),
        "after_last_byte_s": round(up.after.seconds, 2),
        "whole_request_s": round(total_s, 2),
        "whole_request_mb_per_s": round(up.body_bytes / 1e6 / total_s, 1),
        "streaming_mb_per_s": round(up.body_bytes / 1e6 / up.stream.seconds, 1),
        "rss_base_mib": round(up.rss_base_mib, 1),
        "rss_growth_mib": round(up.rss_peak_total_mib - up.rss_base_mib, 1),
        "rss_5s_after_mib": round(up.rss_later_mib, 1),
        "api_vmhwm_mib": round(up.api_hwm_mib, 1),
    }


def run_benchmark(args: argparse.Namespace) -> dict:
    """Start the stack in a temporary folder, run every measurement, print the tables; returns the JSON summary.

    Everything is stopped and the temporary folder (the big file with it) deleted at the end.
    """
    load_at_start = loadavg()
    root = Path(tempfile.mkdtemp(prefix="registrar-bench-uploads-"))
    stack = None
    up = None
    database = f"registrar_bench_{uuid.uuid4().hex[:8]}" if args.postgres else None
    try:
        big = root / "noise.nii"
        file_bytes = 0
        if args.size_mb:
            print(f"writing {args.size_mb} MiB of float32 noise to {big} ...", flush=True)
            start = time.perf_counter()
            sha = write_noise_nifti(path=big, slices=args.size_mb, seed=SEED)
            write_s = time.perf_counter() - start
            file_bytes = big.stat().st_size
        database_url = None
        if database:
            with psycopg.connect(args.postgres, autocommit=True) as conn:
                conn.execute(f'CREATE DATABASE "{database}"')
            database_url = postgres_url(args.postgres, database)
        stack = Stack(
            data_dir=root / "data",
            broker_url="embedded",
            database_url=database_url,
            extra_env={
                "REGISTRAR_MAX_UPLOAD_BYTES": str(file_bytes + 16 * MIB),
                "REGISTRAR_MAX_VOXELS": str(max(SLICE_XY * SLICE_XY * args.size_mb, 1024**3)),
                "REGISTRAR_REAPER_INTERVAL_S": "10",  # the default (the test stack's reaper runs every second)
                "REGISTRAR_API_WORKERS": str(args.api_workers),
                # compiled kernels kept across runs (a cold cache costs the worker minutes of compiling)
                "NUMBA_CACHE_DIR": str(NUMBA_CACHE),
            },
        )
        print("starting the API and one worker ...", flush=True)
        stack.start_api()
        stack.start_worker()
        # First, so the big upload meets a warm API (the first upload imports SimpleITK and numpy).
        print("running a landmark pet-ct job on a small phantom ...", flush=True)
        job = finished_landmark_job(stack=stack, workdir=root)
        print(f"hey: GET /v1/jobs/{job['id']} ({job['status']}) and /healthz ...", flush=True)
        reads = measure_reads(
            stack=stack,
            job_id=job["id"],
            connections=args.connections,
            requests=args.requests,
            rounds=args.rounds,
            rate=args.rate,
            paced_s=args.paced_s,
            phases=args.phases,
        )
        if args.size_mb:
            print(f"uploading {file_bytes} bytes with paced reads beside it ...", flush=True)
            box: list[UploadFigures] = []
            uploader = threading.Thread(
                target=lambda: box.append(
                    upload_streamed(
                        stack=stack, path=big, expected_sha256=sha, expected_size=[SLICE_XY, SLICE_XY, args.size_mb]
                    )
                ),
                name="upload",
            )
            uploader.start()
            reads.paced_during_upload = paced_while(
                stack=stack,
                job_id=job["id"],
                connections=args.connections,
                rate=args.rate,
                phases=args.phases,
                busy=uploader,
                chunk_s=2.0,
            )
            uploader.join()
            big.unlink()
            if not box:
                msg = "the upload failed (see the traceback above)"
                raise RuntimeError(msg)
            up = box[0]
        print_table(
            "machine",
            [(name, value, "") for name, value in machine_facts()]
            + [("load average at start / end (1, 5, 15 min)", f"{load_at_start} / {loadavg()}", "")],
        )
        print_table(
            f"reads with hey ({args.connections} connections; paced at {args.rate:g}/s in total)",
            read_rows(reads),
        )
        if up is not None:
            print_table(
                f"upload of a {args.size_mb} MiB NIfTI (POST /v1/images, streamed multipart, one client)",
                upload_rows(up, file_bytes=file_bytes, write_s=write_s),
            )
        checks = targets(reads, up)
        print_table(
            "targets (issue 13)",
            [(c["target"], f"{c['measured']:g}", f"{c['goal']}: {'met' if c['met'] else 'MISSED'}") for c in checks],
        )
        runs = {
            "closed_loop_job": [r.summary() for r in reads.closed_job],
            "closed_loop_healthz": [r.summary() for r in reads.closed_healthz],
            "paced_idle_job": reads.paced_job.summary(),
            "paced_idle_healthz": reads.paced_healthz.summary(),
            "paced_idle_job_phased": reads.paced_job_phased.summary(),
            "paced_idle_healthz_phased": reads.paced_healthz_phased.summary(),
        }
        if reads.paced_during_upload is not None:
            runs["paced_during_upload_job"] = reads.paced_during_upload.summary()
        return {
            "machine": dict(machine_facts()),
            "load_average_start_end": [load_at_start, loadavg()],
            "settings": {k: v for k, v in vars(args).items() if k != "json"},
            "reads": runs,
            "ratios": {
                "closed_loop_job_over_healthz": round(
                    median_run(reads.closed_job).requests_per_s / median_run(reads.closed_healthz).requests_per_s, 3
                ),
                "paced_idle_p99_job_over_healthz": round(
                    reads.paced_job.percentile_ms(99) / reads.paced_healthz.percentile_ms(99), 3
                ),
                "paced_idle_phased_p99_job_over_healthz": round(
                    reads.paced_job_phased.percentile_ms(99) / reads.paced_healthz_phased.percentile_ms(99), 3
                ),
                **(
                    {
                        "paced_p99_during_upload_over_idle": round(
                            reads.paced_during_upload.percentile_ms(99) / reads.paced_job_phased.percentile_ms(99), 3
                        )
                    }
                    if reads.paced_during_upload is not None
                    else {}
                ),
            },
            "upload": upload_summary(up) if up is not None else None,
            "targets": checks,
        }
    finally:
        if stack is not None:
            stack.stop()
        if database:
            with psycopg.connect(args.postgres, autocommit=True) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{database}" WITH (FORCE)')
        shutil.rmtree(root, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--size-mb", type=int, default=1024, help="upload size in MiB (512x512 float32 slices); 0: no upload"
    )
    ap.add_argument("--connections", type=int, default=100, help="hey connections (-c)")
    ap.add_argument("--requests", type=int, default=5000, help="requests per closed-loop run (-n)")
    ap.add_argument("--rounds", type=int, default=3, help="closed-loop rounds (job and /healthz alternating)")
    ap.add_argument("--rate", type=float, default=200.0, help="paced runs: requests/s over all connections")
    ap.add_argument("--paced-s", type=float, default=10.0, help="seconds of each idle paced run")
    ap.add_argument(
        "--phases", type=int, default=10, help="paced runs: hey processes the connections are spread over in phase"
    )
    ap.add_argument("--api-workers", type=int, default=1, help="API processes (REGISTRAR_API_WORKERS)")
    ap.add_argument(
        "--postgres",
        metavar="ADMIN_DSN",
        nargs="?",
        const=PG_ADMIN,
        help=f"PostgreSQL instead of SQLite: a temporary database on this server, dropped at the end (default {PG_ADMIN})",
    )
    ap.add_argument("--json", type=Path, help="also write the figures as JSON to this file")
    args = ap.parse_args()
    for name in ("connections", "requests", "rounds", "api_workers", "phases"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.size_mb < 0 or args.rate <= 0 or args.paced_s <= 0:
        ap.error("--size-mb must be >= 0, --rate and --paced-s positive")
    if args.api_workers > 1 and args.size_mb:
        ap.error("--api-workers > 1 measures reads only: give --size-mb 0 (RSS would be the supervisor's)")
    if (
        args.connections % args.phases
        or int(args.rate * args.paced_s) % args.phases
        or int(args.rate * 2) % args.phases
    ):
        ap.error("--phases must divide --connections and the paced runs' request counts (rate x seconds)")
    if shutil.which(HEY) is None:
        ap.error("needs Debian's hey on PATH (apt-get install hey)")
    figures = run_benchmark(args)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1) + "\n")
        print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
