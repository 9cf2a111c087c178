"""Job parameters of the ``dsa-mra`` pipeline (CONTRACT.md), validated with pydantic v2.

Everything is optional unless the DICOM lacks geometry. Per-view lists (``geometry``,
``initial_transform``, ``dsa_seed``, ``markers.dsa_px``, ``frame`` as a list) follow the order
of ``inputs.dsa``; their length is checked against the number of views by the pipeline, where that
number is known (``PipelineError`` naming the field). Units: mm, degrees, pixels ``[u, v]``
(u the column); points in MRA LPS mm.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from worker.pipelines.dsa_mra.annealing import AnnealingSettings
from worker.pipelines.dsa_mra.region_growing import GrowthSettings

if TYPE_CHECKING:  # the API validates jobs with this module: it must not load numba or SimpleITK
    from worker.pipelines.dsa_mra.extraction import ExtractionSettings
    from worker.pipelines.dsa_mra.reconstruction import ReconstructionSettings

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Point3 = tuple[Finite, Finite, Finite]
Pixel = tuple[Finite, Finite]
Matrix4 = tuple[tuple[Finite, Finite, Finite, Finite], ...]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class GeometryParams(_Frozen):
    """One view's intrinsics: SID (mm), detector pixel spacing ``[du, dv]`` (mm), principal point
    ``[cu, cv]`` (pixels; default the image centre)."""

    source_detector_mm: Positive
    pixel_spacing_mm: tuple[Positive, Positive]
    principal_point_px: Pixel | None = None


class MarkersParams(_Frozen):
    """Fiducials for the accuracy report: ``mra_mm`` (n × [x, y, z] LPS mm) and, per view, their
    DSA pixels ``dsa_px`` (n × [u, v])."""

    mra_mm: list[Point3] = Field(min_length=1)
    dsa_px: list[list[Pixel]] = Field(min_length=1)

    @model_validator(mode="after")
    def _same_count(self) -> MarkersParams:
        for index, pixels in enumerate(self.dsa_px):
            if len(pixels) != len(self.mra_mm):
                msg = f"markers.dsa_px[{index}] needs one pixel per marker ({len(self.mra_mm)}), got {len(pixels)}"
                raise ValueError(msg)
        return self


class OptimizerParams(_Frozen):
    """Hybrid Simulated Annealing settings (passed to :class:`AnnealingSettings`; unset = its
    default) and the ``random_seed`` of the run (results are reproducible from it)."""

    sigmas_px: list[Positive] | None = Field(default=None, min_length=1)
    trajectories_per_level: int | None = Field(default=None, ge=1)
    leapfrog_steps: int | None = Field(default=None, ge=1)
    step_size: Positive | None = None
    temperature_start: Positive | None = None
    temperature_end: Positive | None = None
    max_points: int | None = Field(default=None, ge=1)
    refine_sigma_px: Positive | None = None
    refine_iterations: int | None = Field(default=None, ge=0)
    joint_sigmas_px: list[Positive] | None = Field(default=None, min_length=1)
    restart_energy: Positive | None = None
    restarts: int | None = Field(default=None, ge=0)
    depth_scan_mm: float | None = Field(default=None, ge=0, allow_inf_nan=False)
    random_seed: int = Field(default=0, ge=0)

    def settings(self) -> AnnealingSettings:
        """The :class:`AnnealingSettings` these parameters describe."""
        given = self.model_dump(exclude_none=True, exclude={"random_seed"})
        for key in ("sigmas_px", "joint_sigmas_px"):
            if key in given:
                given[key] = tuple(given[key])
        return AnnealingSettings(**given)

    @model_validator(mode="after")
    def _valid(self) -> OptimizerParams:
        self.settings()  # AnnealingSettings checks the combination (e.g. temperature order)
        return self


class SegmentationParams(_Frozen):
    """Region growing (MIP and DSA) settings; unset = :class:`GrowthSettings` defaults."""

    contrast_fraction: float | None = Field(default=None, gt=0, lt=1)
    background_window_mm: Positive | None = None
    smoothing_px: float | None = Field(default=None, ge=0, allow_inf_nan=False)
    noise_floor: float | None = Field(default=None, ge=0, allow_inf_nan=False)
    seed_min_snr: float | None = Field(default=None, ge=0, allow_inf_nan=False)
    seed_search_px: int | None = Field(default=None, ge=0)
    max_fraction: float | None = Field(default=None, gt=0, le=1)
    auto_smoothing_mm: Positive | None = None
    dsa_edge_margin_mm: float | None = Field(default=None, ge=0, allow_inf_nan=False)
    refine_selection: bool | None = None
    refine_fraction: float | None = Field(default=None, gt=0, lt=1)
    refine_margin_mm: Positive | None = None

    def settings(self) -> GrowthSettings:
        """The :class:`GrowthSettings` these parameters describe."""
        return GrowthSettings(**self.model_dump(exclude_none=True))


class ReconstructionParams(_Frozen):
    """3D extraction and fuzzy reconstruction settings; unset = module defaults."""

    extraction_tolerance: float | None = Field(default=None, gt=0, lt=1)
    connectivity: Literal[6, 26] | None = None
    footprint_margin_px: int | None = Field(default=None, ge=0)
    threshold: float | None = Field(default=None, gt=0, le=1)
    feature_scale: Positive | None = None
    homogeneity_scale: Positive | None = None
    wall_voxels: int | None = Field(default=None, ge=0)

    def extraction(self) -> ExtractionSettings:
        """The :class:`ExtractionSettings` these parameters describe (worker side)."""
        from worker.pipelines.dsa_mra.extraction import ExtractionSettings  # noqa: PLC0415 (see TYPE_CHECKING)

        given = self.model_dump(exclude_none=True, include={"extraction_tolerance", "connectivity", "footprint_margin_px"})
        if "extraction_tolerance" in given:
            given["tolerance"] = given.pop("extraction_tolerance")
        return ExtractionSettings(**given)

    def reconstruction(self) -> ReconstructionSettings:
        """The :class:`ReconstructionSettings` these parameters describe (worker side)."""
        from worker.pipelines.dsa_mra.reconstruction import ReconstructionSettings  # noqa: PLC0415 (see TYPE_CHECKING)

        return ReconstructionSettings(
            **self.model_dump(exclude_none=True, include={"threshold", "feature_scale", "homogeneity_scale", "wall_voxels"})
        )


class EvaluationParams(_Frozen):
    """The seed paper's Table 1 protocol from the registered pose: perturbation ``levels`` (1–4)
    and ``starts`` random starts per level."""

    levels: list[Literal[1, 2, 3, 4]] = Field(default_factory=lambda: [1, 2, 3, 4], min_length=1)
    starts: int = Field(default=10, ge=1, le=1000)


class NavigationParams(_Frozen):
    """Navigation queries: ``points_px`` (pixels ``[u, v]`` of view 0) and optionally their
    corresponding pixels ``match_px`` in view 1 (same length) to triangulate."""

    points_px: list[Pixel] = Field(min_length=1)
    match_px: list[Pixel] | None = None

    @model_validator(mode="after")
    def _same_length(self) -> NavigationParams:
        if self.match_px is not None and len(self.match_px) != len(self.points_px):
            msg = f"navigation.match_px needs one pixel per point ({len(self.points_px)}), got {len(self.match_px)}"
            raise ValueError(msg)
        return self


class DsaMraParams(_Frozen):
    """All ``dsa-mra`` parameters (CONTRACT.md). ``mra_seed``: one LPS point or a list (a vessel
    tree); ``dsa_seed``: per view one pixel ``[u, v]`` or a list of pixels. ``frame``: the frame of a
    multi-frame DSA (0-based; one for all views or one per view), default the frame of maximum
    opacification. ``dsa_polarity``: ``"dark"`` (default, vessels darker than the background) or
    ``"bright"``."""

    geometry: list[GeometryParams] | None = Field(default=None, min_length=1)
    initial_transform: list[Matrix4] | None = Field(default=None, min_length=1)
    mra_seed: Point3 | list[Point3] | None = None
    dsa_seed: list[Pixel | list[Pixel]] | None = Field(default=None, min_length=1)
    markers: MarkersParams | None = None
    optimizer: OptimizerParams = Field(default_factory=OptimizerParams)
    segmentation: SegmentationParams = Field(default_factory=SegmentationParams)
    reconstruction: ReconstructionParams = Field(default_factory=ReconstructionParams)
    dsa_polarity: Literal["dark", "bright"] = "dark"
    frame: int | list[int] | None = None
    evaluation: EvaluationParams | None = None
    navigation: NavigationParams | None = None

    @field_validator("initial_transform")
    @classmethod
    def _rigid(cls, value: list[Matrix4] | None) -> list[Matrix4] | None:
        for index, rows in enumerate(value or []):
            matrix = np.asarray(rows, dtype=np.float64)
            if matrix.shape != (4, 4):
                msg = f"initial_transform[{index}] must be a 4x4 matrix, got shape {matrix.shape}"
                raise ValueError(msg)
            rotation = matrix[:3, :3]
            if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]) or not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4) or np.linalg.det(rotation) <= 0:
                msg = f"initial_transform[{index}] must be rigid (orthonormal rotation, last row 0 0 0 1), got {matrix.tolist()}"
                raise ValueError(msg)
        return value

    @field_validator("frame")
    @classmethod
    def _frames(cls, value: int | list[int] | None) -> int | list[int] | None:
        frames = value if isinstance(value, list) else [value] if value is not None else []
        if any(f < 0 for f in frames):
            msg = f"frame must be >= 0 (0-based), got {value}"
            raise ValueError(msg)
        return value

    def mra_seeds(self) -> np.ndarray | None:
        """(n, 3) LPS mm MRA seeds, or None."""
        if self.mra_seed is None:
            return None
        return np.asarray(self.mra_seed if isinstance(self.mra_seed, list) else [self.mra_seed], dtype=np.float64)

    def dsa_seeds(self, view: int) -> np.ndarray | None:
        """(n, 2) ``[u, v]`` seeds of view ``view``, or None."""
        if self.dsa_seed is None:
            return None
        entry = self.dsa_seed[view]
        return np.asarray(entry if isinstance(entry, list) else [entry], dtype=np.float64)
