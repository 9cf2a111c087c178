"""Safe zip extraction for uploads: refuse path tricks, bombs, encryption and nested archives.

The central directory is walked before ``zipfile`` reads it, so an archive holding more entries
than ``max_files`` (directories included) is refused without materialising them. Every member
name is checked before anything is written: absolute paths, drive letters, ``..`` components and
symbolic links are ``zip-slip``; names over 1024 bytes, components over 255 bytes or deeper than
32 folders are ``bad-member-name``. Declared sizes are checked against
:class:`~worker.imaging.errors.UploadLimits` before extraction, and the bytes actually produced
are counted again while streaming, so a member whose header lies about its size is stopped too.
Directories, ``__MACOSX/`` and dotfiles (``.DS_Store``…) are skipped. On any refusal every file and
folder this call created is removed again. Members are named in messages by their position in
the archive ("zip member 3"), never by their name: names are the client's (often a patient's).
"""

from __future__ import annotations

import re
import stat
import struct
import zipfile
from pathlib import Path, PurePosixPath

from worker.imaging.errors import ImageValidationError, UploadLimits

_DRIVE = re.compile(r"^[A-Za-z]:")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06", b"PK\x07\x08")
_CHUNK = 1 << 20
_MAX_NAME_BYTES = 1024
_MAX_COMPONENT_BYTES = 255
_MAX_DEPTH = 32
_EOCD = struct.Struct("<4s4H2IH")  # end of central directory record (22 bytes)
_ZIP64_LOCATOR = struct.Struct("<4sIQI")  # 20 bytes, just before the EOCD record
_ZIP64_EOCD = struct.Struct("<4sQ2H2I4Q")  # 56 bytes
_CENTRAL_ENTRY = struct.Struct("<4s6H3I5H2I")  # 46 bytes, then name, extra field, comment


def _corrupt(detail: str) -> ImageValidationError:
    return ImageValidationError("corrupt-zip", detail)


def _central_directory(handle, size: int) -> tuple[int, int]:
    """(offset, size) in bytes of the central directory, from the end-of-central-directory record."""
    tail_size = min(size, _EOCD.size + 0xFFFF)  # the record plus the longest archive comment
    handle.seek(size - tail_size)
    tail = handle.read(tail_size)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or at + _EOCD.size > len(tail):
        raise _corrupt("the upload is not a readable zip file (no end of central directory)")
    *_, cd_size, cd_offset, _ = _EOCD.unpack_from(tail, at)
    record = size - tail_size + at
    locator = record - _ZIP64_LOCATOR.size
    if locator >= 0:
        handle.seek(locator)
        signature, _, zip64_record, _ = _ZIP64_LOCATOR.unpack(handle.read(_ZIP64_LOCATOR.size))
        if signature == b"PK\x06\x07":
            handle.seek(zip64_record)
            raw = handle.read(_ZIP64_EOCD.size)
            if len(raw) < _ZIP64_EOCD.size or raw[:4] != b"PK\x06\x06":
                raise _corrupt("the upload is not a readable zip file (damaged zip64 record)")
            *_, cd_size, cd_offset = _ZIP64_EOCD.unpack(raw)
            record = zip64_record
    # as zipfile does: the directory ends where the end record starts (data may precede the zip)
    return record - cd_size, cd_size


def _check_entry_count(zip_path: Path, *, limits: UploadLimits) -> None:
    """Walk the central directory and refuse more than ``max_files`` entries (directories count).

    Reads one 46-byte entry header at a time and stops at the limit, so a directory of 100 000
    entries costs neither their parsing nor their memory (``zipfile`` would build all of them).
    """
    with zip_path.open("rb") as handle:
        size = handle.seek(0, 2)
        start, length = _central_directory(handle, size)
        if start < 0:
            raise _corrupt("the upload is not a readable zip file (central directory out of range)")
        handle.seek(start)
        position, entries = 0, 0
        while position < length:
            raw = handle.read(_CENTRAL_ENTRY.size)
            if len(raw) < _CENTRAL_ENTRY.size or raw[:4] != b"PK\x01\x02":
                raise _corrupt(f"the zip's central directory is damaged at entry {entries + 1}")
            entries += 1
            if entries > limits.max_files:
                raise ImageValidationError(
                    "too-many-files", f"the zip holds more than {limits.max_files} entries (directories count)"
                )
            name, extra, comment = _CENTRAL_ENTRY.unpack(raw)[10:13]
            handle.seek(name + extra + comment, 1)
            position += _CENTRAL_ENTRY.size + name + extra + comment


