"""Safe zip extraction for uploads: refuse path tricks, bombs, encryption and nested archives.

Every member name is checked before anything is written (absolute paths, drive letters, ``..``
components and symbolic links are ``zip-slip``); declared sizes are checked against
:class:`~worker.imaging.errors.UploadLimits` before extraction, and the bytes actually produced are
counted again while streaming, so a member whose header lies about its size is stopped too.
Directories, ``__MACOSX/`` and dotfiles (``.DS_Store``…) are skipped. On any refusal every
file and folder this call created is removed again.
"""

from __future__ import annotations

import re
import stat
import zipfile
from pathlib import Path, PurePosixPath

from worker.imaging.errors import ImageValidationError, UploadLimits

_DRIVE = re.compile(r"^[A-Za-z]:")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06", b"PK\x07\x08")
_CHUNK = 1 << 20


def _relative_path(info: zipfile.ZipInfo) -> PurePosixPath:
    """The member's path below the destination; refuse anything that could leave it."""
    name = info.filename
    if not name:
        raise ImageValidationError("corrupt-zip", "a zip member has no name")
    normal = name.replace("\\", "/")
    parts = normal.split("/")
    if (
        normal.startswith("/")
        or _DRIVE.match(normal)
        or ".." in parts
        or "\0" in name
        or stat.S_ISLNK(info.external_attr >> 16)
    ):
        raise ImageValidationError(
            "zip-slip", f"zip member {name!r} points outside the archive or is a link"
        )
    return PurePosixPath(*[part for part in parts if part not in ("", ".")])


def _skipped(info: zipfile.ZipInfo, relative: PurePosixPath) -> bool:
    """Directories, macOS resource forks and dotfiles carry no image data."""
    return (
        info.is_dir()
        or not relative.parts
        or relative.parts[0] == "__MACOSX"
        or any(part.startswith(".") for part in relative.parts)
    )


def _plan(archive: zipfile.ZipFile, *, label: str, limits: UploadLimits) -> list[tuple[zipfile.ZipInfo, PurePosixPath]]:
    """Members to extract, after checking names, encryption, nesting, count and declared sizes."""
    members = []
    seen: set[PurePosixPath] = set()
    for info in archive.infolist():
        relative = _relative_path(info)
        if _skipped(info, relative):
            continue
        if info.flag_bits & 0x1:
            raise ImageValidationError("encrypted-zip", f"zip member {info.filename!r} is encrypted")
        if relative.suffix.lower() == ".zip":
            raise ImageValidationError("nested-zip", f"zip member {info.filename!r} is itself a zip; nest no archives")
        if relative in seen:
            raise ImageValidationError(
                "corrupt-zip", f"{label} holds member {info.filename!r} twice"
            )
        seen.add(relative)
        ratio = info.file_size / max(info.compress_size, 1)
        if ratio > limits.max_zip_ratio:
            raise ImageValidationError(
                "zip-bomb",
                f"zip member {info.filename!r} expands {ratio:.0f} times, more than {limits.max_zip_ratio:g}",
            )
        members.append((info, relative))
    if len(members) > limits.max_files:
        raise ImageValidationError(
            "too-many-files", f"{label} holds {len(members)} files, more than {limits.max_files}"
        )
    declared = sum(info.file_size for info, _ in members)
    if declared > limits.max_total_bytes:
        raise ImageValidationError(
            "too-large", f"{label} expands to {declared} bytes, more than {limits.max_total_bytes}"
        )
    return members


def _copy_member(
    archive: zipfile.ZipFile,
    info: zipfile.ZipInfo,
    target: Path,
    *,
    created: list[Path],
    total: int,
    limits: UploadLimits,
) -> int:
    """Stream one member to ``target`` while counting its bytes; return the new running total."""
    written = 0
    with archive.open(info) as source, target.open("xb") as sink:
        created.append(target)
        while chunk := source.read(_CHUNK):
            if written == 0 and chunk[:4] in _ZIP_MAGIC:
                raise ImageValidationError(
                    "nested-zip", f"zip member {info.filename!r} is itself a zip; nest no archives"
                )
            written += len(chunk)
            total += len(chunk)
            # CPython's zipfile already stops at the declared size (its CRC check then fails);
            # counting here keeps the limits independent of that behaviour.
            if written > info.file_size:
                raise ImageValidationError(
                    "zip-bomb", f"zip member {info.filename!r} expands beyond its declared size"
                )
            if total > limits.max_total_bytes:
                raise ImageValidationError(
                    "too-large", f"the zip expands to more than {limits.max_total_bytes} bytes"
                )
            sink.write(chunk)
    return total


def _make_parents(target: Path, dest: Path, created: list[Path]) -> None:
    missing = []
    for parent in target.parents:
        if parent == dest or parent.exists():
            break
        missing.append(parent)
    for folder in reversed(missing):
        folder.mkdir()
        created.append(folder)


def _remove(created: list[Path]) -> None:
    """Delete what an extraction created, files before the folders holding them."""
    for path in reversed(created):
        if path.is_dir():
            path.rmdir()
        else:
            path.unlink(missing_ok=True)


def extract_zip(zip_path: Path, *, dest: Path, limits: UploadLimits) -> list[Path]:
    """Extract the regular files of ``zip_path`` below ``dest`` and return their paths in archive order.

    Raises :class:`~worker.imaging.errors.ImageValidationError`: ``corrupt-zip`` (also for CRC
    errors and unsupported compression methods), ``zip-slip``, ``encrypted-zip``,
    ``nested-zip``, ``zip-bomb``, ``too-many-files`` and ``too-large``. ``dest`` is
    created if needed; files already in it are never overwritten.
    """
    label = zip_path.name
    try:
        archive = zipfile.ZipFile(zip_path)
    # zipfile raises BadZipFile, but also OSError, ValueError, NotImplementedError… on hostile bytes.
    except Exception as error:
        raise ImageValidationError("corrupt-zip", f"{label} is not a readable zip file") from error
    created: list[Path] = []
    extracted = []
    with archive:
        members = _plan(archive, label=label, limits=limits)
        dest.mkdir(parents=True, exist_ok=True)
        root = dest.resolve()
        total = 0
        try:
            for info, relative in members:
                target = dest.joinpath(*relative.parts)
                _make_parents(target, dest, created)
                if not target.resolve().is_relative_to(root):  # a link already inside dest
                    raise ImageValidationError(
                        "zip-slip", f"zip member {info.filename!r} points outside the archive"
                    )
                try:
                    total = _copy_member(archive, info, target, created=created, total=total, limits=limits)
                except ImageValidationError:
                    raise
                # BadZipFile (CRC), zlib.error, lzma.LZMAError, NotImplementedError (method), OSError…
                except Exception as error:
                    # an OSError's text names server paths: give only its reason
                    reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)
                    raise ImageValidationError(
                        "corrupt-zip", f"zip member {info.filename!r} cannot be extracted: {reason}"
                    ) from error
                extracted.append(target)
        except BaseException:
            _remove(created)
            raise
    return extracted
