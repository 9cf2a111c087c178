"""The checks every hostile request is held to (tests/integration/test_hostile_*.py), against an
embedded-broker stack: a 4xx problem+json naming no client file name or server path, ``/healthz``
still answering, and nothing left behind in staging, the store or the database."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import httpx

from tests.privacy import CLIENT_FILE_NAME

GIB = 1024**3
PEAK_RSS_LIMIT = 1.5 * GIB  # the API process's VmHWM over a whole corpus


def state(stack) -> tuple[int, int, list[str], list[str]]:
    """(image rows, job rows, staging folder entries, image folders) of an embedded-broker stack."""
    with sqlite3.connect(stack.data_dir / "registrar.db") as db:
        images = db.execute("SELECT COUNT(*) FROM images").fetchone()[0]
        jobs = db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
    staging = sorted(p.name for p in (stack.data_dir / "staging").iterdir())
    folders = sorted(p.name for p in (stack.data_dir / "images").iterdir())
    return images, jobs, staging, folders


def assert_refused(stack, response: httpx.Response, before, status: int, code: str | None = None) -> None:
    """``response`` is the ``status`` problem (of type ``code``), and the stack is as it was ``before``."""
    assert response.status_code == status, response.text[:2000]
    assert response.headers["content-type"] == "application/problem+json", response.headers
    body = response.json()
    assert body["status"] == status and body["detail"]
    if code:
        assert body["type"] == f"urn:registrar:problem:{code}", body
    assert CLIENT_FILE_NAME.split("_")[0] not in response.text and str(stack.data_dir) not in response.text
    assert httpx.get(f"{stack.base_url}/healthz", timeout=10).status_code == 200
    assert state(stack) == before
    assert before[2] == []  # nothing staged between requests either


def peak_rss_bytes(pid: int) -> int:
    """The process's peak resident set size (``VmHWM``), bytes."""
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line for line in status.splitlines() if line.startswith("VmHWM:")).split()[1]) * 1024
