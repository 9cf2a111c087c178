"""Fault campaign: jobs run while random SIGKILLs hit worker main and pool processes; nothing may be lost.

``python benchmarks/faults.py [--jobs 50] [--kills 20] [--workers 2] [--seed 0] [--json out.json]``

Starts a private PostgreSQL (``initdb`` in a temporary folder; as the ``postgres`` user when run as root)
and a private Redis, both on 127.0.0.1 at free ports, then the real API and ``--workers`` worker processes
as the integration tests do (``tests.integration.stack.Stack``), with a callback receiver. The same
``--jobs`` landmark pet-ct jobs run twice in this process: with no fault (the baseline), then with
``--kills`` SIGKILLs, each 0.5–3 s after the last, of a random worker's main process (the worker is restarted)
or of one of its pool children (Celery starts another). Each row counts:

- **lost**: jobs that did not succeed; **duplicated**: jobs with more than one stored artifact set or more
  than one delivered success callback; **callbacks lost**: succeeded jobs whose callback never arrived;
- **max attempts** (the cap is ``REGISTRAR_JOB_MAX_ATTEMPTS``, 3); **recovery**: the last job's finish
  after the last kill; **time**: first submit to last finish, and its ratio to the baseline's.

The heartbeat timeout is 10 s and lost messages are re-sent after 15 s (production: 60 s and 120 s). Jobs
are submitted once every worker has warmed its kernels (cached in ``~/.cache/registrar/numba-faults``);
callbacks are awaited up to 300 s after the last job ends (``last_callback_after_s`` in the JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import psycopg
import redis

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.integration.data import pet_ct_pair, write_nifti
from tests.integration.servers import PrivatePostgres, PrivateRedis
from tests.integration.stack import Stack, descendants

HEARTBEAT_TIMEOUT_S = 10
CT_SHAPE = (80, 192, 192)  # z, y, x: a job resamples and fuses for a second or more, room to be killed
REQUEUE_AFTER_S = 15  # lost run and callback messages are sent again after this
CALLBACK_WAIT_S = 300  # after the last job: restarted workers may still be warming their kernels
NUMBA_CACHE = Path.home() / ".cache" / "registrar" / "numba-faults"  # compiled kernels, kept between runs
FINAL = ("succeeded", "failed", "cancelled")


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


def campaign(root: Path, pg: PrivatePostgres, rd: PrivateRedis, args, *, kills: int, receiver_port: int) -> dict:
    """One run of ``args.jobs`` jobs with ``kills`` SIGKILLs; returns its row."""
    name = f"faults_{kills}_{int(time.time())}"
    redis.Redis.from_url(rd.url).flushall()
    Receiver.received = []
    stack = Stack(
        data_dir=root / name / "data",
        broker_url=rd.url,
        database_url=pg.create(name),
        extra_env={
            "REGISTRAR_HEARTBEAT_TIMEOUT_S": str(HEARTBEAT_TIMEOUT_S),
            "REGISTRAR_CALLBACK_ALLOWED_HOSTS": f"127.0.0.1:{receiver_port}",
            "REGISTRAR_REQUEUE_AFTER_S": str(REQUEUE_AFTER_S),
            "NUMBA_NUM_THREADS": "1",
            "NUMBA_CACHE_DIR": str(NUMBA_CACHE),
        },
    )
    rng = random.Random(args.seed)
    stack.start_api()
    try:
        for _ in range(args.workers):
            stack.start_worker()
        _wait_ready(stack, args.workers)
        client = stack.client()
        pair = pet_ct_pair(np.random.default_rng(args.seed), ct_shape=CT_SHAPE)
        ids = {}
        for role, image in (("fixed", pair.ct), ("moving", pair.pet)):
            path = write_nifti(image, root / name / f"{role}.nii.gz")
            ids[role] = client.post("/v1/images", files=[("files", (path.name, path.read_bytes()))]).json()["id"]
        landmarks = {"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()}
        body = {
            "pipeline": "pet-ct",
            "inputs": ids,
            "params": {"method": "landmarks", "landmarks": landmarks},
            "callback_url": f"http://127.0.0.1:{receiver_port}/hook",
        }
        started = time.time()
        job_ids = [client.post("/v1/jobs", json=body).json()["id"] for _ in range(args.jobs)]
        kinds: list[str] = []
        last_kill = started
        deadline = time.monotonic() + args.timeout_s
        jobs: dict[str, dict] = {}
        while time.monotonic() < deadline:
            jobs = {job_id: client.get(f"/v1/jobs/{job_id}").json() for job_id in job_ids}
            if all(job["status"] in FINAL for job in jobs.values()):
                break
            if len(kinds) < kills:
                time.sleep(rng.uniform(0.5, 3.0))
                kinds.append(_kill_one(stack, rng))
                last_kill = time.time()
            else:
                time.sleep(0.5)
        succeeded = [job_id for job_id, job in jobs.items() if job["status"] == "succeeded"]
        wait_callbacks = time.monotonic() + CALLBACK_WAIT_S
        while time.monotonic() < wait_callbacks and not set(succeeded) <= {r[1] for r in Receiver.received}:
            time.sleep(0.5)
        callbacks_done = time.time()
        finished = [datetime.fromisoformat(j["finished_at"]).timestamp() for j in jobs.values() if j["finished_at"]]
        delivered: dict[str, set[str]] = {}
        for delivery_id, job_id, status in Receiver.received:
            if status == "succeeded":
                delivered.setdefault(job_id, set()).add(delivery_id)
        sets = {j: len(list((stack.data_dir / "artifacts" / j).iterdir())) for j in succeeded}
        duplicated = [j for j in succeeded if sets[j] > 1 or len(delivered.get(j, ())) > 1]
        missing = [j for j in succeeded if j not in delivered]
        return {
            "fault": f"{len(kinds)} SIGKILLs ({kinds.count('main')} main, {kinds.count('pool')} pool)"
            if kills
            else "none",
            "jobs": args.jobs,
            "lost": args.jobs - len(succeeded),
            "duplicated": len(duplicated),
            "callbacks_lost": len(missing),
            "last_callback_after_s": round(callbacks_done - max(finished), 1) if finished else None,
            "callbacks_missing": _outbox_rows(pg, name, missing),
            "max_attempts": max(job["attempts"] for job in jobs.values()),
            "recovery_s": round(max(finished) - last_kill, 1) if kills and finished else None,
            "time_s": round(max(finished) - started, 1) if finished else None,
            "statuses": {s: sum(1 for j in jobs.values() if j["status"] == s) for s in (*FINAL, "queued", "running")},
        }
    finally:
        stack.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=50)
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout-s", type=float, default=1800)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="registrar-faults-"))
    root.chmod(0o755)  # the postgres user reaches its cluster folder inside
    server = ThreadingHTTPServer(("127.0.0.1", 0), Receiver)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    pg = PrivatePostgres(root / "postgres")
    rd = PrivateRedis(root)
    try:
        load = " ".join(Path("/proc/loadavg").read_text().split()[:3])
        rows = [
            campaign(root, pg, rd, args, kills=0, receiver_port=server.server_port),
            campaign(root, pg, rd, args, kills=args.kills, receiver_port=server.server_port),
        ]
    finally:
        server.shutdown()
        rd.stop()
        pg.stop()
        shutil.rmtree(root, ignore_errors=True)
    base = rows[0]["time_s"]
    print(f"fault campaign, {args.jobs} jobs, {args.workers} workers, load {load}")
    print(
        "| fault | jobs | lost | duplicated | callbacks lost | max attempts | recovery (s) | time (s) | vs baseline |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        ratio = f"{row['time_s'] / base:.2f}x" if base and row["time_s"] else "-"
        print(
            f"| {row['fault']} | {row['jobs']} | {row['lost']} | {row['duplicated']} | {row['callbacks_lost']} | "
            f"{row['max_attempts']} | {row['recovery_s'] if row['recovery_s'] is not None else '-'} | "
            f"{row['time_s']} | {ratio} |"
        )
    if args.json:
        args.json.write_text(json.dumps({"load": load, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
