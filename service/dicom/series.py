"""Received DICOM instances → image records, through exactly the validation an upload gets.

Two steps, for the storage SCP and STOW-RS alike:

- :func:`check_instance` — one received file on its own: readable DICOM, Study/Series/SOP Instance
  UIDs present, its SOP class the one it was sent as, and its pixels usable. Encapsulated
  (compressed) or deflated pixel data goes through the upload validation on the file alone in the
  upload's disposable child process (a decoder may crash on hostile input); native pixel data,
  which nothing decodes, is checked in process: greyscale, a pixel module, and a Pixel Data element
  as long as Rows × Columns × frames × BitsAllocated needs (a fork per instance cost ~0.2 s on a
  loaded machine, 4 instances/s). A refused instance raises :class:`InstanceRejected`; nothing of
  it is kept. Geometry and the series as a whole are checked by :func:`store_series`.
- :func:`store_series` — the files of one series through ``service.uploads.record_image`` (the
  upload path itself: series-level checks, canonical image, DICOM originals kept) and one image row
  of the tenant. On any failure nothing is kept.

:func:`validate` is the one place this package calls the upload validation directly.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pydicom
from pydicom.errors import InvalidDicomError
from sqlalchemy.orm import Session

from service.config import Settings
from service.store.artifacts import ArtifactStore, sha256_file
from service.store.models import Image
from service.uploads import StagedUpload, record_image
from worker.imaging.errors import ImageValidationError
from worker.imaging.sandbox import ingest_isolated, ingest_timeout_s

_DEFER_BYTES = 64 * 1024  # elements larger than this (Pixel Data) are not read when checking an instance
UID_PATTERN = re.compile(r"[0-9]+(\.[0-9]+)*")


class InstanceRejected(Exception):
    """A received instance that cannot be kept: ``code`` a slug, ``detail`` the reason (sent back to the sender)."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


@dataclass(frozen=True)
class Instance:
    """A received instance that passed :func:`check_instance`; ``size`` in bytes."""

    path: Path
    sop_class_uid: str
    sop_instance_uid: str
    study_instance_uid: str
    series_instance_uid: str
    modality: str
    study_description: str
    size: int


def validate(paths: list[Path], *, workdir: Path, settings: Settings) -> Path:
    """The upload validation on ``paths``, in the upload's disposable child process (raises ``ImageValidationError``).

    The files are moved into ``workdir/prepared/dicom/NNNNN.dcm`` (slice order) beside the canonical
    ``image.mha``; returns ``workdir/prepared``.
    """
    timeout_s = ingest_timeout_s(sum(p.stat().st_size for p in paths))
    prepared = workdir / "prepared"
    ingest_isolated(
        paths, dest=prepared, workdir=workdir / "extracted", limits=settings.upload_limits, timeout_s=timeout_s
    )
    return prepared


def check_instance(path: Path, *, settings: Settings, workdir: Path, sop_class_uid: str | None = None) -> Instance:
    """Check one received file (see the module docstring); ``sop_class_uid`` is the class it was sent as, if known.

    The checked file is moved into ``workdir`` (a fresh folder the caller removes); the returned
    ``Instance.path`` is where it now is.
    """
    try:
        header = pydicom.dcmread(path, defer_size=_DEFER_BYTES)
    except (InvalidDicomError, OSError, ValueError, EOFError) as exc:
        raise InstanceRejected("not-dicom", f"not a readable DICOM instance: {exc}") from exc
    uids = {}
    for keyword in ("SOPClassUID", "SOPInstanceUID", "StudyInstanceUID", "SeriesInstanceUID"):
        value = str(header.get(keyword, "") or "").strip().rstrip("\0")
        if not value:
            raise InstanceRejected("missing-uid", f"the instance has no {keyword}")
        if len(value) > 64 or not UID_PATTERN.fullmatch(value):
            raise InstanceRejected("bad-uid", f"{keyword} {value[:64]!r} is not a DICOM UID")
        uids[keyword] = value
    if sop_class_uid is not None and uids["SOPClassUID"] != sop_class_uid:
        raise InstanceRejected(
            "sop-class-mismatch", f"sent as SOP class {sop_class_uid} but the data set says {uids['SOPClassUID']}"
        )
    syntax = header.file_meta.get("TransferSyntaxUID")
    if syntax is not None and not syntax.is_compressed and not syntax.is_deflated and "PixelData" in header:
        _check_native_pixels(header)
        checked = path
    else:
        workdir.mkdir(parents=True, exist_ok=True)
        try:
            checked = validate([path], workdir=workdir, settings=settings) / "dicom" / "00000.dcm"
        except ImageValidationError as exc:
            raise InstanceRejected(exc.code, exc.detail) from exc
    return Instance(
        path=checked,
        sop_class_uid=uids["SOPClassUID"],
        sop_instance_uid=uids["SOPInstanceUID"],
        study_instance_uid=uids["StudyInstanceUID"],
        series_instance_uid=uids["SeriesInstanceUID"],
        modality=str(header.get("Modality", "") or ""),
        study_description=str(header.get("StudyDescription", "") or ""),
        size=checked.stat().st_size,
    )


def _check_native_pixels(header: pydicom.Dataset) -> None:
    """Native (uncompressed) Pixel Data: greyscale, a pixel module, and at least as many bytes as it declares."""
    counts = {}
    for keyword in ("Rows", "Columns", "BitsAllocated", "SamplesPerPixel"):
        value = header.get(keyword)
        if not isinstance(value, int) or value < 1:
            raise InstanceRejected("missing-pixel-data", f"the instance has no valid {keyword}")
        counts[keyword] = value
    if counts["SamplesPerPixel"] != 1:
        raise InstanceRejected(
            "unsupported-dimension",
            f"a colour image ({counts['SamplesPerPixel']} samples per pixel); only greyscale is supported",
        )
    if counts["BitsAllocated"] not in (8, 16, 32):
        raise InstanceRejected("missing-pixel-data", f"BitsAllocated {counts['BitsAllocated']} is not 8, 16 or 32")
    frames = header.get("NumberOfFrames", 1) or 1
    try:
        frames = int(frames)
    except (TypeError, ValueError):
        raise InstanceRejected("missing-pixel-data", f"NumberOfFrames {frames!r} is not a number") from None
    needed = counts["Rows"] * counts["Columns"] * frames * counts["BitsAllocated"] // 8
    length = header.get_item(0x7FE00010, keep_deferred=True).length  # the raw element: Pixel Data is not read
    if length < needed:
        raise InstanceRejected("truncated-dicom", f"Pixel Data holds {length} bytes, the image needs {needed}")


async def store_series(
    files: list[Path], *, folder: Path, tenant: str, settings: Settings, store: ArtifactStore, session: Session
) -> Image:
    """Validate ``files`` (the instances of one series) as an upload and commit the tenant's image row.

    ``folder`` is scratch space for the upload path (its ``extracted``/``prepared`` subfolders); the
    caller removes it and the instance files. Raises ``ProblemError`` when the series fails validation.
    The record's ``sha256`` is the upload's: over the sorted SHA-256 digests of the files.
    """
    folder.mkdir(parents=True, exist_ok=True)
    staged = StagedUpload(
        folder=folder,
        files=list(files),
        digests=[sha256_file(f) for f in files],
        total_bytes=sum(f.stat().st_size for f in files),
    )
    return await record_image(staged, tenant=tenant, session=session, settings=settings, store=store)
