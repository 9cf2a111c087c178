"""Fault campaign: jobs run while workers are SIGKILLed, Redis and PostgreSQL restart, the API dies mid-upload and
the data folder fills up; nothing may be lost.

``python benchmarks/faults.py [--faults none,sigkill,redis,postgres,api-upload,disk-full] [--jobs 50] [--kills 20]
[--workers 2] [--seed 0] [--outage-s 4] [--upload-mb 200] [--disk-mb 128] [--json out.json]``

Starts a private PostgreSQL (``initdb`` in a temporary folder; as the ``postgres`` user when run as root)
and a private Redis, both on 127.0.0.1 at free ports (``tests.integration.servers``), then for each row a new
database, the real API and ``--workers`` worker processes as the integration tests do
(``tests.integration.stack.Stack``), with a callback receiver. Every row runs ``--jobs`` landmark pet-ct jobs
(the disk-full row ``min(--jobs, 10)`` and one more) submitted once every worker has warmed its kernels
(cached in ``~/.cache/registrar/numba-faults``); the rows (``--faults``, default all, in this order):

- **none**: no fault, the baseline of the time ratio.
- **sigkill**: ``--kills`` SIGKILLs, each 0.5–3 s after the last, of a random worker's main process (the worker
  is restarted) or of one of its pool children (Celery starts another). Recovery: last finish after the last kill.
- **redis**: the jobs are submitted with no worker running, Redis (nothing persisted) is restarted, which drops
  every queued message, then the workers start; the reaper sends each queued job's message again from its row
  after 15 s. ``dropped``: messages in the queue at the restart. Recovery: last finish after the restart
  (includes the restarted workers' warm-up).
- **postgres**: once the first job has finished (the others running or queued), PostgreSQL stops (``pg_ctl stop -m
  fast``) for ``--outage-s`` seconds while a poller sends GET job, GET list, POST job and GET /readyz every 0.25 s
  (``jobs unfinished at stop``: not final then; ``requests``: how many it sent). ``answers 503``: the 503 problems
  it got (``database-unavailable``, ``not-ready``); ``other 5xx``: any other 5xx answer then or while the jobs were
  polled to their end (must be 0). Recovery: last finish after the restart.
- **api-upload**: while the jobs run, a ``--upload-mb`` MB NIfTI upload sends half its body and the API is SIGKILLed
  (``kill after s`` from the first submit, ``jobs unfinished at kill`` then); the API is started again (its start
  sweeps dead uploads' staging folders), then the same file is uploaded whole. ``staging left``: upload folders
  after the restart; ``images left``: image records the killed upload left; ``next upload``: the whole upload's
  status. Recovery: the API's restart until /readyz answers.
- **disk-full**: the data folder is a ``--disk-mb`` MiB tmpfs (mounted here, unmounted at the end; needs root).
  With the inputs uploaded, a filler file takes every free byte; then the jobs are submitted and three uploads
  tried. ``answers 507``: uploads refused with ``507 storage-full``; ``storage-full``: jobs that failed with that
  problem (the expected end: only those count as not lost); ``half written``: image folders without a record,
  staging folders, artifact sets of failed jobs and scratch folders left behind. Then the filler is deleted and
  one upload (``after``: its status) and one job (counted in ``jobs``, must succeed) run. Recovery: last finish
  after the space was freed.

Each row counts **lost**: jobs that did not reach their expected end (succeeded; failed with ``storage-full``
where the disk is full); **duplicated**: jobs with more than one stored artifact set or more than one delivered
callback of their final status; **callbacks lost**: final jobs whose callback never arrived (awaited up to
300 s after the last job ends, ``last_callback_after_s`` in the JSON); **max attempts** (the cap is
``REGISTRAR_JOB_MAX_ATTEMPTS``, 3); **time**: first submit to last finish, and its ratio to the baseline's.

The heartbeat timeout is 10 s and lost messages are re-sent after 15 s (production: 60 s and 120 s).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np
import psycopg
import redis
import SimpleITK as sitk

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.broker import QUEUE
from tests.integration.servers import PrivatePostgres, PrivateRedis, small_tmpfs
from tests.integration.stack import (
    SlowUpload,
    Stack,
    descendants,
    landmark_job,
    outage_answers,
    outage_problem,
    staging_folders,
    wait_final,
)

HEARTBEAT_TIMEOUT_S = 10
CT_SHAPE = (80, 192, 192)  # z, y, x: a job resamples and fuses for a second or more, room to be killed
REQUEUE_AFTER_S = 15  # lost run and callback messages are sent again after this
CALLBACK_WAIT_S = 300  # after the last job: restarted workers may still be warming their kernels
NUMBA_CACHE = Path.home() / ".cache" / "registrar" / "numba-faults"  # compiled kernels, kept between runs
FINAL = ("succeeded", "failed", "cancelled")
STORAGE_FULL = "urn:registrar:problem:storage-full"
DISK_FULL_JOBS = 10  # at most this many jobs meet the full disk


class Receiver(BaseHTTPRequestHandler):
    """Callback receiver: records ``(delivery id, job id, status)`` of every POST and answers 200."""

    received: list[tuple[str, str, str]] = []
    lock = threading.Lock()

    def do_POST(self) -> None:
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        with self.lock:
            type(self).received.append((self.headers["X-Registrar-Delivery"], body["id"], body["status"]))
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@dataclass
class Campaign:
    """What every row shares: the private servers, the command line and the callback receiver's port."""

    root: Path
    pg: PrivatePostgres
    rd: PrivateRedis
    args: argparse.Namespace
    receiver_port: int


