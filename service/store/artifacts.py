"""The artifact store: a local folder holding uploaded images and job outputs (content hashed).

Layout under ``root``: ``images/<id>/image.mha`` (+ ``dicom/`` originals, or ``image.raw``: a plain NIfTI
upload's own file, the voxel data ``image.mha`` names), ``artifacts/<job id>/attempt-<n>/<name>``,
``staging/`` for uploads in flight, ``work/`` for job scratch directories. Writes go to a temporary
sibling and are renamed into place, so a reader never sees half a file set.

A staging folder of :meth:`ArtifactStore.new_staging_dir` is owned by the process that made it through an
exclusive ``flock`` on the folder itself, held until :meth:`ArtifactStore.remove_staging`; the kernel drops it
when that process dies, so :meth:`ArtifactStore.sweep_staging` (at API start) removes exactly the folders of
dead processes, never a live upload of another API process sharing the data folder.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

CHUNK = 1024 * 1024

MEDIA_TYPES = {
    ".png": "image/png",
    ".json": "application/json",
    ".tfm": "text/plain",
    ".txt": "text/plain",
    ".log": "text/plain",
    ".nii": "application/octet-stream",
    ".gz": "application/gzip",
    ".dcm": "application/dicom",
    ".zip": "application/zip",
    ".mha": "application/octet-stream",
}


def media_type_for(name: str) -> str:
    return MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        while chunk := fh.read(CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def image_sha256(digests: list[str]) -> str:
    """An image's ``sha256``: one file's SHA-256, or SHA-256 over several files' sorted hex digests (order-free)."""
    if len(digests) == 1:
        return digests[0]
    return hashlib.sha256("".join(sorted(digests)).encode()).hexdigest()


#: The names :meth:`ArtifactStore.new_staging_dir` gives (a UUID's hex); the rest of ``staging/`` (the storage
#: SCP's ``dicom/`` series, ``retrieve/`` landings, an export's ``tmp*``) has owners of its own.
STAGING_NAME = re.compile(r"[0-9a-f]{32}")
_STAGING_TRIES = 3  # a new folder a sweep took first is given up for another name, this many times

#: In a retrieval landing folder: the SCP's reason (JSON ``{status, code, detail}``) for refusing an instance.
RETRIEVAL_REFUSAL = "refused.json"


@dataclass(frozen=True)
class StoredFile:
    name: str
    media_type: str
    size_bytes: int
    sha256: str


