"""The install is what the project says: elastix-enabled SimpleITK, pinned deps, committed OpenAPI up to date."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import SimpleITK

from service.cli import openapi_document

ROOT = Path(__file__).resolve().parent.parent


def test_simpleitk_has_elastix():
    assert hasattr(SimpleITK, "ElastixImageFilter"), "plain SimpleITK replaced SimpleITK-SimpleElastix (HAZARDS.md)"
    assert hasattr(SimpleITK, "TransformixImageFilter")


def test_constraints_pin_every_dependency_and_keep_plain_simpleitk_out():
    constraints = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        spec = line.split("#")[0].strip()
        if spec:
            name, _, version = spec.partition("==")
            constraints[name.lower().replace("_", "-")] = version
    assert constraints.get("simpleitk<0") == "" or "simpleitk<0" in constraints
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for dep in project["dependencies"] + project["optional-dependencies"]["test"]:
        name = dep.split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower().replace("_", "-")
        assert constraints.get(name), f"{name} is not pinned in constraints.txt"


def test_committed_openapi_matches_the_app():
    committed = (ROOT / "openapi" / "openapi.json").read_text()
    assert json.loads(committed) == json.loads(openapi_document()), "run `make openapi` and commit openapi/openapi.json"


def test_the_api_validates_every_pipelines_params_without_loading_numba():
    """The API process imports parameter models only: numba (compiled kernels, threads) stays in the workers."""
    script = (
        "import sys\n"
        "import service.main\n"
        "from worker.pipelines import PIPELINES\n"
        "for spec in PIPELINES.values():\n"
        "    spec.load_params_model().model_validate({})\n"
        "print(sorted(m for m in ('numba', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stderr[-2000:]