def _pool_children(proc: subprocess.Popen) -> list[int]:
    """The worker main process's direct children (its pool processes)."""
    children = []
    for pid in descendants(proc.pid):
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == proc.pid:
            children.append(pid)
    return children


def _kill_one(stack: Stack, rng: random.Random) -> str:
    """SIGKILL a random worker's main process (and restart the worker) or one of its pool children."""
    alive = [p for p in stack.workers if p.poll() is None]
    victim = rng.choice(alive)
    children = _pool_children(victim)
    if children and rng.random() < 0.5:
        os.kill(rng.choice(children), signal.SIGKILL)
        return "pool"
    stack.kill_worker(victim)
    stack.start_worker()
    return "main"


def _outbox_rows(pg: PrivatePostgres, database: str, job_ids: list[str]) -> list[dict]:
    """The outbox rows and delivery attempts of ``job_ids`` (why a callback did not arrive)."""
    if not job_ids:
        return []
    with psycopg.connect(pg.dsn(database)) as conn:
        rows = conn.execute(
            "SELECT job_id, state, attempts, next_at, sent_at, created_at FROM callback_outbox WHERE job_id = ANY(%s)",
            (job_ids,),
        ).fetchall()
        tries = conn.execute(
            "SELECT job_id, attempt, response_status, error FROM deliveries WHERE job_id = ANY(%s)", (job_ids,)
        ).fetchall()
    names = ("job_id", "state", "attempts", "next_at", "sent_at", "created_at")
    out = [dict(zip(names, map(str, row), strict=True)) for row in rows]
    for row in out:
        row["deliveries"] = [list(map(str, t[1:])) for t in tries if t[0] == row["job_id"]]
    return out


def _wait_ready(stack: Stack, workers: int, timeout_s: float = 900) -> None:
    """Until ``workers`` pool children have warmed their kernels (``workers/*.ready``), so time is job time."""
    deadline = time.monotonic() + timeout_s
    while len(list((stack.data_dir / "workers").glob("*.ready"))) < workers:
        if time.monotonic() > deadline:
            raise TimeoutError("workers not ready")
        time.sleep(0.5)


