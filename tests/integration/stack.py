"""Start the real API (uvicorn via ``registrar serve --no-worker``) and real Celery workers as processes."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from service.store.artifacts import STAGING_NAME
from tests.integration.data import pet_ct_pair, write_nifti

#: Every log file a Stack of this test session wrote (checked for patient data at session end: tests/privacy.py).
LOG_FILES: set[Path] = set()

KEYS = {"alpha": "key-alpha-0123456789abcdefghijklmnopqrs", "beta": "key-beta-9876543210abcdefghijklmnopqrs"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def descendants(pid: int) -> list[int]:
    """All descendant pids of ``pid`` (from /proc), children first."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out: list[int] = []
    stack = list(children.get(pid, []))
    while stack:
        child = stack.pop()
        out.append(child)
        stack.extend(children.get(child, []))
    return out


@dataclass
class Stack:
    """One API process plus worker processes sharing a data folder, database and broker."""

    data_dir: Path
    broker_url: str
    database_url: str | None = None
    extra_env: dict[str, str] = field(default_factory=dict)
    #: Compiled numba kernels, shared by every stack of every run (a fresh cache costs minutes of compiling
    #: per stack); a test of the cold start passes an empty folder of its own.
    numba_cache_dir: Path = field(default_factory=lambda: Path.home() / ".cache" / "registrar" / "numba-tests")
    port: int = field(default_factory=free_port)
    api: subprocess.Popen | None = None
    workers: list[subprocess.Popen] = field(default_factory=list)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("REGISTRAR_")}
        env.update(
            REGISTRAR_DATA_DIR=str(self.data_dir),
            REGISTRAR_BROKER_URL=self.broker_url,
            REGISTRAR_API_KEYS=",".join(f"{t}:{k}" for t, k in KEYS.items()),
            REGISTRAR_SECRET_KEY="test-secret-key",
            REGISTRAR_HEARTBEAT_INTERVAL_S="0.5",
            REGISTRAR_HEARTBEAT_TIMEOUT_S="4",
            REGISTRAR_REAPER_INTERVAL_S="1",
            REGISTRAR_REQUEUE_AFTER_S="60",
            REGISTRAR_CALLBACK_BACKOFF_S="0.2",
            REGISTRAR_MAX_UPLOAD_BYTES=str(64 * 1024 * 1024),
            NUMBA_CACHE_DIR=str(self.numba_cache_dir),
        )
        if self.database_url:
            env["REGISTRAR_DATABASE_URL"] = self.database_url
        env.update(self.extra_env)
        return env

    def _log(self, name: str):
        path = self.data_dir.parent / f"{name}.log"
        LOG_FILES.add(path)
        return open(path, "ab")

    def start_api(self) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.api = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--no-worker", "--port", str(self.port)],
            env=self.env(),
            stdout=self._log("api"),
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.api.poll() is not None:
                raise RuntimeError(f"API exited with {self.api.returncode}: {self.log('api')[-3000:]}")
            try:
                if self._not_ready(httpx.get(f"{self.base_url}/readyz", timeout=2)) <= {"worker"}:
                    return  # up; with REGISTRAR_READY_NEEDS_WORKER perhaps still waiting for a warm worker
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"API not ready: {self.log('api')[-3000:]}")

    @staticmethod
    def _not_ready(answer: httpx.Response) -> set[str]:
        """The checks a /readyz answer names as failing (empty when ready)."""
        if answer.status_code == 200:
            return set()
        if answer.status_code == 503:
            return {e["field"] for e in answer.json()["errors"] if e["reason"] != "ok"}
        return {"api"}

    def wait_ready(self, timeout_s: float = 900) -> float:
        """Poll /readyz (every 0.1 s) until every check, a warm worker's too, is ok; returns the seconds waited."""
        begin = time.monotonic()
        while time.monotonic() - begin < timeout_s:
            try:
                if not self._not_ready(httpx.get(f"{self.base_url}/readyz", timeout=2)):
                    return time.monotonic() - begin
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise TimeoutError(f"not ready after {timeout_s} s: {self.log('worker')[-3000:]}")

    def start_worker(self) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--concurrency", "1", "--loglevel", "INFO"],
            env=self.env(),
            stdout=self._log("worker"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.workers.append(proc)
        return proc

    def kill_worker(self, proc: subprocess.Popen) -> list[int]:
        """SIGKILL the worker's main process and its pool children at once; returns the pids killed."""
        pids = [proc.pid, *descendants(proc.pid)]
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait(timeout=10)
        return pids

    def log(self, name: str) -> str:
        path = self.data_dir.parent / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self) -> None:
        for proc in self.workers:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.workers:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        if self.api and self.api.poll() is None:
            self.api.terminate()
            try:
                self.api.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.api.kill()

    def client(self, tenant: str = "alpha") -> httpx.Client:
        return httpx.Client(base_url=self.base_url, headers={"Authorization": f"Bearer {KEYS[tenant]}"}, timeout=60)


