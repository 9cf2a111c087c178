"""Streaming multipart uploads: parts go to a staging folder in 1 MiB chunks, never into memory.

``receive`` parses ``multipart/form-data`` as it arrives (python-multipart's push parser), keeps only
parts named ``files``, refuses a body over the size limit the moment it crosses it, and hashes as it
writes. ``ingest_upload`` then validates the staged files (worker.imaging.ingest) and moves the result
into the store; on any failure the staging folder is removed and no row is written.
"""

from __future__ import annotations

import hashlib
import re
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from fastapi import Request
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool

from service.config import Settings
from service.problems import ProblemError, image_problem_status
from service.store.artifacts import ArtifactStore

ACCEPTED_PART_TYPES = frozenset(
    {
        "",
        "application/octet-stream",
        "application/dicom",
        "application/gzip",
        "application/x-gzip",
        "application/zip",
        "application/x-zip-compressed",
        "application/x-nifti",
        "image/nifti",
        "image/x-nifti",
    }
)
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass
class StagedUpload:
    folder: Path
    files: list[Path] = field(default_factory=list)
    digests: list[str] = field(default_factory=list)
    total_bytes: int = 0

    @property
    def sha256(self) -> str:
        """One file: its SHA-256. Several parts: SHA-256 over their sorted hex digests (order-free)."""
        if len(self.digests) == 1:
            return self.digests[0]
        return hashlib.sha256("".join(sorted(self.digests)).encode()).hexdigest()


def _safe_name(raw: str, index: int) -> str:
    base = raw.replace("\\", "/").rsplit("/", 1)[-1]
    cleaned = _SAFE.sub("_", base).lstrip(".") or "part"
    return f"{index:05d}_{cleaned[:128]}"


class _Receiver:
    """python-multipart callbacks writing each ``files`` part to its own staged file."""

    def __init__(self, staged: StagedUpload, *, max_bytes: int, max_files: int) -> None:
        self.staged = staged
        self.max_bytes = max_bytes
        self.max_files = max_files
        self._headers: dict[str, str] = {}
        self._field = b""
        self._value = b""
        self._fh = None
        self._hash = None

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": lambda d, s, e: setattr(self, "_field", self._field + d[s:e]),
            "on_header_value": lambda d, s, e: setattr(self, "_value", self._value + d[s:e]),
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
        }

    def _part_begin(self) -> None:
        self._headers = {}

    def _header_end(self) -> None:
        self._headers[self._field.decode("latin-1").lower()] = self._value.decode("latin-1")
        self._field = b""
        self._value = b""

    def _headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get("content-disposition", ""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        filename = options.get(b"filename")
        if name != "files":
            raise ProblemError(422, "unexpected-field", f"only multipart field 'files' is accepted, got {name!r}",
                               errors=[{"field": name or "(unnamed)", "reason": "unexpected field"}])
        if filename is None:
            raise ProblemError(422, "missing-filename", "each 'files' part needs a filename",
                               errors=[{"field": "files", "reason": "missing filename"}])
        content_type = parse_options_header(self._headers.get("content-type", ""))[0].decode("latin-1").lower()
        if content_type not in ACCEPTED_PART_TYPES:
            raise ProblemError(415, "unsupported-media-type",
                               f"part {filename.decode('utf-8', 'replace')!r} has content type {content_type!r}; "
                               "send DICOM, NIfTI or zip as application/octet-stream, application/dicom, "
                               "application/gzip or application/zip",
                               errors=[{"field": "files", "reason": f"content type {content_type}"}])
        if len(self.staged.files) >= self.max_files:
            raise ProblemError(413, "too-many-files", f"at most {self.max_files} files per upload")
        path = self.staged.folder / _safe_name(filename.decode("utf-8", "replace"), len(self.staged.files))
        self.staged.files.append(path)
        self._fh = path.open("wb")
        self._hash = hashlib.sha256()

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        self.staged.total_bytes += len(chunk)
        if self.staged.total_bytes > self.max_bytes:
            raise ProblemError(413, "too-large", f"upload exceeds the limit of {self.max_bytes} bytes")
        self._fh.write(chunk)
        self._hash.update(chunk)

    def _part_end(self) -> None:
        self._fh.close()
        self._fh = None
        self.staged.digests.append(self._hash.hexdigest())

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


async def receive(request: Request, *, settings: Settings, store: ArtifactStore) -> StagedUpload:
    """Stream the request body into a new staging folder; the caller removes it when done."""
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    if content_type != b"multipart/form-data" or not options.get(b"boundary"):
        raise ProblemError(415, "unsupported-media-type", "send the image as multipart/form-data with field 'files'")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > settings.max_upload_bytes + 1024 * 1024:
        raise ProblemError(413, "too-large", f"upload exceeds the limit of {settings.max_upload_bytes} bytes")
    staged = StagedUpload(folder=store.new_staging_dir())
    receiver = _Receiver(staged, max_bytes=settings.max_upload_bytes, max_files=settings.max_upload_files)
    try:
        parser = MultipartParser(options[b"boundary"], receiver.callbacks())
        async for chunk in request.stream():
            parser.write(chunk)
        parser.finalize()
    except ProblemError:
        receiver.close()
        shutil.rmtree(staged.folder, ignore_errors=True)
        raise
    except Exception as exc:
        receiver.close()
        shutil.rmtree(staged.folder, ignore_errors=True)
        raise ProblemError(400, "malformed-multipart", f"the multipart body could not be parsed: {exc}") from exc
    if not staged.files or staged.total_bytes == 0:
        shutil.rmtree(staged.folder, ignore_errors=True)
        raise ProblemError(422, "empty-upload", "no file content was sent in field 'files'",
                           errors=[{"field": "files", "reason": "empty"}])
    return staged


@dataclass(frozen=True)
class StoredImage:
    image_id: str
    meta: object
    n_files: int


async def ingest_upload(staged: StagedUpload, *, settings: Settings, store: ArtifactStore) -> StoredImage:
    """Validate the staged files and move the canonical image (and DICOM originals) into the store."""
    from worker.imaging.errors import ImageValidationError, UploadLimits
    from worker.imaging.ingest import ingest_to

    limits = UploadLimits(
        max_files=settings.max_upload_files,
        max_total_bytes=settings.max_upload_bytes,
        max_zip_ratio=settings.max_zip_ratio,
        max_voxels=settings.max_voxels,
    )
    image_id = str(uuid.uuid4())
    prepared = staged.folder / "prepared"

    def work():
        extracted = staged.folder / "extracted"
        extracted.mkdir()
        return ingest_to(list(staged.files), dest=prepared, workdir=extracted, limits=limits)

    try:
        meta = await run_in_threadpool(work)
    except ImageValidationError as exc:
        raise ProblemError(image_problem_status(exc.code), exc.code, exc.detail,
                           errors=exc.errors or [{"field": exc.field, "reason": exc.detail}]) from exc
    store.commit_image_dir(image_id, prepared)
    return StoredImage(image_id=image_id, meta=meta, n_files=len(staged.files))