@contextlib.contextmanager
def _stack(run: Campaign, name: str, *, workers: int, data_dir: Path | None = None, **env: str) -> Iterator[Stack]:
    """A new database ``name``, the emptied broker, the API and ``workers`` warm workers; all stopped after."""
    redis.Redis.from_url(run.rd.url).flushall()
    Receiver.received = []
    stack = Stack(
        data_dir=data_dir or run.root / name / "data",
        broker_url=run.rd.url,
        database_url=run.pg.create(name),
        extra_env={
            "REGISTRAR_HEARTBEAT_TIMEOUT_S": str(HEARTBEAT_TIMEOUT_S),
            "REGISTRAR_CALLBACK_ALLOWED_HOSTS": f"127.0.0.1:{run.receiver_port}",
            "REGISTRAR_REQUEUE_AFTER_S": str(REQUEUE_AFTER_S),
            "NUMBA_NUM_THREADS": "1",
            "NUMBA_CACHE_DIR": str(NUMBA_CACHE),
            **env,
        },
    )
    (run.root / name).mkdir(parents=True, exist_ok=True)
    stack.start_api()
    try:
        for _ in range(workers):
            stack.start_worker()
        _wait_ready(stack, workers)
        yield stack
    finally:
        stack.stop()


def _job_body(run: Campaign, client: httpx.Client, name: str) -> dict:
    """Upload the phantom pair; the body of a landmark pet-ct job on it, with the receiver as its callback."""
    body = landmark_job(client, run.root / name, CT_SHAPE, seed=run.args.seed)
    return {**body, "callback_url": f"http://127.0.0.1:{run.receiver_port}/hook"}


def _submit(client: httpx.Client, body: dict, n: int) -> list[str]:
    """Submit ``n`` jobs of ``body``; their ids (a refusal stops the campaign: nothing is a fault yet)."""
    ids = []
    for _ in range(n):
        created = client.post("/v1/jobs", json=body)
        if created.status_code != 202:
            raise RuntimeError(f"job refused: {created.status_code} {created.text}")
        ids.append(created.json()["id"])
    return ids


def _final_jobs(
    client: httpx.Client,
    job_ids: list[str],
    timeout_s: float,
    *,
    step: Callable[[], None] = lambda: time.sleep(0.5),
    answers: Counter | None = None,
) -> dict[str, dict]:
    """Poll every job until all are final or ``timeout_s`` passed; ``step`` runs between rounds (it waits, or
    injects the fault). Answers other than 200 keep the job's last record and are counted in ``answers``."""
    deadline = time.monotonic() + timeout_s
    jobs: dict[str, dict] = {job_id: {"status": "unknown", "attempts": 0, "finished_at": None} for job_id in job_ids}
    while True:
        for job_id in job_ids:
            answer = client.get(f"/v1/jobs/{job_id}")
            if answer.status_code == 200:
                jobs[job_id] = answer.json()
            elif answers is not None:
                answers[answer.status_code] += 1
        if all(job["status"] in FINAL for job in jobs.values()) or time.monotonic() > deadline:
            return jobs
        step()


def _expected(job: dict, disk_full: bool) -> bool:
    """Whether a job reached its expected end: succeeded, or failed with ``storage-full`` on a full disk."""
    if disk_full:
        return job["status"] == "failed" and (job.get("error") or {}).get("type") == STORAGE_FULL
    return job["status"] == "succeeded"


