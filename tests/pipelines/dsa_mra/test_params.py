"""dsa-mra job parameters: every number and list is bounded, and the module stays light for the API."""

import json
import subprocess
import sys

import pytest
from pydantic import ValidationError

from worker.pipelines.dsa_mra.params import MAX_MARKERS, MAX_SEEDS, MAX_VIEWS, DsaMraParams

IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]

OVER_BOUNDS = [
    {"evaluation": {"levels": [1, 2, 3, 4, 1]}},
    {"evaluation": {"levels": [1, 1]}},
    {"evaluation": {"levels": [5]}},
    {"evaluation": {"starts": 101}},
    {"optimizer": {"trajectories_per_level": 201}},
    {"optimizer": {"max_points": 100_001}},
    {"optimizer": {"restarts": 11}},
    {"optimizer": {"restart_agreement": 0.0}},
    {"optimizer": {"restart_agreement": 1.5}},
    {"optimizer": {"refine_iterations": 1001}},
    {"optimizer": {"leapfrog_steps": 51}},
    {"optimizer": {"sigmas_px": [24.0] * 9}},
    {"optimizer": {"sigmas_px": [1000.0]}},
    {"optimizer": {"view_prior": [1.0] * 5}},
    {"optimizer": {"depth_scan_mm": 5000.0}},
    {"optimizer": {"random_seed": 2**32}},
    {"mra_seed": [[0.0, 0.0, 0.0]] * (MAX_SEEDS + 1)},
    {"mra_seed": [1e9, 0.0, 0.0]},
    {"dsa_seed": [[[1.0, 1.0]] * (MAX_SEEDS + 1)]},
    {"dsa_seed": [[1.0, 1.0]] * (MAX_VIEWS + 1)},
    {"markers": {"mra_mm": [[0.0, 0.0, 0.0]] * (MAX_MARKERS + 1), "dsa_px": [[[0.0, 0.0]] * (MAX_MARKERS + 1)]}},
    {"initial_transform": [IDENTITY] * (MAX_VIEWS + 1)},
    {"initial_transform": [IDENTITY[:3]]},
    {"geometry": [{"source_detector_mm": 1e6, "pixel_spacing_mm": [0.3, 0.3]}]},
    {"geometry": [{"source_detector_mm": 1000.0, "pixel_spacing_mm": [0.3, 0.3, 0.3]}]},
    {"frame": [0] * (MAX_VIEWS + 1)},
    {"frame": -1},
    {"navigation": {"points_px": [[1.0, 1.0]] * 257}},
    {"reconstruction": {"wall_voxels": 11}},
    {"segmentation": {"seed_search_px": 257}},
    {"segmentation": {"dsa_local_window_mm": -1.0}},
    {"segmentation": {"dsa_local_window_mm": 501.0}},
    {"segmentation": {"dsa_link_area_mm2": 1e5}},
    {"segmentation": {"dsa_link_gap_mm": 101.0}},
]


@pytest.mark.parametrize("given", OVER_BOUNDS, ids=lambda g: json.dumps(g)[:60])
def test_over_bound_values_fail_validation(given):
    with pytest.raises(ValidationError):
        DsaMraParams.model_validate(given)


def test_values_at_the_bounds_pass():
    params = DsaMraParams.model_validate(
        {
            "evaluation": {"levels": [4, 1, 2, 3], "starts": 100},
            "optimizer": {"trajectories_per_level": 200, "restarts": 10, "sigmas_px": [24.0] * 8, "view_sigmas_px": []},
            "initial_transform": [IDENTITY] * MAX_VIEWS,
            "mra_seed": [[0.0, 0.0, 0.0]] * MAX_SEEDS,
        }
    )
    assert params.optimizer.settings().view_sigmas_px == ()


def test_the_json_schema_documents_the_bounds():
    schema = json.dumps(DsaMraParams.model_json_schema())
    for key in ('"maxItems": 4', '"maximum": 200', f'"maxItems": {MAX_VIEWS}', "each level at most once"):
        assert key in schema


@pytest.mark.parametrize("module", ["numba", "SimpleITK", "llvmlite"])
def test_params_loads_neither_numba_nor_simpleitk(module):
    code = (
        "import sys, worker.pipelines.dsa_mra.params as p\n"
        "p.DsaMraParams.model_validate({'optimizer': {'restarts': 1}}).optimizer.settings()\n"
        f"print({module!r} in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
