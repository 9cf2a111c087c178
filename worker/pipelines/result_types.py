"""Field types shared by the pipelines' typed result models: matrices and per-stage timings."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

#: One row of a matrix: floats, row-major.
Row = list[float]
#: A 4×4 homogeneous matrix, row-major (physical units mm).
Matrix4x4 = Annotated[list[Annotated[Row, Field(min_length=4, max_length=4)]], Field(min_length=4, max_length=4)]
#: A 3×4 projection matrix, row-major: MRA LPS mm (homogeneous) → pixel (u, v, 1) up to scale.
Matrix3x4 = Annotated[list[Annotated[Row, Field(min_length=4, max_length=4)]], Field(min_length=3, max_length=3)]
#: Wall time per pipeline stage, seconds.
StageSeconds = dict[str, float]


class ResultModel(BaseModel):
    """Base of every typed result part: the contract's fields are typed, further report keys pass through."""

    model_config = ConfigDict(extra="allow")