def _tally(
    run: Campaign,
    stack: Stack,
    name: str,
    fault: str,
    jobs: dict[str, dict],
    *,
    started: float,
    fault_end: float | None,
    full: frozenset[str] = frozenset(),
) -> dict:
    """The row's common columns from the jobs' final records (``full``: the jobs that met a full disk), once
    every final job's callback arrived or ``CALLBACK_WAIT_S`` passed. Times are Unix seconds."""
    final = {job_id: job for job_id, job in jobs.items() if job["status"] in FINAL}
    wait_callbacks = time.monotonic() + CALLBACK_WAIT_S
    while time.monotonic() < wait_callbacks and not set(final) <= {r[1] for r in Receiver.received}:
        time.sleep(0.5)
    callbacks_done = time.time()
    finished = [datetime.fromisoformat(j["finished_at"]).timestamp() for j in jobs.values() if j["finished_at"]]
    delivered: dict[str, set[str]] = {}
    for delivery_id, job_id, status in Receiver.received:
        if job_id in final and status == final[job_id]["status"]:
            delivered.setdefault(job_id, set()).add(delivery_id)
    succeeded = [job_id for job_id, job in final.items() if job["status"] == "succeeded"]
    sets = {j: len(list((stack.data_dir / "artifacts" / j).iterdir())) for j in succeeded}
    duplicated = [j for j in final if sets.get(j, 0) > 1 or len(delivered.get(j, ())) > 1]
    missing = [j for j in final if j not in delivered]
    return {
        "fault": fault,
        "jobs": len(jobs),
        "lost": sum(1 for job_id, job in jobs.items() if not _expected(job, job_id in full)),
        "duplicated": len(duplicated),
        "callbacks_lost": len(missing),
        "last_callback_after_s": round(callbacks_done - max(finished), 1) if finished else None,
        "callbacks_missing": _outbox_rows(run.pg, name, missing),
        "max_attempts": max(job["attempts"] for job in jobs.values()),
        "recovery_s": round(max(finished) - fault_end, 1) if fault_end and finished else None,
        "time_s": round(max(finished) - started, 1) if finished else None,
        "statuses": dict(Counter(job["status"] for job in jobs.values())),
        "extra": {},
    }


def sigkill_row(run: Campaign, kills: int) -> dict:
    """``--jobs`` jobs with ``kills`` random SIGKILLs of worker main and pool processes (0: the baseline)."""
    name = f"faults_kill{kills}_{int(time.time())}"
    rng = random.Random(run.args.seed)
    with _stack(run, name, workers=run.args.workers) as stack:
        client = stack.client()
        body = _job_body(run, client, name)
        started = time.time()
        job_ids = _submit(client, body, run.args.jobs)
        kinds: list[str] = []
        last_kill = [started]

        def kill_some() -> None:
            if len(kinds) < kills:
                time.sleep(rng.uniform(0.5, 3.0))
                kinds.append(_kill_one(stack, rng))
                last_kill[0] = time.time()
            else:
                time.sleep(0.5)

        jobs = _final_jobs(client, job_ids, run.args.timeout_s, step=kill_some)
        fault = f"{len(kinds)} SIGKILLs ({kinds.count('main')} main, {kinds.count('pool')} pool)" if kills else "none"
        return _tally(run, stack, name, fault, jobs, started=started, fault_end=last_kill[0] if kills else None)


def redis_row(run: Campaign) -> dict:
    """Jobs queued with no worker, Redis restarted (the queue is lost), then the workers start."""
    name = f"faults_redis_{int(time.time())}"
    with _stack(run, name, workers=0) as stack:
        client = stack.client()
        body = _job_body(run, client, name)
        started = time.time()
        job_ids = _submit(client, body, run.args.jobs)
        queued = redis.Redis.from_url(run.rd.url).lrange(QUEUE, 0, -1)
        dropped = {json.loads(message)["headers"]["id"] for message in queued}  # Celery task ids
        run.rd.stop()
        run.rd.start()
        restarted = time.time()
        for _ in range(run.args.workers):
            stack.start_worker()
        jobs = _final_jobs(client, job_ids, run.args.timeout_s)
        row = _tally(run, stack, name, "Redis restarted, jobs queued", jobs, started=started, fault_end=restarted)
        ran = set(re.findall(r"registrar\.run_job\[([0-9a-f-]+)\] received", stack.log("worker")))
        row["extra"] = {"dropped": len(dropped), "ran_dropped": len(ran & dropped)}
        return row


