"""The typed ``dsa-mra`` job result: what the contract promises, with every further key kept.

Per view, ``transform`` maps MRA physical space (LPS mm) to that view's C-arm frame (origin at the
X-ray source, +z towards the detector, mm), and ``projection_matrix`` = K·[R | t] maps MRA LPS mm
(homogeneous) to that view's pixel coordinates (u column, v row, 0-based).
"""

from __future__ import annotations

from pydantic import Field

from worker.pipelines.result_types import Matrix3x4, Matrix4x4, ResultModel, StageSeconds


class DsaMraView(ResultModel):
    transform: Matrix4x4 = Field(description="MRA LPS mm → this view's C-arm frame, mm, row-major 4×4")
    projection_matrix: Matrix3x4 = Field(description="MRA LPS mm (homogeneous) → pixel (u, v), row-major 3×4")
    energy: int = Field(description="final eq. (1) energy: the quadratic distance between the binary projections")
    seed_dsa: list[list[float]] = Field(description="region-growing seeds on the DSA, pixels [u, v]")
    seed_mra: list[list[float]] = Field(description="region-growing seeds in the MRA, LPS mm")
    frame: int = Field(description="the frame of a multi-frame DSA that was registered (0-based)")


class DsaMraMarkers(ResultModel):
    """Re-projection distances (the seed paper's Fig. 4) of the job's ``markers``."""

    distances_mm: list[list[float]] = Field(description="per view, per marker: distance to its ray, mm")
    rms_mm: float
    success: bool = Field(description="rms_mm below success_threshold_mm")
    success_threshold_mm: float


class DsaMraEvaluationLevel(ResultModel):
    level: int
    starts: int
    successes: int
    success_rate: float
    mean_rms_success_mm: float | None


class DsaMraEvaluation(ResultModel):
    """The seed paper's Table 1 protocol run from the registered pose."""

    levels: list[DsaMraEvaluationLevel]
    success_threshold_mm: float


class DsaMraReport(ResultModel):
    markers: DsaMraMarkers | None = None
    evaluation: DsaMraEvaluation | None = None
    depth_uncertainty_mm: float = Field(
        description="how far the pose moves along view 0's ray through the registered vessel (the larger side), "
        "the other pose parameters following, before the final smooth energy rises by optimizer.depth_rise, mm: "
        "the depth one view leaves undetermined"
    )
    stage_seconds: StageSeconds = Field(description="wall time per stage, s")
    parameters: dict[str, object] = Field(description="every setting the job ran with, after defaults")


class DsaMraResult(ResultModel):
    """``result`` of a succeeded ``dsa-mra`` job: one entry of ``views`` per DSA, in the order of ``inputs.dsa``."""

    views: list[DsaMraView] = Field(min_length=1)
    report: DsaMraReport
    artifacts: list[str] = Field(default_factory=list, description="names under /v1/jobs/{id}/artifacts")
