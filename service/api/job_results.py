"""What the viewer endpoints read from a succeeded job: the job row, its stored inputs, a bounded volume cache.

The slices and navigation endpoints answer from files already on disk — the job's artifacts and
its input images in the image store — never through a worker. Loading a volume costs far more
than a request may (navigation p95 ≤ 50 ms), so loaded volumes are kept per job in a
least-recently-used cache bounded in bytes, one per API process.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.problems import ProblemError
from service.schemas import problem_responses
from service.store import images as image_rows
from service.store import jobs as job_rows
from service.store.artifacts import ArtifactStore
from service.store.models import Image, Job, JobInput

#: Bytes of loaded volumes one API process keeps at most (a thesis-size CT + PET is ~0.5 GB).
CACHE_BYTES = 1 << 30
T = TypeVar("T")
#: OpenAPI answers of the viewer endpoints besides 200.
PROBLEMS = problem_responses(401, 404, 409, 410, 422)


def succeeded_job(session: Session, tenant: str, job_id: str, pipeline: str) -> Job:
    """The caller's job ``job_id``: ``404`` when it is not theirs, ``409`` unless it is a succeeded ``pipeline`` job."""
    job = job_rows.get(session, tenant, job_id)
    if job is None:
        raise ProblemError(404, "not-found", f"no job {job_id}")
    if job.pipeline != pipeline:
        raise ProblemError(
            409, "wrong-pipeline", f"job {job_id} is a {job.pipeline} job; this endpoint needs a {pipeline} job"
        )
    if job.status != "succeeded":
        raise ProblemError(
            409, "job-not-succeeded", f"job {job_id} is {job.status}; this endpoint needs a succeeded job"
        )
    return job


def input_row(session: Session, job: Job, role: str) -> Image:
    """The image row of the job's input ``role`` (``"fixed"``, ``"mra"``, ``"dsa[1]"``, …); ``410`` once deleted."""
    image_id = session.scalar(select(JobInput.image_id).where(JobInput.job_id == job.id, JobInput.role == role))
    row = None if image_id is None else image_rows.get(session, job.tenant, image_id)
    if row is None:
        raise ProblemError(410, "input-deleted", f"the {role} input image of job {job.id} has been deleted")
    return row


def input_image(session: Session, store: ArtifactStore, job: Job, role: str) -> tuple[Image, Path]:
    """:func:`input_row` and the image's stored file (``410`` when either is gone)."""
    row = input_row(session, job, role)
    path = store.image_path(row.id)
    if not path.is_file():
        raise ProblemError(410, "input-deleted", f"the {role} input image of job {job.id} has been deleted")
    return row, path


def artifact_file(store: ArtifactStore, job: Job, name: str) -> Path:
    """The stored artifact ``name`` of ``job`` (``410`` when it is gone)."""
    path = store.artifact_path(job.id, job.artifact_attempt, name)
    if path is None:
        raise ProblemError(410, "artifact-missing", f"job {job.id} has no stored {name}")
    return path


class VolumeCache:
    """Thread-safe LRU of loaded objects by key, bounded by their total size in bytes.

    An object larger than the whole budget is returned but not kept. Two requests missing the same
    key at once may both load it (the second result replaces the first); none waits on another's load.
    """

    def __init__(self, max_bytes: int = CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self._entries: OrderedDict[Any, tuple[Any, int]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any, load: Callable[[], T], size_of: Callable[[T], int]) -> T:
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return self._entries[key][0]
        value = load()
        size = int(size_of(value))
        if size > self.max_bytes:
            return value
        with self._lock:
            self._entries[key] = (value, size)
            self._entries.move_to_end(key)
            while sum(s for _, s in self._entries.values()) > self.max_bytes:
                self._entries.popitem(last=False)
        return value

    def keys(self) -> list[Any]:
        """Keys held, least recently used first."""
        with self._lock:
            return list(self._entries)