def postgres_row(run: Campaign) -> dict:
    """PostgreSQL stopped for ``--outage-s`` once the first job is done, a poller on four routes meanwhile."""
    name = f"faults_pg_{int(time.time())}"
    with _stack(run, name, workers=run.args.workers) as stack:
        client = stack.client()
        body = _job_body(run, client, name)
        started = time.time()
        job_ids = _submit(client, body, run.args.jobs)
        wait_final(client, job_ids[0])  # mid-run: the first job done, the others running or queued
        running = sum(1 for job in _final_jobs(client, job_ids, 0).values() if job["status"] not in FINAL)
        sent, problems, others = 0, 0, Counter[int]()
        run.pg.stop()
        down = time.monotonic()
        try:
            while time.monotonic() - down < run.args.outage_s:
                for route, answer in outage_answers(client, job_ids[-1], body):
                    sent += 1
                    if outage_problem(route, answer):
                        problems += 1
                    elif answer.status_code >= 500:
                        others[answer.status_code] += 1
                time.sleep(0.25)
        finally:
            run.pg.start()
        restarted = time.time()
        answers = Counter[int]()
        jobs = _final_jobs(client, job_ids, run.args.timeout_s, answers=answers)
        others.update({code: n for code, n in answers.items() if code >= 500})
        row = _tally(run, stack, name, "PostgreSQL stopped mid-run", jobs, started=started, fault_end=restarted)
        row["extra"] = {
            "outage_s": run.args.outage_s,
            "jobs_unfinished_at_stop": running,
            "requests": sent,
            "answers_503": problems,
            "other_5xx": sum(others.values()),
            "other_5xx_codes": dict(others),
        }
        return row


