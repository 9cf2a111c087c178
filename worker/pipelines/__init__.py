"""Registration pipelines: pure functions over SimpleITK images and numpy arrays.

``PIPELINES`` names each pipeline's input roles, its parameter model and its ``run`` function, as
import paths so that the API can validate a job without loading SimpleITK or numba.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from worker.pipelines.errors import ResultContractError

if TYPE_CHECKING:
    from worker.pipelines.base import Pipeline


@dataclass(frozen=True)
class InputRole:
    """One input of a pipeline: its name, the image kind it takes, and whether it is a list (DSA views)."""

    name: str
    kind: str  # "volume" | "projection"
    many: bool = False


@dataclass(frozen=True)
class PipelineSpec:
    name: str
    roles: tuple[InputRole, ...]
    params_model: str  # "module:attribute"
    result_model: str  # "module:attribute"
    run: str  # "module:attribute"

    def load_params_model(self) -> Any:
        return _load(self.params_model)

    def result_document(self, document: dict[str, Any]) -> dict[str, Any]:
        """``document`` (a job's result: summary plus artifact names) once its typed model accepts it, unchanged.

        Raises :class:`~worker.pipelines.errors.ResultContractError` when a field the contract promises is
        missing or mistyped: a pipeline bug, caught before the result is stored rather than on every later read.
        """
        try:
            _load(self.result_model).model_validate(document)
        except ValidationError as exc:
            fields = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()[:10])
            raise ResultContractError(f"the {self.name} result breaks its typed model: {fields}") from exc
        return document

    def load_run(self) -> Pipeline:
        return _load(self.run)


def _load(path: str) -> Any:
    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)


PIPELINES: dict[str, PipelineSpec] = {
    "pet-ct": PipelineSpec(
        name="pet-ct",
        roles=(InputRole("fixed", "volume"), InputRole("moving", "volume")),
        params_model="worker.pipelines.pet_ct.params:PetCtParams",
        result_model="worker.pipelines.pet_ct.result:PetCtResult",
        run="worker.pipelines.pet_ct.pipeline:run",
    ),
    "dsa-mra": PipelineSpec(
        name="dsa-mra",
        roles=(InputRole("mra", "volume"), InputRole("dsa", "projection", many=True)),
        params_model="worker.pipelines.dsa_mra.params:DsaMraParams",
        result_model="worker.pipelines.dsa_mra.result:DsaMraResult",
        run="worker.pipelines.dsa_mra.pipeline:run",
    ),
}
