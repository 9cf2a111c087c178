"""Streaming multipart uploads: parts go to a staging folder in 1 MiB chunks, never into memory.

``receive`` parses ``multipart/form-data`` as it arrives (python-multipart's push parser, fed on a
worker thread so file writes never block the event loop), keeps only parts named ``files``,
refuses a body over the size limit the moment it crosses it, and hashes as it writes. Staged
files are named by position and suffix only (``00001.nii.gz``): the client's file names (often a
patient's) are never stored, logged or echoed. ``ingest_upload`` then validates the staged files
and writes the canonical copy in a disposable child process (``worker.imaging.sandbox``: a
crashing decoder kills only that child), at most ``INGEST_SLOTS`` at a time, and moves the result
into the store; on any failure the caller removes the staging folder and no row is written.
"""

from __future__ import annotations

import hashlib
import logging
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import anyio
from fastapi import Request
from python_multipart.multipart import MultipartParser, parse_options_header
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from service.config import Settings
from service.problems import ProblemError, image_problem_status, problem
from service.store import images as image_rows
from service.store.artifacts import ArtifactStore, image_sha256
from service.store.models import Image
from worker.imaging.errors import ImageValidationError, resource_error
from worker.imaging.meta import ImageMeta, meta_to_json
from worker.imaging.multipart import PartHeaders
from worker.imaging.sandbox import ingest_isolated, ingest_timeout_s

log = logging.getLogger("registrar.uploads")

