"""Ingest: validate an upload and write its canonical copy — the one step every way in calls.

``ingest(paths, *, workdir, limits) -> Ingested`` reads the uploaded files (one NIfTI, the DICOM
files of one series, or one zip of those) into an ITK/LPS image and raises
``ImageValidationError`` on anything hostile or malformed. ``ingest_to(paths, *, dest, workdir,
limits) -> ImageMeta`` also writes what the store keeps: ``dest/image.mha`` (the canonical copy)
and, for DICOM, ``dest/dicom/00000.dcm``… (the originals in slice order). An HTTP upload, a
STOW-RS request and a C-STORE association all call ``ingest_to`` — through
:func:`worker.imaging.sandbox.ingest_isolated`, in a disposable child process, because a native
decoder may crash its process on hostile pixel data.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from worker.imaging.archive import extract_zip
from worker.imaging.canonical import Ingested, save_canonical
from worker.imaging.dicom import read_dicom_series
from worker.imaging.errors import ImageValidationError, UploadLimits
from worker.imaging.meta import ImageMeta
from worker.imaging.nifti import is_nifti_name, nifti_to_canonical, read_nifti


def _is_zip(path: Path) -> bool:
    """A ``.zip`` name, or a zip local-file signature at the start (a DICOM file starts with its preamble)."""
    if path.name.lower().endswith(".zip"):
        return True
    with path.open("rb") as handle:
        return handle.read(4) == b"PK\x03\x04"


def ingest(paths: Sequence[Path], *, workdir: Path, limits: UploadLimits = UploadLimits()) -> Ingested:
    """Validate an upload and read it into an ITK/LPS image plus its metadata.

    ``paths`` are the uploaded files as staged on disk; only their suffixes matter (``.nii``,
    ``.nii.gz``, ``.zip``). Messages name a file by its position ("file 2", "zip member 5"), never
    by its name: file names are the client's, and often a patient's. Accepted: exactly one NIfTI (``.nii``/``.nii.gz``, 2D or
    3D scalar; a 3D NIfTI one voxel deep becomes a 2D projection), or the DICOM files of one
    series (any names), or one ``.zip`` of such DICOM files, extracted into a fresh folder inside
    ``workdir`` that is removed again if the upload is refused. Anything else raises
    :class:`ImageValidationError`; so does every limit in ``limits``.
    """
    return _read(*_sorted_upload(paths, limits=limits), workdir=workdir, limits=limits)


def _read(paths: list[Path], niftis: list[Path], zips: list[Path], *, workdir: Path, limits: UploadLimits) -> Ingested:
    """:func:`ingest` of an upload :func:`_sorted_upload` allowed."""
    if niftis:
        return read_nifti(niftis[0], label="file 1", workdir=workdir, limits=limits)
    if zips:
        return _ingest_zip(zips[0], workdir=workdir, limits=limits)
    return read_dicom_series([(p, f"file {i + 1}") for i, p in enumerate(paths)], limits=limits)


def _sorted_upload(paths: Sequence[Path], *, limits: UploadLimits) -> tuple[list[Path], list[Path], list[Path]]:
    """The upload's files, its NIfTI files and its zips, once the upload's shape and size are allowed."""
    paths = [Path(p) for p in paths]
    for path in paths:
        if not path.is_file():
            msg = f"every upload path must be a regular file, got {path}"
            raise ValueError(msg)
    if not paths:
        raise ImageValidationError("empty-upload", "the upload holds no files")
    if len(paths) > limits.max_files:
        raise ImageValidationError(
            "too-many-files", f"the upload holds {len(paths)} files, more than {limits.max_files}"
        )
    total = sum(path.stat().st_size for path in paths)
    if total > limits.max_total_bytes:
        raise ImageValidationError("too-large", f"the upload holds {total} bytes, more than {limits.max_total_bytes}")
    zips = [p for p in paths if _is_zip(p)]
    niftis = [p for p in paths if is_nifti_name(p)]
    if (zips or niftis) and len(paths) > 1:
        raise ImageValidationError(
            "mixed-upload",
            "upload exactly one NIfTI, or one zip, or the DICOM files of one series; "
            f"got {len(niftis)} NIfTI, {len(zips)} zip and {len(paths) - len(niftis) - len(zips)} other files",
        )
    return paths, niftis, zips


def _ingest_zip(zip_path: Path, *, workdir: Path, limits: UploadLimits) -> Ingested:
    """Extract ``zip_path`` into a new folder in ``workdir`` and read the DICOM series inside."""
    workdir.mkdir(parents=True, exist_ok=True)
    dest = Path(tempfile.mkdtemp(prefix="unzipped-", dir=workdir))
    try:
        members = extract_zip(zip_path, dest=dest, limits=limits)
        if not members:
            raise ImageValidationError("empty-upload", "the zip holds no files")
        return read_dicom_series(members, limits=limits)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise


def ingest_to(paths: Sequence[Path], *, dest: Path, workdir: Path, limits: UploadLimits = UploadLimits()) -> ImageMeta:
    """:func:`ingest` the upload, then write the canonical copy and the DICOM originals into ``dest``.

    ``dest`` must not exist; it is created holding ``image.mha`` and, for DICOM, ``dicom/NNNNN.dcm``
    in slice order (the originals are moved there from where ``paths`` or the zip put them).
    ``workdir`` receives extracted zip members. On a refusal ``dest`` is not created. A NIfTI's voxels go
    straight into the copy where they need no decoding (:func:`worker.imaging.nifti.nifti_to_canonical`).
    """
    files, niftis, zips = _sorted_upload(paths, limits=limits)
    if niftis:
        return nifti_to_canonical(niftis[0], dest=dest, label="file 1", workdir=workdir, limits=limits)
    result = _read(files, niftis, zips, workdir=workdir, limits=limits)
    dest.mkdir(parents=True)
    save_canonical(result.image, dest / "image.mha")
    if result.dicom_files:
        (dest / "dicom").mkdir()
        for index, path in enumerate(result.dicom_files):
            shutil.move(str(path), dest / "dicom" / f"{index:05d}.dcm")
    return result.meta
