"""The typed ``pet-ct`` job result: what the contract promises, with every further report key kept.

``transform.matrix`` maps a point of the fixed (CT) physical space to the moving (PET) physical space,
LPS mm, row-major 4×4 (ITK's resampling convention).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from worker.pipelines.result_types import Matrix4x4, ResultModel, StageSeconds


class PetCtTransform(ResultModel):
    type: Literal["rigid", "affine"] = Field(description="the fitted transform's family")
    matrix: Matrix4x4 = Field(description="CT LPS mm → PET LPS mm, row-major 4×4")


class PetCtMetric(ResultModel):
    name: str = Field(description="the metric the registration optimised (or the landmark fit's error)")
    value: float | None = Field(description="its final value; null when elastix logged none")


class PetCtRegistration(ResultModel):
    metric: PetCtMetric
    iterations: int | dict[str, list[int]] = Field(
        description="optimizer iterations: 0 for a closed-form fit, else per pass the count at each resolution level"
    )


class PetCtValidation(ResultModel):
    """The thesis' error metrics (eqs. 2.4–2.7) over the job's ``validation_points``, mm."""

    MD_x: float
    MD_y: float
    MD_z: float
    MDE_xy: float
    mean_3d_mm: float
    max_3d_mm: float


class PetCtReport(ResultModel):
    method: Literal["mi-3d", "mi-slice", "landmarks"]
    registration: PetCtRegistration
    fusion: dict[str, object] = Field(description="alpha blending weights and the fusion centre used")
    validation: PetCtValidation | None = None
    stage_seconds: StageSeconds = Field(description="wall time per stage, s")


class PetCtResult(ResultModel):
    """``result`` of a succeeded ``pet-ct`` job."""

    transform: PetCtTransform
    report: PetCtReport
    artifacts: list[str] = Field(default_factory=list, description="names under /v1/jobs/{id}/artifacts")
