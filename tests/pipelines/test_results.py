"""The typed result models: what a pipeline may store, what the OpenAPI document promises, what a read returns."""

from __future__ import annotations

import copy
import json

import pytest

from service.cli import openapi_document
from worker.pipelines import PIPELINES
from worker.pipelines.errors import ResultContractError

IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]

PET_CT = {
    "transform": {"type": "rigid", "matrix": IDENTITY},
    "report": {
        "method": "mi-3d",
        "registration": {
            "metric": {"name": "AdvancedMattesMutualInformation", "value": -0.4},
            "iterations": {"refine": [450]},
        },
        "fusion": {"alpha_ct": 0.4, "alpha_pet": 0.6},
        "stage_seconds": {"register": 1.0},
        "steps": [{"name": "prealign"}],
    },
    "artifacts": ["transform.json"],
}

DSA_MRA = {
    "views": [
        {
            "transform": IDENTITY,
            "projection_matrix": IDENTITY[:3],
            "energy": 12,
            "seed_dsa": [[10.0, 20.0]],
            "seed_mra": [[0.0, 1.0, 2.0]],
            "frame": 0,
            "auto_seed": True,
        }
    ],
    "report": {
        "markers": {"distances_mm": [[0.1, 0.2]], "rms_mm": 0.16, "success": True, "success_threshold_mm": 4.0},
        "depth_uncertainty_mm": 3.5,
        "stage_seconds": {"register": 1.2},
        "parameters": {"dsa_polarity": "dark"},
    },
    "artifacts": [],
}


@pytest.mark.parametrize(("pipeline", "document"), [("pet-ct", PET_CT), ("dsa-mra", DSA_MRA)])
def test_a_complete_result_is_stored_unchanged_with_its_extra_keys(pipeline, document):
    assert PIPELINES[pipeline].result_document(copy.deepcopy(document)) == document


def _without(document: dict, *path: str | int) -> dict:
    broken = copy.deepcopy(document)
    parent = broken
    for key in path[:-1]:
        parent = parent[key]
    del parent[path[-1]]
    return broken


@pytest.mark.parametrize(
    ("pipeline", "document", "field"),
    [
        ("pet-ct", _without(PET_CT, "transform"), "transform"),
        ("pet-ct", _without(PET_CT, "report", "stage_seconds"), "report.stage_seconds"),
        ("pet-ct", _without(PET_CT, "report", "registration", "metric"), "report.registration.metric"),
        ("dsa-mra", _without(DSA_MRA, "views", 0, "projection_matrix"), "views.0.projection_matrix"),
        ("dsa-mra", _without(DSA_MRA, "report", "depth_uncertainty_mm"), "report.depth_uncertainty_mm"),
        ("dsa-mra", {**DSA_MRA, "views": []}, "views"),
    ],
)
def test_a_result_missing_a_promised_field_is_a_pipeline_bug_naming_it(pipeline, document, field):
    with pytest.raises(ResultContractError, match=field.replace(".", r"\.")):
        PIPELINES[pipeline].result_document(document)


def test_a_matrix_of_the_wrong_shape_is_refused():
    broken = copy.deepcopy(PET_CT)
    broken["transform"]["matrix"] = IDENTITY[:3]
    with pytest.raises(ResultContractError, match="transform.matrix"):
        PIPELINES["pet-ct"].result_document(broken)


def test_the_openapi_document_types_the_job_result_by_pipeline():
    document = json.loads(openapi_document())
    schemas = document["components"]["schemas"]
    refs = {item.get("$ref", "").rsplit("/", 1)[-1] for item in schemas["JobPublic"]["properties"]["result"]["anyOf"]}
    assert {"PetCtResult", "DsaMraResult"} <= refs
    assert set(schemas["PetCtResult"]["required"]) == {"transform", "report"}
    assert set(schemas["DsaMraView"]["required"]) >= {"transform", "projection_matrix", "energy"}
    matrix = schemas["PetCtTransform"]["properties"]["matrix"]
    assert (matrix["minItems"], matrix["maxItems"]) == (4, 4)
