"""Job parameters of the ``dsa-mra`` pipeline (docs/api.md), validated with pydantic v2.

Everything is optional unless the DICOM lacks geometry. Per-view lists (``geometry``,
``initial_transform``, ``dsa_seed``, ``markers.dsa_px``, ``frame`` as a list) follow the order
of ``inputs.dsa``; their length is checked against the number of views by the pipeline, where that
number is known (``PipelineError`` naming the field). Units: mm, degrees, pixels ``[u, v]``
(u the column); points in MRA LPS mm.

Every number and list has bounds (in the JSON schema as minimum/maximum, minItems/maxItems), so a
job's time and memory stay bounded before it is queued: at most ``MAX_VIEWS`` views, ``MAX_SEEDS``
seeds per view, ``MAX_MARKERS`` markers, ``MAX_LEVELS`` blur levels per stage, coordinates within
± ``MAX_COORDINATE`` (mm or pixels), and the optimiser's counts (trajectories, points, iterations,
restarts, Table 1 starts) below limits that keep a job well inside the worker's time limit.
This module loads neither numba nor SimpleITK: the API validates jobs with it.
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

MAX_VIEWS = 16
MAX_SEEDS = 64
MAX_MARKERS = 256
MAX_POINTS_PX = 256  # navigation queries
MAX_LEVELS = 8
MAX_COORDINATE = 1e5  # mm (LPS points, transform translations) or pixels
MAX_SIGMA_PX = 256.0
MAX_FRAME = 100_000

Finite = Annotated[float, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE, allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Sigma = Annotated[float, Field(gt=0, le=MAX_SIGMA_PX, allow_inf_nan=False)]
Point3 = tuple[Finite, Finite, Finite]
Pixel = tuple[Finite, Finite]
Matrix4 = Annotated[list[tuple[Finite, Finite, Finite, Finite]], Field(min_length=4, max_length=4)]
Seeds = Annotated[list[Pixel], Field(min_length=1, max_length=MAX_SEEDS)]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class GeometryParams(_Frozen):
    """One view's intrinsics: SID (mm), detector pixel spacing ``[du, dv]`` (mm), principal point
    ``[cu, cv]`` (pixels; default the image centre)."""

    source_detector_mm: Annotated[float, Field(gt=0, le=10_000, allow_inf_nan=False)]
    pixel_spacing_mm: tuple[Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)], ...] = Field(
        min_length=2, max_length=2
    )
    principal_point_px: Pixel | None = None


class MarkersParams(_Frozen):
    """Fiducials for the accuracy report: ``mra_mm`` (n × [x, y, z] LPS mm) and, per view, their
    DSA pixels ``dsa_px`` (n × [u, v])."""

    mra_mm: list[Point3] = Field(min_length=1, max_length=MAX_MARKERS)
    dsa_px: list[Annotated[list[Pixel], Field(max_length=MAX_MARKERS)]] = Field(min_length=1, max_length=MAX_VIEWS)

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

    sigmas_px: list[Sigma] | None = Field(default=None, min_length=1, max_length=MAX_LEVELS)
    trajectories_per_level: int | None = Field(default=None, ge=1, le=200)
    leapfrog_steps: int | None = Field(default=None, ge=1, le=50)
    step_size: float | None = Field(default=None, gt=0, le=10, allow_inf_nan=False)
    temperature_start: float | None = Field(default=None, gt=0, le=10, allow_inf_nan=False)
    temperature_end: float | None = Field(default=None, gt=0, le=10, allow_inf_nan=False)
    max_points: int | None = Field(default=None, ge=3, le=100_000)
    refine_sigma_px: Sigma | None = None
    refine_iterations: int | None = Field(default=None, ge=0, le=1000)
    joint_sigmas_px: list[Sigma] | None = Field(default=None, min_length=1, max_length=MAX_LEVELS)
    restart_energy: float | None = Field(default=None, gt=0, le=10, allow_inf_nan=False)
    restarts: int | None = Field(default=None, ge=0, le=10)
    restart_agreement: float | None = Field(default=None, gt=0, le=1, allow_inf_nan=False)
    depth_scan_mm: float | None = Field(default=None, ge=0, le=1000, allow_inf_nan=False)
    view_sigmas_px: list[Sigma] | None = Field(default=None, max_length=MAX_LEVELS)
    view_prior: tuple[Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)], ...] | None = Field(
        default=None, min_length=6, max_length=6
    )
    depth_rise: float | None = Field(default=None, gt=0, le=10, allow_inf_nan=False)
    random_seed: int = Field(default=0, ge=0, le=2**32 - 1)

    def settings(self) -> AnnealingSettings:
        """The :class:`AnnealingSettings` these parameters describe."""
        given = self.model_dump(exclude_none=True, exclude={"random_seed"})
        for key in ("sigmas_px", "joint_sigmas_px", "view_sigmas_px", "view_prior"):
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
    background_window_mm: float | None = Field(default=None, gt=0, le=500, allow_inf_nan=False)
    smoothing_px: float | None = Field(default=None, ge=0, le=50, allow_inf_nan=False)
    noise_floor: float | None = Field(default=None, ge=0, le=1e6, allow_inf_nan=False)
    seed_min_snr: float | None = Field(default=None, ge=0, le=1000, allow_inf_nan=False)
    seed_search_px: int | None = Field(default=None, ge=0, le=256)
    max_fraction: float | None = Field(default=None, gt=0, le=1)
    auto_smoothing_mm: float | None = Field(default=None, gt=0, le=50, allow_inf_nan=False)
    dsa_edge_margin_mm: float | None = Field(default=None, ge=0, le=500, allow_inf_nan=False)
    dsa_local_window_mm: float | None = Field(default=None, ge=0, le=500, allow_inf_nan=False)
    dsa_link_area_mm2: float | None = Field(default=None, ge=0, le=10_000, allow_inf_nan=False)
    dsa_link_gap_mm: float | None = Field(default=None, ge=0, le=100, allow_inf_nan=False)
    refine_selection: bool | None = None
    refine_fraction: float | None = Field(default=None, gt=0, lt=1)
    refine_margin_mm: float | None = Field(default=None, gt=0, le=100, allow_inf_nan=False)

    def settings(self) -> GrowthSettings:
        """The :class:`GrowthSettings` these parameters describe."""
        return GrowthSettings(**self.model_dump(exclude_none=True))


class ReconstructionParams(_Frozen):
    """3D extraction and fuzzy reconstruction settings; unset = module defaults."""

    extraction_tolerance: float | None = Field(default=None, gt=0, lt=1)
    connectivity: Literal[6, 26] | None = None
    footprint_margin_px: int | None = Field(default=None, ge=0, le=100)
    threshold: float | None = Field(default=None, gt=0, le=1)
    feature_scale: float | None = Field(default=None, gt=0, le=1000, allow_inf_nan=False)
    homogeneity_scale: float | None = Field(default=None, gt=0, le=1000, allow_inf_nan=False)
    wall_voxels: int | None = Field(default=None, ge=0, le=10)

    def extraction(self) -> ExtractionSettings:
        """The :class:`ExtractionSettings` these parameters describe (worker side)."""
        from worker.pipelines.dsa_mra.extraction import ExtractionSettings  # noqa: PLC0415 (see TYPE_CHECKING)

        given = self.model_dump(
            exclude_none=True, include={"extraction_tolerance", "connectivity", "footprint_margin_px"}
        )
        if "extraction_tolerance" in given:
            given["tolerance"] = given.pop("extraction_tolerance")
        return ExtractionSettings(**given)

    def reconstruction(self) -> ReconstructionSettings:
        """The :class:`ReconstructionSettings` these parameters describe (worker side)."""
        from worker.pipelines.dsa_mra.reconstruction import ReconstructionSettings  # noqa: PLC0415 (see TYPE_CHECKING)

        return ReconstructionSettings(
            **self.model_dump(
                exclude_none=True, include={"threshold", "feature_scale", "homogeneity_scale", "wall_voxels"}
            )
        )


class EvaluationParams(_Frozen):
    """The seed paper's Table 1 protocol from the registered pose: perturbation ``levels`` (1–4,
    each at most once) and ``starts`` random starts per level (at most 100: 4 × 100 registrations
    of about a second stay inside the job time limit)."""

    levels: list[Literal[1, 2, 3, 4]] = Field(
        default_factory=lambda: [1, 2, 3, 4],
        min_length=1,
        max_length=4,
        description="Table 1 levels 1–4, each level at most once",
    )
    starts: int = Field(default=10, ge=1, le=100)

    @field_validator("levels")
    @classmethod
    def _distinct(cls, value: list[int]) -> list[int]:
        if len(set(value)) != len(value):
            msg = f"evaluation.levels must not repeat a level, got {value}"
            raise ValueError(msg)
        return value


class NavigationParams(_Frozen):
    """Navigation queries: ``points_px`` (pixels ``[u, v]`` of view 0) and optionally their
    corresponding pixels ``match_px`` in view 1 (same length) to triangulate."""

    points_px: list[Pixel] = Field(min_length=1, max_length=MAX_POINTS_PX)
    match_px: list[Pixel] | None = Field(default=None, max_length=MAX_POINTS_PX)

    @model_validator(mode="after")
    def _same_length(self) -> NavigationParams:
        if self.match_px is not None and len(self.match_px) != len(self.points_px):
            msg = f"navigation.match_px needs one pixel per point ({len(self.points_px)}), got {len(self.match_px)}"
            raise ValueError(msg)
        return self


class DsaMraParams(_Frozen):
    """All ``dsa-mra`` parameters (docs/api.md). ``mra_seed``: one LPS point or a list (a vessel
    tree); ``dsa_seed``: per view one pixel ``[u, v]`` or a list of pixels. ``frame``: the frame of a
    multi-frame DSA (0-based; one for all views or one per view), default the frame of maximum
    opacification. ``dsa_polarity``: ``"dark"`` (default, vessels darker than the background) or
    ``"bright"``. ``mutual_geometry`` (several views): ``"check"`` (default) registers each view on
    its own, then jointly (the mutual geometry of their ``initial_transform``s) from where the
    views' own poses agree, and keeps the joint result unless a view fits clearly better on its
    own; ``"trusted"`` registers the views jointly only, ``"per-view"`` each view on its own only
    (``mutual_geometry`` module)."""

    geometry: list[GeometryParams] | None = Field(default=None, min_length=1, max_length=MAX_VIEWS)
    initial_transform: list[Matrix4] | None = Field(default=None, min_length=1, max_length=MAX_VIEWS)
    mra_seed: Point3 | Annotated[list[Point3], Field(min_length=1, max_length=MAX_SEEDS)] | None = None
    dsa_seed: list[Pixel | Seeds] | None = Field(default=None, min_length=1, max_length=MAX_VIEWS)
    markers: MarkersParams | None = None
    optimizer: OptimizerParams = Field(default_factory=OptimizerParams)
    segmentation: SegmentationParams = Field(default_factory=SegmentationParams)
    reconstruction: ReconstructionParams = Field(default_factory=ReconstructionParams)
    dsa_polarity: Literal["dark", "bright"] = "dark"
    mutual_geometry: Literal["trusted", "per-view", "check"] = "check"
    frame: (
        Annotated[int, Field(ge=0, le=MAX_FRAME)]
        | Annotated[list[Annotated[int, Field(ge=0, le=MAX_FRAME)]], Field(min_length=1, max_length=MAX_VIEWS)]
        | None
    ) = None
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
            if (
                not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0])
                or not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4)
                or np.linalg.det(rotation) <= 0
            ):
                msg = f"initial_transform[{index}] must be rigid (orthonormal rotation, last row 0 0 0 1), got {matrix.tolist()}"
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
