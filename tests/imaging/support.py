"""Helpers shared by the imaging tests: an oblique direction, refusal checks, DICOM attribute edits."""

from __future__ import annotations

from pathlib import Path

import pydicom
import pytest
from scipy.spatial.transform import Rotation

from worker.imaging.errors import ImageValidationError, UploadLimits
from worker.imaging.ingest import ingest

OBLIQUE = Rotation.from_euler("xyz", [20.0, -10.0, 35.0], degrees=True).as_matrix()


def refused(paths, workdir, *, code: str, limits: UploadLimits = UploadLimits()) -> ImageValidationError:
    """Ingest ``paths``, expect an ImageValidationError with ``code``, and return it."""
    with pytest.raises(ImageValidationError) as caught:
        ingest(paths, workdir=workdir, limits=limits)
    assert caught.value.code == code, caught.value.detail
    return caught.value


def edit(path: Path, **attributes) -> Path:
    """Set DICOM attributes of the file at ``path`` in place."""
    ds = pydicom.dcmread(path)
    for keyword, value in attributes.items():
        setattr(ds, keyword, value)
    ds.save_as(path)
    return path
