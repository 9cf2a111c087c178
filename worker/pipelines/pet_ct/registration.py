"""What a ``pet-ct`` registration method hands to the shared stages of :mod:`.pipeline`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from worker.pipelines.base import Artifact


@dataclass(frozen=True)
class Registration:
    """The result of one registration method.

    ``matrix``: 4×4 mapping fixed (CT) LPS mm to moving (PET) LPS mm, in the uploaded PET's header
    space; ``transform_type``: ``"rigid"``, ``"affine"``, …; ``report``: the method's
    JSON-serialisable report (it holds ``metric`` ``{name, value}`` and ``iterations``);
    ``artifacts``: files it wrote in the job's ``workdir``.
    """

    matrix: np.ndarray
    transform_type: str
    report: dict[str, Any]
    artifacts: list[Artifact] = field(default_factory=list)
