"""The parts of a ``multipart/related; type="application/dicom"`` body, each streamed into its own file.

:class:`DicomParts` holds python-multipart's callbacks for a STOW-RS request coming in and a WADO-RS
answer being fetched alike: each part is written to ``NNNNN.dcm`` in a folder as it arrives (never
held in memory), and the body is refused with ``ImageValidationError`` the moment it crosses the
upload limits (``too-many-files``, ``too-large``) or holds a part that is not ``application/dicom``
(``unsupported-media-type``).
"""

from __future__ import annotations

from pathlib import Path
from typing import IO, TYPE_CHECKING

from python_multipart.multipart import parse_options_header

from worker.imaging.errors import ImageValidationError, UploadLimits

if TYPE_CHECKING:
    from python_multipart.multipart import MultipartCallbacks  # a TypedDict defined for type checkers only

DICOM = "application/dicom"


class PartHeaders:
    """The header half of python-multipart's callbacks, shared by every part receiver: each part's headers are
    collected into ``_headers`` (lower-cased names, latin-1 values) before its ``on_headers_finished``."""

    def __init__(self) -> None:
        self._headers: dict[str, str] = {}
        self._field = self._value = b""

    def header_callbacks(self) -> MultipartCallbacks:
        return {
            "on_part_begin": lambda: setattr(self, "_headers", {}),
            "on_header_field": lambda d, s, e: setattr(self, "_field", self._field + d[s:e]),
            "on_header_value": lambda d, s, e: setattr(self, "_value", self._value + d[s:e]),
            "on_header_end": self._header_end,
        }

    def _header_end(self) -> None:
        self._headers[self._field.decode("latin-1").lower()] = self._value.decode("latin-1")
        self._field = self._value = b""


class DicomParts(PartHeaders):
    """Callbacks (:meth:`callbacks`) writing each part into ``folder``; ``files`` in order, ``total_bytes`` so far,
    ``complete`` once the closing boundary was seen. :meth:`close` after a failure."""

    def __init__(self, folder: Path, limits: UploadLimits) -> None:
        super().__init__()
        self.folder, self.limits = folder, limits
        self.files: list[Path] = []
        self.total_bytes = 0
        self.complete = False
        self._fh: IO[bytes] | None = None

    def callbacks(self) -> MultipartCallbacks:
        return {
            **self.header_callbacks(),
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
            "on_end": lambda: setattr(self, "complete", True),
        }

    def _headers_finished(self) -> None:
        media = parse_options_header(self._headers.get("content-type", DICOM))[0].decode("latin-1").lower()
        if media != DICOM:
            raise ImageValidationError(
                "unsupported-media-type", f"part {len(self.files) + 1} is {media[:100]!r}, not {DICOM}"
            )
        if len(self.files) >= self.limits.max_files:
            raise ImageValidationError("too-many-files", f"the body holds more than {self.limits.max_files} instances")
        path = self.folder / f"{len(self.files):05d}.dcm"
        self.files.append(path)
        self._fh = path.open("wb")

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        self.total_bytes += end - start
        if self.total_bytes > self.limits.max_total_bytes:
            raise ImageValidationError(
                "too-large", f"the body exceeds the limit of {self.limits.max_total_bytes} bytes"
            )
        if self._fh is not None:
            self._fh.write(data[start:end])

    def _part_end(self) -> None:
        self.close()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
