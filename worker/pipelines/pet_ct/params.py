"""Parameters of the ``pet-ct`` pipeline: the contract's ``params`` object as a frozen pydantic model.

All fields are optional (docs/api.md, ``pet-ct``). Points are LPS mm in the physical space of the
uploaded image they belong to (``fixed`` = CT, ``moving`` = PET), as the image records report it.
Validation errors name the offending field through pydantic's error location (``loc``).
This module imports neither SimpleITK nor numba: the API validates job parameters with it.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

#: Largest |coordinate| of a point or offset, mm: 10 m is beyond any scanner's field of view.
MAX_COORDINATE_MM = 10_000.0
#: Most point pairs a landmark or validation set may hold (the fit and report are O(n)).
MAX_POINTS = 2000
#: Range of a ``scale`` factor: a header spacing wrong by more than 20× is not a spacing error.
MIN_SCALE, MAX_SCALE = 0.05, 20.0

Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE_MM, le=MAX_COORDINATE_MM, allow_inf_nan=False)]
Point = tuple[Coordinate, Coordinate, Coordinate]
#: A landmark: ``[x, y, z]`` LPS mm, or ``[x, y]`` LPS mm on the image's central axial slice.
LandmarkPoint = Annotated[tuple[Coordinate, ...], Field(min_length=2, max_length=3)]
Intensity = float | Literal["auto"]
Factor = Annotated[float, Field(ge=MIN_SCALE, le=MAX_SCALE, allow_inf_nan=False)]

#: Point pairs a landmark registration needs at least (the contract asks for 4 whatever the model).
MIN_LANDMARKS = 4
#: Point pairs the thesis' 2D slice affine needs at least (eq. 2.2 with its 6 parameters: 3 pairs).
MIN_SLICE_LANDMARKS = 3
#: Relative singular-value floor below which a centred point cloud counts as lying in a lower
#: dimension: with points spread over 50 mm, less than 0.05 mm out of a plane (or a line) is
#: inside picking error, and an affine fitted to it would amplify that error without bound.
DEGENERACY_TOLERANCE = 1e-3


def degeneracy(points_mm: np.ndarray, *, transform: str) -> str | None:
    """Why ``points_mm`` (n, 3) or (n, 2) cannot determine a ``transform`` ("affine" or "rigid"), or None if it can.

    An affine fit needs points spanning their whole space: not coplanar and at least 4 in 3D, not
    collinear and at least 3 in 2D (the thesis' slice affine). A rigid fit (3D only) needs points
    spanning at least a plane (not collinear, at least 3). Spread is measured by the singular
    values of the centred points relative to the largest (:data:`DEGENERACY_TOLERANCE`).
    """
    if transform not in ("affine", "rigid"):
        msg = f"transform must be 'affine' or 'rigid', got {transform!r}"
        raise ValueError(msg)
    points = np.asarray(points_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] not in (2, 3) or (transform == "rigid" and points.shape[1] != 3):
        return (
            f"points must be an (n, 3) array{' or (n, 2)' if transform == 'affine' else ''}, got shape {points.shape}"
        )
    needed = points.shape[1] if transform == "affine" else 2
    if len(points) < needed + 1:
        return f"a {transform} fit needs at least {needed + 1} points, got {len(points)}"
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    rank = int(np.sum(singular > DEGENERACY_TOLERANCE * singular[0])) if singular[0] > 0 else 0
    if rank >= needed:
        return None
    shape = {0: "coincide", 1: "are collinear", 2: "are coplanar"}[rank]
    hint = " (use landmark_transform 'rigid', or pick points on several slices)" if rank == 2 else ""
    article = "an" if transform == "affine" else "a"
    return f"the points {shape}, so they do not determine {article} {transform} transform{hint}"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class PointPairs(_Frozen):
    """Corresponding points: ``fixed_mm[i]`` (CT, LPS mm) corresponds to ``moving_mm[i]`` (PET, LPS mm)."""

    fixed_mm: tuple[Point, ...] = Field(
        min_length=1, max_length=MAX_POINTS, description=f"CT points [x, y, z], LPS mm (1 to {MAX_POINTS})"
    )
    moving_mm: tuple[Point, ...] = Field(
        min_length=1, max_length=MAX_POINTS, description="PET points [x, y, z], LPS mm, one per CT point"
    )

    @model_validator(mode="after")
    def _equal_counts(self) -> PointPairs:
        if len(self.fixed_mm) != len(self.moving_mm):
            msg = (
                f"fixed_mm and moving_mm must hold the same number of points, "
                f"got {len(self.fixed_mm)} and {len(self.moving_mm)}"
            )
            raise ValueError(msg)
        return self

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(fixed, moving)`` as float (n, 3) arrays, LPS mm."""
        return np.array(self.fixed_mm, dtype=float), np.array(self.moving_mm, dtype=float)


class LandmarkPairs(PointPairs):
    """Landmark pairs: all ``[x, y, z]`` LPS mm, or all ``[x, y]`` on the central axial slices (thesis §2.2.1).

    A 2D point is LPS mm (x, y) on the central axial slice of its own image (CT for ``fixed_mm``,
    PET for ``moving_mm``); the pipeline reads each slice's z from the image.
    """

    fixed_mm: tuple[LandmarkPoint, ...] = Field(  # type: ignore[assignment]
        min_length=1,
        max_length=MAX_POINTS,
        description=f"CT points, all [x, y, z] LPS mm or all [x, y] on the central axial slice (1 to {MAX_POINTS})",
    )
    moving_mm: tuple[LandmarkPoint, ...] = Field(  # type: ignore[assignment]
        min_length=1,
        max_length=MAX_POINTS,
        description="PET points, one per CT point and of the same dimension (on the PET's central slice if 2D)",
    )

    @model_validator(mode="after")
    def _one_dimension(self) -> LandmarkPairs:
        dimensions = {len(point) for point in (*self.fixed_mm, *self.moving_mm)}
        if len(dimensions) > 1:
            msg = (
                "landmarks must be all [x, y, z] (3D) or all [x, y] (2D, on the central slices), "
                f"got a mix of {sorted(dimensions)}-coordinate points"
            )
            raise ValueError(msg)
        return self

    @property
    def dimension(self) -> int:
        """2 for slice landmarks ``[x, y]``, 3 for ``[x, y, z]``."""
        return len(self.fixed_mm[0])


class Thresholds(_Frozen):
    """Binarisation thresholds on the 0–255 rescaled intensity range, or ``"auto"`` (Otsu, chosen from the image).

    Defaults are the thesis' 18 (CT) and 20 (PET): on the phantom-2 cases of benchmarks/pet_ct.py
    they gave a lower registration error than Otsu (see :mod:`worker.pipelines.pet_ct.binarisation`).
    """

    ct: Intensity = Field(default=18.0, description="CT threshold in [0, 255] on the rescaled range, or 'auto' (Otsu)")
    pet: Intensity = Field(
        default=20.0, description="PET threshold in [0, 255] on the rescaled range, or 'auto' (Otsu)"
    )

    @field_validator("ct", "pet")
    @classmethod
    def _on_byte_range(cls, value: Intensity) -> Intensity:
        # a validator rather than Field(ge, le): a bound inside the union would put the union
        # member's name into the error location
        if value != "auto" and not 0 <= value <= 255:
            msg = f"threshold must be 'auto' or a number in [0, 255], got {value}"
            raise ValueError(msg)
        return value


class FusionParams(_Frozen):
    """Alpha-blending weights of the fusion images (thesis eq. 2.3; defaults 0.4 CT, 0.6 PET)."""

    alpha_ct: float = Field(default=0.4, ge=0.0, le=1.0, description="weight of the CT in the blend")
    alpha_pet: float = Field(default=0.6, ge=0.0, le=1.0, description="weight of the PET in the blend")


class PetCtParams(_Frozen):
    """Everything a ``pet-ct`` job may set.

    - ``method``: ``"mi-3d"`` (default), ``"mi-slice"`` or ``"landmarks"`` (needs ``landmarks``).
    - ``scale`` ``[sx, sy, sz]`` (each in [0.05, 20]) and ``fov_offset_mm`` ``[dx, dy, dz]`` (mm, each
      within ±10 m, as every coordinate): geometry corrections used
      by the MI methods' pre-alignment. They are refused with ``method: "landmarks"``: landmark
      coordinates are read in the uploaded images' physical spaces, where an affine fit already
      absorbs a wrong PET spacing, so applying either would silently change what the points mean.
    - ``thresholds`` ``{ct, pet}`` (each on 0–255 or ``"auto"``; the whole field may also be
      ``"auto"``), ``fill_holes``: binarisation of the MI methods.
    - ``landmarks``: 4 to :data:`MAX_POINTS` ``[x, y, z]`` point pairs; for ``landmark_transform: "affine"``
      (default) neither set may be coplanar, for ``"rigid"`` neither may be collinear. Or 3 to
      :data:`MAX_POINTS` ``[x, y]`` pairs on the central axial slices, not collinear, affine only: the
      thesis' slice affine (eqs. 2.1–2.2), fitted beside any method (``report.slice_landmarks``).
    - ``validation_points``: 1 to :data:`MAX_POINTS` pairs, for the error report (thesis eqs. 2.4–2.7).
    - ``fusion``: alpha-blending weights in [0, 1].
    """

    method: Literal["mi-3d", "mi-slice", "landmarks"] = Field(default="mi-3d", description="registration method")
    # --- landmark method (declared before the fields whose validators read it) ---
    landmark_transform: Literal["affine", "rigid"] = Field(
        default="affine", description="model fitted to the landmarks"
    )

    scale: tuple[Factor, Factor, Factor] | None = Field(
        default=None,
        description=f"factors multiplying the PET header spacing to give the true one, each in [{MIN_SCALE}, {MAX_SCALE}]",
    )
    thresholds: Thresholds = Field(default=Thresholds(), description="binarisation thresholds of the MI methods")
    fill_holes: bool = Field(default=True, description="fill the masks' holes (MI methods)")
    fov_offset_mm: Point | None = Field(
        default=None,
        description=f"known bed/FOV offset [dx, dy, dz], mm: CT point p sits near PET point p + offset "
        f"(|each| <= {MAX_COORDINATE_MM:g})",
    )
    landmarks: LandmarkPairs | None = Field(
        default=None,
        validate_default=True,
        description=f"point pairs of method 'landmarks': 4 to {MAX_POINTS} [x, y, z] pairs, or "
        f"{MIN_SLICE_LANDMARKS} to {MAX_POINTS} [x, y] pairs on the central axial slices (the thesis' "
        "6-parameter slice affine, also reported as report.slice_landmarks beside any other method)",
    )
    validation_points: PointPairs | None = Field(
        default=None, description=f"point pairs for the error report (1 to {MAX_POINTS})"
    )
    fusion: FusionParams = Field(default=FusionParams(), description="alpha-blending weights of the fusion images")

    # --- mutual-information methods (mi-3d, mi-slice): their fields go here ---
    #: Linear model of the MI registration (``mi-slice`` is always 2D rigid).
    transform: Literal["rigid", "similarity", "affine"] = Field(default="rigid", description="linear model (mi-3d)")
    #: Similarity metric on the binarised volumes: Mattes MI, normalised correlation, mean squares.
    metric: Literal["mi", "ncc", "msd"] = Field(default="mi", description="similarity metric on the masks")
    #: ``"intensity"`` (default for ``mi-3d``): a last rigid MI pass on the working-grid original
    #: intensities, after the thesis' pass on the masks; ``"none"``: masks only, as in the thesis.
    #: Default on: the masks alone cannot match elastix's default rigid registration on accuracy
    #: (benchmarks/README.md, pet-ct method settings).
    refine: Literal["intensity", "none"] = Field(
        default="intensity", description="last rigid pass on the intensities (mi-3d), or masks only"
    )
    #: A final B-spline step; the 4×4 is then the linear part and the field is an artifact.
    nonrigid: bool = Field(default=False, description="a final B-spline step (mi-3d)")

    @model_validator(mode="after")
    def _slice_is_rigid_2d(self) -> PetCtParams:
        refine_asked = "refine" in self.model_fields_set and self.refine == "intensity"
        if self.method == "mi-slice" and (self.transform != "rigid" or refine_asked or self.nonrigid):
            msg = (
                "mi-slice registers a 2D rigid transform on the central slice; transform must be 'rigid' "
                f"without refine or nonrigid, got transform={self.transform!r}, refine={self.refine!r}, "
                f"nonrigid={self.nonrigid}"
            )
            raise ValueError(msg)
        return self

    @field_validator("thresholds", mode="before")
    @classmethod
    def _auto_thresholds(cls, value: object) -> object:
        return {"ct": "auto", "pet": "auto"} if value == "auto" else value

    @field_validator("scale", "fov_offset_mm")
    @classmethod
    def _not_for_landmarks(cls, value: tuple[float, float, float] | None, info: ValidationInfo) -> object:
        if value is not None and info.data.get("method") == "landmarks":
            msg = f"not used by method 'landmarks' (points are in the uploaded images' spaces), got {list(value)}"
            raise ValueError(msg)
        return value

    @field_validator("landmarks")
    @classmethod
    def _landmark_method(cls, value: LandmarkPairs | None, info: ValidationInfo) -> LandmarkPairs | None:
        slice_pairs = value is not None and value.dimension == 2
        if info.data.get("method") != "landmarks" and not slice_pairs:
            return value
        if value is None:
            msg = "required when method is 'landmarks', got none"
            raise ValueError(msg)
        transform = info.data.get("landmark_transform", "affine")
        if slice_pairs and transform != "affine":
            msg = f"[x, y] slice landmarks give the thesis' 6-parameter affine; landmark_transform must be 'affine', got {transform!r}"
            raise ValueError(msg)
        needed = MIN_SLICE_LANDMARKS if slice_pairs else MIN_LANDMARKS
        if len(value.fixed_mm) < needed:
            msg = (
                f"at least {needed} {'[x, y] ' if slice_pairs else ''}point pairs are needed, got {len(value.fixed_mm)}"
            )
            raise ValueError(msg)
        for name, points in zip(("fixed_mm", "moving_mm"), value.arrays(), strict=True):
            reason = degeneracy(points, transform=transform)
            if reason is not None:
                msg = f"{name}: {reason}"
                raise ValueError(msg)
        return value