class ArtifactStore:
    def __init__(self, root: Path) -> None:
        self.root = root.resolve()
        self._staging_locks: dict[Path, int] = {}  # this process's staging folders: their locked descriptors

    # -- images ---------------------------------------------------------------------------------
    def image_dir(self, image_id: str) -> Path:
        return self.root / "images" / image_id

    def image_path(self, image_id: str) -> Path:
        return self.image_dir(image_id) / "image.mha"

    def image_dicom_files(self, image_id: str) -> tuple[Path, ...]:
        folder = self.image_dir(image_id) / "dicom"
        return tuple(sorted(folder.iterdir())) if folder.is_dir() else ()

    def new_staging_dir(self) -> Path:
        """A new empty folder in ``staging/``, locked by this process until :meth:`remove_staging`.

        A sweep can lock a folder between its ``mkdir`` and this process's lock and remove it: then the folder
        is gone (or locked) once this process holds its descriptor, and another name is tried.
        """
        for _ in range(_STAGING_TRIES):
            path = self.root / "staging" / uuid.uuid4().hex
            path.mkdir(parents=True)
            try:
                fd = _lock_folder(path)
            except FileNotFoundError:
                continue
            if fd is None:
                continue
            if not path.is_dir():  # a sweep removed it before this lock
                os.close(fd)
                continue
            self._staging_locks[path] = fd
            return path
        msg = "no staging folder could be made and locked"
        raise OSError(msg)

    def remove_staging(self, path: Path) -> None:
        """Remove a staging folder of :meth:`new_staging_dir` with its files, then release its lock."""
        shutil.rmtree(path, ignore_errors=True)
        fd = self._staging_locks.pop(path, None)
        if fd is not None:
            os.close(fd)

    def staging_held(self, name: str) -> bool:
        """Whether a live process holds staging folder ``name`` (it is receiving or ingesting that upload).

        A folder that is gone, or whose lock this call could take, belongs to no live process; so does a name
        :meth:`new_staging_dir` never makes.
        """
        if not STAGING_NAME.fullmatch(name):
            return False
        try:
            fd = _lock_folder(self.root / "staging" / name)
        except (FileNotFoundError, NotADirectoryError):
            return False
        if fd is None:
            return True
        os.close(fd)  # the lock this call took goes with the descriptor
        return False

    def sweep_staging(self) -> int:
        """Remove every staging folder no live process holds (its upload died with its process); returns how many.

        Only folders named by :meth:`new_staging_dir`; each is removed while this sweep holds its lock.
        """
        staging = self.root / "staging"
        removed = 0
        for entry in staging.iterdir() if staging.is_dir() else ():
            if not STAGING_NAME.fullmatch(entry.name) or not entry.is_dir():
                continue
            try:
                fd = _lock_folder(entry)
            except FileNotFoundError:
                continue
            if fd is None:
                continue  # a live process's upload
            try:
                shutil.rmtree(entry, ignore_errors=True)
                removed += 1
            finally:
                os.close(fd)
        return removed

    def retrieval_landing(self, ae_title: str, series_instance_uid: str) -> Path:
        """Where the storage SCP puts the instances of ``series_instance_uid`` that PACS ``ae_title`` sends on a
        worker's C-MOVE; the folder exists only while that retrieval waits (the AE title is hex-encoded: it
        may hold any character but a backslash)."""
        return self.root / "staging" / "retrieve" / ae_title.encode().hex() / series_instance_uid

    def commit_image_dir(self, image_id: str, prepared: Path) -> Path:
        """Move a fully written image folder into place (same filesystem: atomic rename)."""
        target = self.image_dir(image_id)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(prepared, target)
        return target

    def delete_image(self, image_id: str) -> None:
        shutil.rmtree(self.image_dir(image_id), ignore_errors=True)

    # -- job artifacts ------------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        return self.root / "artifacts" / job_id

    def delete_job(self, job_id: str) -> None:
        """Remove a job's artifacts and any scratch left by its attempts."""
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)
        self.delete_work(job_id)

    def delete_work(self, job_id: str) -> None:
        """Remove the scratch directories of all of a job's attempts."""
        shutil.rmtree(self.root / "work" / job_id, ignore_errors=True)

    def work_dir(self, job_id: str, attempt: int) -> Path:
        path = self.root / "work" / job_id / f"attempt-{attempt}"
        shutil.rmtree(path, ignore_errors=True)
        path.mkdir(parents=True)
        return path

    def attempt_dir(self, job_id: str, attempt: int | None) -> Path:
        """Where attempt ``attempt``'s artifact set lives (None: a job stored before sets were per attempt)."""
        return self.job_dir(job_id) if attempt is None else self.job_dir(job_id) / f"attempt-{attempt}"

    def put_job_artifacts(self, job_id: str, attempt: int, files: list[tuple[str, Path, str]]) -> list[StoredFile]:
        """Copy ``(name, path, media_type)`` files in as attempt ``attempt``'s set, beside any other attempt's.

        Nothing is replaced: the job's set is the one its row names (``jobs.artifact_attempt``, switched by
        the fenced finish), so a worker that lost its claim can store a set but never make it the job's.
        """
        final = self.attempt_dir(job_id, attempt)
        tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}")
        tmp.mkdir(parents=True)
        stored = []
        try:
            for name, path, media_type in files:
                if Path(name).name != name or name.startswith("."):
                    msg = f"artifact names must be plain file names, got {name!r}"
                    raise ValueError(msg)
                shutil.copyfile(path, tmp / name)
                stored.append(StoredFile(name, media_type, (tmp / name).stat().st_size, sha256_file(tmp / name)))
            shutil.rmtree(final, ignore_errors=True)  # a set this same attempt left half-stored before
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return stored

    def keep_only_attempt(self, job_id: str, attempt: int) -> None:
        """Remove every artifact set of the job but attempt ``attempt``'s (once the row names that one)."""
        folder = self.job_dir(job_id)
        for entry in folder.iterdir() if folder.is_dir() else ():
            if entry.name != f"attempt-{attempt}":
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink(missing_ok=True)

    def delete_attempt(self, job_id: str, attempt: int) -> None:
        """Remove one attempt's artifact set (a worker that lost its claim drops what it stored)."""
        shutil.rmtree(self.attempt_dir(job_id, attempt), ignore_errors=True)

    def artifact_path(self, job_id: str, attempt: int | None, name: str) -> Path | None:
        """The stored file ``name`` of the job's set ``attempt`` (``jobs.artifact_attempt``), if it exists."""
        if Path(name).name != name or name.startswith("."):
            return None
        path = self.attempt_dir(job_id, attempt) / name
        return path if path.is_file() else None

    def writable(self) -> bool:
        probe = self.root / "staging" / f".probe-{uuid.uuid4().hex}"
        try:
            probe.write_bytes(b"ok")
            probe.unlink()
            return True
        except OSError:
            return False


def _lock_folder(path: Path) -> int | None:
    """A descriptor of folder ``path`` holding its exclusive ``flock``, or ``None`` when another holder has it.

    The lock goes with the descriptor (``os.close``) or with the process. ``FileNotFoundError`` (and
    ``NotADirectoryError``) when there is no such folder.
    """
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd
