"""Small DICOM studies for the PACS tests: a CT and a PT series in one study (phantom values, no patient data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydicom.uid import generate_uid

from tests.phantoms.dicom import write_dicom_series


def study_files(
    directory: Path,
    *,
    modalities: tuple[str, ...] = ("CT", "PT"),
    study_uid: str | None = None,
    slices: int = 4,
    size: int = 16,
) -> tuple[str, dict[str, list[Path]]]:
    """One study holding one series per entry of ``modalities``; returns (StudyInstanceUID, files per series key).

    Series keys are ``"CT"``, ``"PT"``, … and ``"CT#2"`` for a second series of the same modality.
    """
    study = study_uid or generate_uid()
    rng = np.random.default_rng(len(modalities))
    out: dict[str, list[Path]] = {}
    for index, modality in enumerate(modalities):
        key = modality if modality not in out else f"{modality}#{index}"
        values = rng.integers(0, 1000, (slices, size, size)).astype(np.uint16)
        out[key] = write_dicom_series(
            values,
            directory=directory / f"s{index}_{modality}",
            modality=modality,
            spacing=(1.5, 1.5, 2.0),
            study_uid=study,
            frame_uid=generate_uid(),
        )
    return study, out