def wait_final(client: httpx.Client, job_id: str, *, timeout_s: float = 300) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.3)
    raise TimeoutError(f"job {job_id} not final after {timeout_s} s: {job}")


def reset_dir(path: Path) -> Path:
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


def wait_past_loading(client: httpx.Client, job_id: str, *, timeout_s: float = 300) -> None:
    """Poll (every 0.05 s) until the job runs a stage after loading its inputs: the moment to inject a fault."""
    deadline = time.monotonic() + timeout_s
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] == "running" and job["progress"]["stage"] not in ("starting", "loading"):
            return
        assert job["status"] in ("queued", "running") and time.monotonic() < deadline, job
        time.sleep(0.05)


def landmark_job(client: httpx.Client, folder: Path, ct_shape: tuple[int, int, int], *, seed: int = 3) -> dict:
    """Upload a phantom pair (CT ``ct_shape`` voxels, z y x) from ``folder``; the body of a landmark pet-ct job on
    it (no optimizer: the cheapest real pipeline)."""
    pair = pet_ct_pair(np.random.default_rng(seed), ct_shape=ct_shape)
    ids = {}
    for role, image in (("fixed", pair.ct), ("moving", pair.pet)):
        path = write_nifti(image, folder / f"{role}.nii.gz")
        uploaded = client.post("/v1/images", files=[("files", (path.name, path.read_bytes()))])
        assert uploaded.status_code == 201, uploaded.text
        ids[role] = uploaded.json()["id"]
    landmarks = {"fixed_mm": pair.landmarks_fixed.tolist(), "moving_mm": pair.landmarks_moving.tolist()}
    return {"pipeline": "pet-ct", "inputs": ids, "params": {"method": "landmarks", "landmarks": landmarks}}


def outage_answers(client: httpx.Client, job_id: str, body: dict) -> list[tuple[str, httpx.Response]]:
    """One request to each route a database outage reaches: job read, job list, job create, readiness."""
    return [
        ("GET /v1/jobs/{id}", client.get(f"/v1/jobs/{job_id}")),
        ("GET /v1/jobs", client.get("/v1/jobs")),
        ("POST /v1/jobs", client.post("/v1/jobs", json=body)),
        ("GET /readyz", client.get("/readyz")),
    ]


def outage_problem(route: str, response: httpx.Response) -> bool:
    """Whether ``response`` is the 503 problem ``route`` owes while the database is down (``not-ready`` for
    readiness, ``database-unavailable`` for the others)."""
    if response.status_code != 503 or response.headers.get("content-type") != "application/problem+json":
        return False
    expected = "not-ready" if route == "GET /readyz" else "database-unavailable"
    return response.json().get("type") == f"urn:registrar:problem:{expected}"


class SlowUpload(threading.Thread):
    """A multipart upload of ``path`` that sends ``first`` bytes of it, then waits for :attr:`go` to send the rest.

    :attr:`response` is the answer, or :attr:`error` the transport error (the API died under it).
    """

    def __init__(self, base_url: str, headers: dict[str, str], path: Path, first: int) -> None:
        super().__init__(daemon=True)
        self.base_url, self.headers, self.data, self.first = base_url, headers, path.read_bytes(), first
        self.go = threading.Event()
        self.response: httpx.Response | None = None
        self.error: Exception | None = None

    def _body(self) -> Iterator[bytes]:
        boundary = "slow-upload-boundary"
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="files"; filename="ct.nii"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        for start in range(0, self.first, 1 << 18):
            yield self.data[start : min(start + (1 << 18), self.first)]
        self.go.wait(timeout=120)
        yield self.data[self.first :]
        yield f"\r\n--{boundary}--\r\n".encode()

    def run(self) -> None:
        headers = {**self.headers, "Content-Type": "multipart/form-data; boundary=slow-upload-boundary"}
        try:
            self.response = httpx.post(f"{self.base_url}/v1/images", content=self._body(), headers=headers, timeout=120)
        except httpx.HTTPError as exc:
            self.error = exc


def staging_folders(data_dir: Path) -> list[Path]:
    """The upload folders in ``data_dir/staging/`` (each holds its upload's received files)."""
    staging = data_dir / "staging"
    return (
        sorted(p for p in staging.iterdir() if p.is_dir() and STAGING_NAME.fullmatch(p.name))
        if staging.is_dir()
        else []
    )
