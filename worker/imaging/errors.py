"""Why an upload cannot become an image: ``ImageValidationError`` and the ``UploadLimits`` it enforces.

Dependency-free. The error carries a ``code`` slug, never an HTTP status: the service maps codes
to statuses (``service.problems.IMAGE_PROBLEM_STATUS``), a DICOM gateway to its own failure reasons.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class UploadLimits:
    """Resource limits for one upload.

    ``max_total_bytes`` bounds the uncompressed total (after zip extraction or gzip
    decompression); ``max_zip_ratio`` bounds each zip member's uncompressed/compressed size;
    ``max_voxels`` bounds the number of voxels (all frames, all components) of the image.
    ``max_zip_ratio`` also bounds decoded ÷ encoded bytes of a ``.nii.gz`` and of each DICOM
    file's compressed pixel data, once they decode to more than ``ratio_exempt_bytes``: a small
    near-uniform image compresses far better than 200:1 and costs nothing to decode.
    """

    max_files: int = 4096
    max_total_bytes: int = 2 * 1024**3
    max_zip_ratio: float = 200.0
    max_voxels: int = 1024**3
    ratio_exempt_bytes: int = 64 * 1024**2


class ImageValidationError(Exception):
    """An upload that cannot become an image.

    ``code`` is a slug naming the reason; ``detail`` a sentence for the client (it never holds a
    server path); ``field`` names the request field; ``errors`` carries structured details
    (files, UIDs…).

    Codes, by kind —
    malformed or unreadable: ``not-dicom``, ``truncated-dicom`` (cut short or damaged),
    ``not-an-image``, ``corrupt-zip``, ``zip-slip``, ``bad-member-name`` (too long or deep);
    over a limit: ``zip-bomb``, ``decompression-bomb`` (gzip or compressed pixel data), ``too-many-files``,
    ``too-large``;
    readable but unusable: ``empty-upload``, ``mixed-upload`` (NIfTI or zip together with other
    files), ``mixed-series``, ``multiple-projections``, ``inconsistent-orientation`` (also a tilted
    stack), ``inconsistent-spacing``, ``inconsistent-size``, ``slice-gap``, ``duplicate-slice``,
    ``unsupported-dimension`` (4D, vector, colour), ``non-finite-voxels``, ``bad-spacing``,
    ``bad-geometry`` (malformed geometry attributes), ``unsupported-transfer-syntax``,
    ``missing-pixel-data``, ``encrypted-zip``, ``nested-zip``, ``undecodable-pixel-data`` (the decoder
    crashed: raised by whatever runs the ingest in a disposable process, not by the readers).
    """

    def __init__(
        self,
        code: str,
        detail: str,
        *,
        field: str = "files",
        errors: list[dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail
        self.field = field
        self.errors = errors or []

    def __reduce__(self):  # keyword arguments survive pickling (the ingest runs in a child process)
        return type(self), (self.code, self.detail), {"field": self.field, "errors": self.errors}


#: ``OSError`` numbers that mean the machine ran out of something, not that the upload is bad.
STORAGE_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})
TOO_MANY_FILES = frozenset({errno.EMFILE, errno.ENFILE})


def resource_error(error: OSError) -> ImageValidationError | None:
    """The refusal for an ``OSError`` caused by the server's resources (disk full: ``storage-full``;
    out of file descriptors: ``server-busy``), or None for any other. The text never names a path."""
    if error.errno in STORAGE_FULL:
        return ImageValidationError("storage-full", "the service's storage is full; try again later")
    if error.errno in TOO_MANY_FILES:
        return ImageValidationError("server-busy", "the service is out of file handles; try again shortly")
    return None
