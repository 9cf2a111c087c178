"""Domain errors of the pipelines: dependency-free, so any layer may import them."""

from __future__ import annotations

from typing import Any


class Cancelled(Exception):
    """Raised by a progress reporter when the job was cancelled; the pipeline stops at that boundary."""


class PipelineError(Exception):
    """A failure caused by the inputs or parameters (becomes a 422 problem on the job).

    ``code`` is a short slug used in the problem type URI (e.g. ``"empty-mask"``); ``field`` names the
    parameter or input at fault when there is one; ``errors`` carries structured details (log lines…).
    """

    def __init__(
        self,
        code: str,
        detail: str,
        *,
        field: str | None = None,
        errors: list[dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail
        self.field = field
        self.errors = errors or []


class ResultContractError(RuntimeError):
    """A pipeline produced a result its typed model refuses: a bug of the pipeline, never of the inputs."""