#: The media types a ``files`` part may declare (documented in the OpenAPI encoding of the upload).
UPLOAD_MEDIA_TYPES = frozenset(
    {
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
ACCEPTED_PART_TYPES = UPLOAD_MEDIA_TYPES | {""}  # a part without a Content-Type is taken as octet-stream
_KEPT_SUFFIXES = (".nii.gz", ".nii", ".zip", ".dcm")  # what ingest reads from a name; the rest is dropped
#: The suffix a part's declared media type implies when its file name has none of ``_KEPT_SUFFIXES``
#: (a gzip upload can only be a .nii.gz; NIfTI media types name the uncompressed form).
_SUFFIX_OF_TYPE = {
    "application/gzip": ".nii.gz",
    "application/x-gzip": ".nii.gz",
    "application/zip": ".zip",
    "application/x-zip-compressed": ".zip",
    "application/x-nifti": ".nii",
    "image/nifti": ".nii",
    "image/x-nifti": ".nii",
}
_FEED_BYTES = 1 << 20  # body bytes handed to the parser (and its file writes) per worker-thread call
INGEST_SLOTS = 2  # ingest child processes at a time, API-wide (each may need memory for a whole image)
_slots = anyio.Semaphore(INGEST_SLOTS)


@dataclass
class StagedUpload:
    folder: Path
    files: list[Path] = field(default_factory=list)
    digests: list[str] = field(default_factory=list)
    total_bytes: int = 0

    @property
    def sha256(self) -> str:
        """One file: its SHA-256. Several parts: SHA-256 over their sorted hex digests (order-free)."""
        return image_sha256(self.digests)


def _staged_name(raw: str, index: int, content_type: str = "") -> str:
    """``NNNNN`` plus the suffix ingest reads the format from (``.nii.gz``, ``.nii``, ``.zip``, ``.dcm``): the
    client name's, else the one the part's media type implies (else none: DICOM)."""
    lower = raw.lower()
    suffix = next((s for s in _KEPT_SUFFIXES if lower.endswith(s)), _SUFFIX_OF_TYPE.get(content_type, ""))
    return f"{index:05d}{suffix}"


class _Receiver(PartHeaders):
    """python-multipart callbacks writing each ``files`` part to its own staged file."""

    def __init__(self, staged: StagedUpload, *, max_bytes: int, max_files: int) -> None:
        super().__init__()
        self.staged = staged
        self.max_bytes = max_bytes
        self.max_files = max_files
        self._fh = None
        self._hash = None

    def callbacks(self) -> dict:
        return {
            **self.header_callbacks(),
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
        }

    def _headers_finished(self) -> None:
        _, options = parse_options_header(self._headers.get("content-disposition", ""))
        name = options.get(b"name", b"").decode("utf-8", "replace")
        filename = options.get(b"filename")
        if name != "files":
            raise ProblemError(
                422,
                "unexpected-field",
                f"only multipart field 'files' is accepted, got {name[:100]!r}",
                errors=[{"field": name[:100] or "(unnamed)", "reason": "unexpected field"}],
            )
        if filename is None:
            raise ProblemError(
                422,
                "missing-filename",
                "each 'files' part needs a filename",
                errors=[{"field": "files", "reason": "missing filename"}],
            )
        content_type = parse_options_header(self._headers.get("content-type", ""))[0].decode("latin-1").lower()
        if content_type not in ACCEPTED_PART_TYPES:
            raise ProblemError(
                415,
                "unsupported-media-type",
                f"part {len(self.staged.files) + 1} has content type {content_type[:100]!r}; "
                "send DICOM, NIfTI or zip as application/octet-stream, application/dicom, "
                "application/gzip or application/zip",
                errors=[{"field": "files", "reason": f"content type {content_type}"}],
            )
        if len(self.staged.files) >= self.max_files:
            raise ProblemError(413, "too-many-files", f"at most {self.max_files} files per upload")
        path = self.staged.folder / _staged_name(
            filename.decode("utf-8", "replace"), len(self.staged.files), content_type
        )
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


def _resource_problem(error: OSError) -> ProblemError:
    """``507 storage-full`` (disk full) or ``503 server-busy`` (out of descriptors, or any other OSError while
    staging): the server's trouble, told in a generic text that names no path."""
    refusal = resource_error(error) or ImageValidationError("server-busy", "the upload could not be staged; try again")
    headers = {"Retry-After": "30"} if image_problem_status(refusal.code) == 503 else None
    return ProblemError(image_problem_status(refusal.code), refusal.code, refusal.detail, headers=headers)


async def feed_multipart(request: Request, parser: MultipartParser) -> None:
    """Stream the request body through ``parser`` in ``_FEED_BYTES`` pieces, parsing off the event loop."""
    pending = bytearray()
    async for chunk in request.stream():
        pending += chunk
        if len(pending) >= _FEED_BYTES:
            await run_in_threadpool(parser.write, bytes(pending))
            pending.clear()
    await run_in_threadpool(parser.write, bytes(pending))
    parser.finalize()


async def receive(request: Request, *, settings: Settings, store: ArtifactStore) -> StagedUpload:
    """Stream the request body into a new staging folder; the caller removes it when done."""
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    if content_type != b"multipart/form-data" or not options.get(b"boundary"):
        raise ProblemError(415, "unsupported-media-type", "send the image as multipart/form-data with field 'files'")
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > settings.max_upload_bytes + 1024 * 1024:
        raise ProblemError(413, "too-large", f"upload exceeds the limit of {settings.max_upload_bytes} bytes")
    try:
        staged = StagedUpload(folder=await run_in_threadpool(store.new_staging_dir))
    except OSError as exc:
        raise _resource_problem(exc) from None
    receiver = _Receiver(staged, max_bytes=settings.max_upload_bytes, max_files=settings.max_upload_files)
    try:
        await feed_multipart(request, MultipartParser(options[b"boundary"], receiver.callbacks()))
    except ProblemError:
        receiver.close()
        await run_in_threadpool(store.remove_staging, staged.folder)
        raise
    except OSError as exc:  # the disk or the descriptors ran out while staging: not the client's fault
        receiver.close()
        await run_in_threadpool(store.remove_staging, staged.folder)
        raise _resource_problem(exc) from None
    except Exception as exc:
        receiver.close()
        await run_in_threadpool(store.remove_staging, staged.folder)
        raise ProblemError(400, "malformed-multipart", "the multipart body could not be parsed") from exc
    if not staged.files or staged.total_bytes == 0:
        await run_in_threadpool(store.remove_staging, staged.folder)
        raise ProblemError(
            422,
            "empty-upload",
            "no file content was sent in field 'files'",
            errors=[{"field": "files", "reason": "empty"}],
        )
    return staged


@dataclass(frozen=True)
class StoredImage:
    image_id: str
    meta: ImageMeta
    n_files: int


async def ingest_upload(
    staged: StagedUpload, *, settings: Settings, store: ArtifactStore, image_id: str | None = None
) -> StoredImage:
    """Validate the staged files and move the canonical image (and DICOM originals) into the store.

    The ingest runs in a child process (``worker.imaging.sandbox``), at most ``INGEST_SLOTS`` at a
    time; a refusal, a crashed decoder (``undecodable-pixel-data``) or an overrun
    (``ingest-timeout``) becomes a problem response with the status
    :func:`service.problems.image_problem_status` gives its code.
    """
    limits = settings.upload_limits
    image_id = image_id or str(uuid.uuid4())
    prepared = staged.folder / "prepared"
    timeout_s = ingest_timeout_s(staged.total_bytes)
    try:
        async with _slots:
            meta = await run_in_threadpool(
                lambda: ingest_isolated(
                    list(staged.files),
                    dest=prepared,
                    workdir=staged.folder / "extracted",
                    limits=limits,
                    timeout_s=timeout_s,
                )
            )
    except ImageValidationError as exc:
        raise ProblemError(
            image_problem_status(exc.code),
            exc.code,
            exc.detail,
            errors=exc.errors or [{"field": exc.field, "reason": exc.detail}],
        ) from exc
    await run_in_threadpool(store.commit_image_dir, image_id, prepared)
    return StoredImage(image_id=image_id, meta=meta, n_files=len(staged.files))


async def record_image(
    staged: StagedUpload, *, tenant: str, session: Session, settings: Settings, store: ArtifactStore
) -> Image:
    """Ingest ``staged`` and commit the tenant's image row — the one way an upload, a STOW-RS series or a
    C-STORE series becomes an image. The files move into the store before the row is committed; the
    commit runs off the event loop. Raises ``ProblemError`` when the files fail validation."""
    stored = await ingest_upload(staged, settings=settings, store=store)
    row = image_rows.new(
        image_id=stored.image_id,
        tenant=tenant,
        meta=stored.meta,
        meta_json=meta_to_json(stored.meta),
        sha256=staged.sha256,
        size_bytes=staged.total_bytes,
        n_files=stored.n_files,
    )
    await run_in_threadpool(image_rows.commit_new, session, row, store)
    return row


def pending_image(staged: StagedUpload, *, tenant: str) -> Image:
    """The row of a ``Prefer: respond-async`` upload whose files are staged but not yet validated.

    Its id is its staging folder's name as a UUID: the folder's lock (held by the receiving process until
    the image is settled) tells whether the ingest is still alive (:func:`service.store.images.fail_abandoned`).
    """
    return Image(
        id=str(uuid.UUID(hex=staged.folder.name)),
        tenant=tenant,
        status="pending",
        kind="",
        modality="",
        meta={},
        sha256=staged.sha256,
        size_bytes=staged.total_bytes,
        n_files=len(staged.files),
    )


async def settle_pending(
    staged: StagedUpload, image_id: str, *, factory: sessionmaker[Session], settings: Settings, store: ArtifactStore
) -> None:
    """The second half of a respond-async upload: ingest ``staged``; the pending row becomes ready, or failed
    with the problem the synchronous upload would have answered. The staged files go in every case."""
    try:
        stored = await ingest_upload(staged, settings=settings, store=store, image_id=image_id)
        ready = image_rows.new(
            image_id=image_id,
            tenant="",
            meta=stored.meta,
            meta_json=meta_to_json(stored.meta),
            sha256=staged.sha256,
            size_bytes=staged.total_bytes,
            n_files=stored.n_files,
        )
        await run_in_threadpool(image_rows.settle, factory, image_id, ready=ready, error=None, store=store)
    except ProblemError as exc:
        await run_in_threadpool(image_rows.settle, factory, image_id, ready=None, error=exc.body, store=store)
    except Exception:
        log.exception("respond-async ingest of image %s failed", image_id)
        error = problem(500, "internal-error", "the image could not be stored")
        await run_in_threadpool(image_rows.settle, factory, image_id, ready=None, error=error, store=store)
    finally:
        await run_in_threadpool(store.remove_staging, staged.folder)
