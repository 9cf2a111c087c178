"""Fixtures for the imaging tests: a random int16 volume and its oblique DICOM series."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.imaging.support import OBLIQUE
from tests.phantoms.dicom import write_dicom_series


@pytest.fixture
def volume() -> np.ndarray:
    return np.random.default_rng(7).integers(-1000, 1000, (6, 8, 10)).astype(np.int16)


@pytest.fixture
def series(tmp_path, volume) -> list[Path]:
    return write_dicom_series(
        volume, directory=tmp_path / "series", spacing=(0.5, 0.7, 2.0), origin=(10.0, -20.0, 30.0), direction=OBLIQUE
    )