def _relative_path(info: zipfile.ZipInfo, *, label: str) -> PurePosixPath:
    """The member's path below the destination; refuse anything that could leave it or is too long."""
    name = info.filename
    if not name:
        raise _corrupt(f"{label} has no name")
    normal = name.replace("\\", "/")
    parts = normal.split("/")
    if (
        normal.startswith("/")
        or _DRIVE.match(normal)
        or ".." in parts
        or "\0" in name
        or stat.S_ISLNK(info.external_attr >> 16)
    ):
        raise ImageValidationError("zip-slip", f"{label} points outside the archive or is a link")
    encoded = [part.encode("utf-8", "surrogateescape") for part in parts]
    if sum(len(part) + 1 for part in encoded) > _MAX_NAME_BYTES or len(parts) > _MAX_DEPTH + 1:
        raise ImageValidationError(
            "bad-member-name",
            f"{label} has a name over {_MAX_NAME_BYTES} bytes or deeper than {_MAX_DEPTH} folders",
        )
    if any(len(part) > _MAX_COMPONENT_BYTES for part in encoded):
        raise ImageValidationError(
            "bad-member-name", f"{label} has a file or folder name over {_MAX_COMPONENT_BYTES} bytes"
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


def _plan(archive: zipfile.ZipFile, *, limits: UploadLimits) -> list[tuple[zipfile.ZipInfo, PurePosixPath, str]]:
    """Members to extract with their labels, after checking names, encryption, nesting and declared sizes."""
    members = []
    seen: set[PurePosixPath] = set()
    for index, info in enumerate(archive.infolist()):
        label = f"zip member {index + 1}"
        relative = _relative_path(info, label=label)
        if _skipped(info, relative):
            continue
        if info.flag_bits & 0x1:
            raise ImageValidationError("encrypted-zip", f"{label} is encrypted")
        if relative.suffix.lower() == ".zip":
            raise ImageValidationError("nested-zip", f"{label} is itself a zip; nest no archives")
        if relative in seen:
            raise _corrupt(f"{label} repeats the name of an earlier member")
        seen.add(relative)
        ratio = info.file_size / max(info.compress_size, 1)
        if ratio > limits.max_zip_ratio:
            raise ImageValidationError(
                "zip-bomb", f"{label} expands {ratio:.0f} times, more than {limits.max_zip_ratio:g}"
            )
        members.append((info, relative, label))
    declared = sum(info.file_size for info, _, _ in members)
    if declared > limits.max_total_bytes:
        raise ImageValidationError(
            "too-large", f"the zip expands to {declared} bytes, more than {limits.max_total_bytes}"
        )
    return members


def _copy_member(
    archive: zipfile.ZipFile,
    info: zipfile.ZipInfo,
    target: Path,
    *,
    label: str,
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
                raise ImageValidationError("nested-zip", f"{label} is itself a zip; nest no archives")
            written += len(chunk)
            total += len(chunk)
            # CPython's zipfile already stops at the declared size (its CRC check then fails);
            # counting here keeps the limits independent of that behaviour.
            if written > info.file_size:
                raise ImageValidationError("zip-bomb", f"{label} expands beyond its declared size")
            if total > limits.max_total_bytes:
                raise ImageValidationError("too-large", f"the zip expands to more than {limits.max_total_bytes} bytes")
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


def _extract(archive: zipfile.ZipFile, members, *, dest: Path, created: list[Path], limits: UploadLimits):
    root = dest.resolve()
    total = 0
    extracted = []
    for info, relative, label in members:
        target = dest.joinpath(*relative.parts)
        try:
            _make_parents(target, dest, created)
            if not target.resolve().is_relative_to(root):  # a link already inside dest
                raise ImageValidationError("zip-slip", f"{label} points outside the archive")
            total = _copy_member(archive, info, target, label=label, created=created, total=total, limits=limits)
        except ImageValidationError:
            raise
        # BadZipFile (CRC), zlib.error, lzma.LZMAError, NotImplementedError (method), OSError…
        except Exception as error:
            # an OSError's text names server paths: give only its reason
            reason = error.strerror if isinstance(error, OSError) and error.strerror else type(error).__name__
            raise _corrupt(f"{label} cannot be extracted: {reason}") from error
        extracted.append((target, label))
    return extracted


def extract_zip(zip_path: Path, *, dest: Path, limits: UploadLimits) -> list[tuple[Path, str]]:
    """Extract the regular files of ``zip_path`` below ``dest``; return (path, label) pairs in archive order.

    The label names the member by its position ("zip member 3"). Raises
    :class:`~worker.imaging.errors.ImageValidationError`: ``corrupt-zip`` (also for CRC errors
    and unsupported compression methods), ``zip-slip``, ``bad-member-name``, ``encrypted-zip``,
    ``nested-zip``, ``zip-bomb``, ``too-many-files`` and ``too-large``. ``dest`` is created if
    needed; files already in it are never overwritten.
    """
    try:
        _check_entry_count(zip_path, limits=limits)
        archive = zipfile.ZipFile(zip_path)
    except ImageValidationError:
        raise
    # zipfile raises BadZipFile, but also OSError, ValueError, NotImplementedError… on hostile bytes.
    except Exception as error:
        raise _corrupt(f"the upload is not a readable zip file ({type(error).__name__})") from error
    created: list[Path] = []
    with archive:
        members = _plan(archive, limits=limits)
        try:
            dest.mkdir(parents=True, exist_ok=True)  # a server path: its failure is no client error
            return _extract(archive, members, dest=dest, created=created, limits=limits)
        except BaseException:
            _remove(created)
            raise
