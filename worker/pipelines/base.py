"""Types shared by every pipeline: inputs, progress reporting, results and domain errors.

A pipeline is ``run(inputs, params, progress, workdir) -> PipelineResult``. It never imports
FastAPI, Celery or the database, and it writes files only inside ``workdir``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import SimpleITK as sitk

from worker.imaging.meta import ImageMeta


@dataclass(frozen=True)
class PipelineInput:
    """One input image: pixels and geometry in ITK/LPS (``image``) plus what the upload recorded (``meta``).

    ``dicom_files`` lists the original DICOM files of the series (sorted by position) when the
    upload was DICOM, so outputs such as a Spatial Registration object can reference them.
    """

    image: sitk.Image
    meta: ImageMeta
    dicom_files: tuple[Path, ...] = ()


@dataclass(frozen=True)
class Artifact:
    """A file the pipeline wrote inside its ``workdir``; ``name`` is what clients download it as."""

    name: str
    path: Path
    media_type: str


@dataclass
class PipelineResult:
    """``summary`` is the JSON-serialisable job result (transform(s) and report, without the artifact list)."""

    summary: dict[str, Any]
    artifacts: list[Artifact] = field(default_factory=list)


class Progress:
    """Reports ``(stage, fraction)`` to whoever runs the pipeline and records per-stage wall time.

    ``report`` is called at every stage boundary and may raise :class:`~worker.pipelines.errors.Cancelled` to stop the
    pipeline there. ``fraction`` is the overall job fraction in [0, 1].
    """

    def __init__(self, report: Callable[[str, float], None] | None = None) -> None:
        self._report = report or (lambda stage, fraction: None)
        self.stage_seconds: dict[str, float] = {}

    def __call__(self, stage: str, fraction: float) -> None:
        self._report(stage, min(max(float(fraction), 0.0), 1.0))

    @contextmanager
    def stage(self, name: str, fraction: float) -> Iterator[None]:
        """Announce ``name`` at ``fraction`` and time the block into ``stage_seconds[name]``."""
        self(name, fraction)
        start = time.perf_counter()
        try:
            yield
        finally:
            self.stage_seconds[name] = self.stage_seconds.get(name, 0.0) + time.perf_counter() - start


class Pipeline(Protocol):
    """What every pipeline's ``run`` is: pure over its inputs, writing files only inside ``workdir``."""

    def __call__(self, inputs: dict[str, Any], params: Any, progress: Progress, workdir: Path) -> PipelineResult: ...