def _big_nifti(path: Path, megabytes: int) -> Path:
    """A plain float32 NIfTI of about ``megabytes`` MB (slices of 256², a smooth ramp plus noise)."""
    slices = max(1, megabytes * 10**6 // (256 * 256 * 4))
    noise = np.random.default_rng(0).normal(0, 5, (1, 256, 256)).astype(np.float32)
    image = sitk.GetImageFromArray(np.linspace(0, 100, slices, dtype=np.float32)[:, None, None] + noise)
    sitk.WriteImage(image, str(path))
    return path


def api_upload_row(run: Campaign) -> dict:
    """The API SIGKILLed while an upload is half received, started again; then the same upload whole."""
    name = f"faults_api_{int(time.time())}"
    big = _big_nifti(run.root / f"big-{run.args.upload_mb}.nii", run.args.upload_mb)
    limit = str(2 * big.stat().st_size)
    with _stack(run, name, workers=run.args.workers, REGISTRAR_MAX_UPLOAD_BYTES=limit) as stack:
        client = stack.client()
        body = _job_body(run, client, name)
        images_before = {image["id"] for image in client.get("/v1/images").json()["data"]}
        started = time.time()
        job_ids = _submit(client, body, run.args.jobs)
        half = big.stat().st_size // 2
        upload = SlowUpload(stack.base_url, dict(client.headers), big, half)
        upload.start()
        deadline = time.monotonic() + 120
        while sum(f.stat().st_size for d in staging_folders(stack.data_dir) for f in d.iterdir()) < half // 2:
            if time.monotonic() > deadline:
                raise TimeoutError("the upload never reached staging")
            time.sleep(0.05)
        running = sum(1 for job in _final_jobs(client, job_ids, 0).values() if job["status"] not in FINAL)
        assert stack.api is not None
        stack.api.send_signal(signal.SIGKILL)
        stack.api.wait(timeout=10)
        killed = time.time()
        upload.go.set()
        upload.join(timeout=60)
        stack.start_api()
        back = time.time()
        staging_left = len(staging_folders(stack.data_dir))
        client = stack.client()
        images_left = {image["id"] for image in client.get("/v1/images").json()["data"]} - images_before
        with big.open("rb") as fh:
            whole = client.post("/v1/images", files=[("files", (big.name, fh))], timeout=300)
        jobs = _final_jobs(client, job_ids, run.args.timeout_s)
        row = _tally(run, stack, name, "API SIGKILLed mid-upload", jobs, started=started, fault_end=None)
        row["recovery_s"] = round(back - killed, 1)
        row["extra"] = {
            "upload_mb": round(big.stat().st_size / 1e6),
            "killed_upload": f"{upload.response.status_code}" if upload.response else type(upload.error).__name__,
            "kill_after_s": round(killed - started, 1),
            "jobs_unfinished_at_kill": running,
            "staging_left": staging_left,
            "images_left": len(images_left),
            "next_upload": whole.status_code,
        }
        return row


def _problem(job: dict) -> str:
    """A job's error as ``type: detail`` (``-`` when it has none)."""
    error = job.get("error") or {}
    return f"{error.get('type', '-')}: {error.get('detail', '')}" if error else "-"


def _fill(path: Path) -> int:
    """Write zeros to ``path`` until its filesystem is full (ENOSPC); returns the bytes written."""
    written = 0
    block = bytes(1 << 16)
    with path.open("wb") as fh:
        try:
            while True:
                fh.write(block)
                fh.flush()
                written += len(block)
        except OSError as exc:
            if exc.errno != errno.ENOSPC:
                raise
    return written


def _half_written(data: Path, image_ids: set[str], failed: list[str]) -> int:
    """Leftovers of refused work: image folders no record names, staging folders, artifact sets of the
    ``failed`` jobs and scratch folders of any job."""
    images = data / "images"
    orphans = [p for p in images.iterdir() if p.name not in image_ids] if images.is_dir() else []
    artifacts = [p for j in failed if (data / "artifacts" / j).is_dir() for p in (data / "artifacts" / j).iterdir()]
    work = data / "work"
    scratch = list(work.iterdir()) if work.is_dir() else []
    return len(orphans) + len(staging_folders(data)) + len(artifacts) + len(scratch)


def disk_full_row(run: Campaign) -> dict:
    """Jobs and uploads on a full data folder (a small tmpfs), then one of each once the space is freed."""
    name = f"faults_disk_{int(time.time())}"
    small = _big_nifti(run.root / "small.nii", 2)
    with (
        small_tmpfs(run.root / name / "data", run.args.disk_mb << 20) as data,
        _stack(run, name, workers=run.args.workers, data_dir=data) as stack,
    ):
        client = stack.client()
        body = _job_body(run, client, name)
        filler = data / "filler"
        _fill(filler)
        started = time.time()
        full_ids = _submit(client, body, min(run.args.jobs, DISK_FULL_JOBS))
        refused = [client.post("/v1/images", files=[("files", (small.name, small.read_bytes()))]) for _ in range(3)]
        answers_507 = sum(1 for r in refused if r.status_code == 507 and r.json().get("type") == STORAGE_FULL)
        full_jobs = _final_jobs(client, full_ids, run.args.timeout_s)
        image_ids = {image["id"] for image in client.get("/v1/images").json()["data"]}
        failed = [job_id for job_id, job in full_jobs.items() if job["status"] == "failed"]
        half_written = _half_written(data, image_ids, failed)
        filler.unlink()
        freed = time.time()
        after = client.post("/v1/images", files=[("files", (small.name, small.read_bytes()))])
        (after_id,) = _submit(client, body, 1)
        jobs = {**full_jobs, **_final_jobs(client, [after_id], run.args.timeout_s)}
        row = _tally(
            run, stack, name, "data folder full", jobs, started=started, fault_end=freed, full=frozenset(full_ids)
        )
        row["extra"] = {
            "disk_mb": run.args.disk_mb,
            "answers_507": answers_507,
            "storage_full": sum(1 for job in full_jobs.values() if _expected(job, True)),
            "half_written": half_written,
            "after": f"upload {after.status_code}, job {jobs[after_id]['status']}",
            "full_errors": sorted({_problem(job) for job in full_jobs.values()}),
        }
        return row


ROWS: dict[str, Callable[[Campaign], dict]] = {
    "none": lambda run: sigkill_row(run, 0),
    "sigkill": lambda run: sigkill_row(run, run.args.kills),
    "redis": redis_row,
    "postgres": postgres_row,
    "api-upload": api_upload_row,
    "disk-full": disk_full_row,
}


def _fault_specific(extra: dict) -> str:
    """A row's fault-specific counts as ``key value`` pairs, for the tables (lists and dicts stay in the JSON)."""
    items = [(k, v) for k, v in extra.items() if not isinstance(v, list | dict)]
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in items)


