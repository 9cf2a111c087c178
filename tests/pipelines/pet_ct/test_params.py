"""Bounds of the pet-ct parameters: every number and list has one, named in the JSON schema."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from worker.pipelines.pet_ct.params import MAX_COORDINATE_MM, MAX_POINTS, MAX_SCALE, MIN_SCALE, PetCtParams


def _pairs(n: int) -> dict[str, list[list[float]]]:
    points = [[float(i % 7), float(i % 11), float(i % 13)] for i in range(n)]
    return {"fixed_mm": points, "moving_mm": points}


@pytest.mark.parametrize(
    ("payload", "loc"),
    [
        ({"scale": [1.0, MAX_SCALE * 1.01, 1.0]}, ("scale", 1)),
        ({"scale": [MIN_SCALE / 2, 1.0, 1.0]}, ("scale", 0)),
        ({"fov_offset_mm": [0.0, 0.0, MAX_COORDINATE_MM + 1]}, ("fov_offset_mm", 2)),
        ({"validation_points": _pairs(MAX_POINTS + 1)}, ("validation_points", "fixed_mm")),
        ({"method": "landmarks", "landmarks": _pairs(MAX_POINTS + 1)}, ("landmarks", "fixed_mm")),
        (
            {"validation_points": {"fixed_mm": [[0.0, -MAX_COORDINATE_MM - 1, 0.0]], "moving_mm": [[0.0, 0.0, 0.0]]}},
            ("validation_points", "fixed_mm", 0, 1),
        ),
        ({"thresholds": {"ct": 255.5}}, ("thresholds", "ct")),
    ],
)
def test_an_over_bound_value_is_a_validation_error_naming_its_field(payload, loc):
    with pytest.raises(ValidationError) as caught:
        PetCtParams.model_validate(payload)
    assert loc in [error["loc"] for error in caught.value.errors()]


def test_values_at_the_bounds_are_accepted():
    params = PetCtParams.model_validate(
        {
            "scale": [MIN_SCALE, MAX_SCALE, 1.0],
            "fov_offset_mm": [-MAX_COORDINATE_MM, 0.0, MAX_COORDINATE_MM],
            "validation_points": _pairs(MAX_POINTS),
        }
    )
    assert len(params.validation_points.fixed_mm) == MAX_POINTS


def test_the_json_schema_documents_the_bounds():
    schema = PetCtParams.model_json_schema()
    pairs = schema["$defs"]["PointPairs"]["properties"]["fixed_mm"]
    assert pairs["maxItems"] == MAX_POINTS and pairs["minItems"] == 1
    coordinate = pairs["items"]["prefixItems"][0]
    assert (coordinate["minimum"], coordinate["maximum"]) == (-MAX_COORDINATE_MM, MAX_COORDINATE_MM)
    scale = next(s for s in schema["properties"]["scale"]["anyOf"] if s.get("type") == "array")
    assert (scale["prefixItems"][0]["minimum"], scale["prefixItems"][0]["maximum"]) == (MIN_SCALE, MAX_SCALE)
    for name, field in schema["properties"].items():
        assert field.get("description"), f"{name} has no description"