def with_ratios(rows: list[dict]) -> list[dict]:
    """``rows`` with ``vs_baseline``: the time over the ``none`` row's, where that row ran with as many jobs."""
    base = next((r for r in rows if r["fault"] == "none"), None)

    def ratio(row: dict) -> float | None:
        if base is None or not base["time_s"] or not row["time_s"] or row["jobs"] != base["jobs"]:
            return None
        return round(row["time_s"] / base["time_s"], 2)

    return [{**row, "vs_baseline": ratio(row)} for row in rows]


def table(rows: list[dict]) -> str:
    """The campaign's Markdown table (rows from :func:`with_ratios`)."""
    lines = [
        "| fault | jobs | lost | duplicated | callbacks lost | max attempts | recovery (s) | time (s) | vs baseline "
        "| fault-specific |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        ratio = "-" if row["vs_baseline"] is None else f"{row['vs_baseline']:.2f}x"
        lines.append(
            f"| {row['fault']} | {row['jobs']} | {row['lost']} | {row['duplicated']} | {row['callbacks_lost']} | "
            f"{row['max_attempts']} | {row['recovery_s'] if row['recovery_s'] is not None else '-'} | "
            f"{row['time_s']} | {ratio} | {row['fault_specific'] or '-'} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--faults", default=",".join(ROWS), help=f"comma-separated rows of {', '.join(ROWS)}")
    parser.add_argument("--jobs", type=int, default=50)
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--outage-s", type=float, default=4.0, help="how long PostgreSQL stays down")
    parser.add_argument("--upload-mb", type=int, default=200, help="the upload the API dies under")
    parser.add_argument("--disk-mb", type=int, default=128, help="the full data folder's tmpfs")
    parser.add_argument("--timeout-s", type=float, default=1800)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    chosen = args.faults.split(",")
    unknown = set(chosen) - set(ROWS)
    if unknown:
        parser.error(f"unknown faults: {', '.join(sorted(unknown))} (choose from {', '.join(ROWS)})")
    root = Path(tempfile.mkdtemp(prefix="registrar-faults-"))
    root.chmod(0o755)  # the postgres user reaches its cluster folder inside
    server = ThreadingHTTPServer(("127.0.0.1", 0), Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    pg = PrivatePostgres(root / "postgres")
    rd = PrivateRedis(root)
    run = Campaign(root=root, pg=pg, rd=rd, args=args, receiver_port=server.server_port)
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    rows = []
    try:
        for fault in chosen:
            row = ROWS[fault](run)
            rows.append({**row, "fault_specific": _fault_specific(row["extra"])})
            print(table(with_ratios(rows)).splitlines()[-1], flush=True)
    finally:
        server.shutdown()
        rd.stop()
        pg.stop()
        shutil.rmtree(root, ignore_errors=True)
    load_end = " ".join(Path("/proc/loadavg").read_text().split()[:3])
    print(f"\nfault campaign, {args.jobs} jobs, {args.workers} workers, load {load} -> {load_end}")
    rows = with_ratios(rows)
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps({"load": load, "load_end": load_end, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
